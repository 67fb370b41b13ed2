# Table 3.1 scene 7: two chairs, asymmetric, both only legs for the lidar.
name: two_chairs
description: "Scene 7 of Table 3.1: two chairs"
extends: room
table_scene: 7
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.35], angle_deg: 20.0}
  - {type: chair, label: chair_2, center: [-0.2, 0.8], angle_deg: -10.0}
suite: {split: tune, cases: [{robots: 3, seed: 107}]}
