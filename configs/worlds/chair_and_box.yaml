# Table 3.1 scene 5: a chair and the small box, both on the same side of the centre.
name: chair_and_box
description: "Scene 5 of Table 3.1: chair and small box, asymmetric (both on the +x side)"
extends: room
table_scene: 5
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.4], angle_deg: 20.0}
  - {type: box, label: box_1, center: [0.65, -0.45], size: [0.30, 0.22], angle_deg: 15.0}
suite: {split: tune, cases: [{robots: 3, seed: 105}]}
