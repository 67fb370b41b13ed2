# A square room with four corner pillars and nothing else: 90° symmetric about the centre,
# nothing in the scene tells the quarter turns apart (a merge must not be accepted wrongly).
name: square_90_bare
description: "6 m square, four pillars 90° apart, no object: four equally good rotations"
center: [0.0, 0.0]
circle_radius_m: 1.4
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]
  - {type: box, label: pillar_1, center: [2.2, 2.2], size: [0.3, 0.3]}
  - {type: box, label: pillar_2, center: [-2.2, 2.2], size: [0.3, 0.3]}
  - {type: box, label: pillar_3, center: [-2.2, -2.2], size: [0.3, 0.3]}
  - {type: box, label: pillar_4, center: [2.2, -2.2], size: [0.3, 0.3]}
suite:
  split: holdout
  cases:
    - {robots: 3, seed: 24}
    - {robots: 4, seed: 25}
