# Table 3.1 scene 2: a chair the lidar sees only as legs and a centre point.
name: one_chair
description: "Scene 2 of Table 3.1: one chair, visible as a few discrete points"
extends: room
table_scene: 2
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.35], angle_deg: 20.0}
suite: {split: tune, cases: [{robots: 3, seed: 102}]}
