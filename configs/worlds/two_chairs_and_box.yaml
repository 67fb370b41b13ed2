# Table 3.1 scene 8: the two chairs of scene 7 and the small box.
name: two_chairs_and_box
description: "Scene 8 of Table 3.1: two chairs and a small box"
extends: room
table_scene: 8
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.35], angle_deg: 20.0}
  - {type: chair, label: chair_2, center: [-0.2, 0.8], angle_deg: -10.0}
  - {type: box, label: box_1, center: [-0.6, -0.5], size: [0.30, 0.22], angle_deg: 15.0}
suite: {split: tune, cases: [{robots: 6, seed: 108}]}
