# The report's experiment room (Fig. 3.12): about 7 x 6 m, two pillars placed symmetrically
# about the scene centre, which makes the empty scene 180° ambiguous for map merging.
# World frame: origin at the scene centre, x along the long wall, metres.
name: room
description: "Scene 1 of Table 3.1: no object, only the room's walls and its two pillars"
table_scene: 1
center: [0.0, 0.0]
circle_radius_m: 1.5
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-3.5, -3.0], [3.5, -3.0], [3.5, 3.0], [-3.5, 3.0]]
  - type: box
    label: pillar_1
    center: [2.4, 1.0]
    size: [0.35, 0.35]
  - type: box
    label: pillar_2
    center: [-2.4, -1.0]
    size: [0.35, 0.35]
suite: {split: tune, cases: [{robots: 2, seed: 101}]}
