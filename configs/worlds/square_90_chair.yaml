# A square room with four pillars: 90° symmetric about the centre, so every quarter turn of
# a map fits as well as the truth; one chair breaks the symmetry.
name: square_90_chair
description: "6.5 m square, four pillars 90° apart (90° symmetric), one chair off the centre"
center: [0.0, 0.0]
circle_radius_m: 1.5
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-3.25, -3.25], [3.25, -3.25], [3.25, 3.25], [-3.25, 3.25]]
  - {type: box, label: pillar_1, center: [2.35, 0.0], size: [0.35, 0.35]}
  - {type: box, label: pillar_2, center: [0.0, 2.35], size: [0.35, 0.35]}
  - {type: box, label: pillar_3, center: [-2.35, 0.0], size: [0.35, 0.35]}
  - {type: box, label: pillar_4, center: [0.0, -2.35], size: [0.35, 0.35]}
  - {type: chair, label: chair_1, center: [0.4, -0.35], angle_deg: 15.0}
suite:
  split: tune
  cases:
    - {robots: 3, seed: 6}
    - {robots: 4, seed: 7}
