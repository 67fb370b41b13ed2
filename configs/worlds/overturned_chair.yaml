# Table 3.1 scene 4: an overturned chair lying on its back, a large continuous object
# (seat and backrest on the floor, about 0.8 x 0.45 m).
name: overturned_chair
description: "Scene 4 of Table 3.1: an overturned chair"
extends: room
table_scene: 4
objects:
  - {type: box, label: overturned_chair, center: [-0.5, 0.45], size: [0.80, 0.45], angle_deg: 30.0}
suite: {split: tune, cases: [{robots: 3, seed: 104}]}
