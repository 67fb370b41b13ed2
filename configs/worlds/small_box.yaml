# Table 3.1 scene 3: a small cardboard box, a tiny but continuous object.
name: small_box
description: "Scene 3 of Table 3.1: a small box"
extends: room
table_scene: 3
objects:
  - {type: box, label: box_1, center: [0.7, 0.4], size: [0.30, 0.22], angle_deg: 15.0}
suite: {split: tune, cases: [{robots: 4, seed: 103}]}
