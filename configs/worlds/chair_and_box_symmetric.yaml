# Table 3.1 scene 6: the chair and the small box placed 180° apart about the centre.
name: chair_and_box_symmetric
description: "Scene 6 of Table 3.1: chair and small box in a 180° symmetric arrangement"
extends: room
table_scene: 6
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.35], angle_deg: 20.0}
  - {type: box, label: box_1, center: [-0.75, -0.35], size: [0.30, 0.22], angle_deg: 20.0}
suite: {split: tune, cases: [{robots: 5, seed: 106}]}
