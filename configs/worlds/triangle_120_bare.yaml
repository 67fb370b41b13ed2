# A triangular room with three pillars 120° apart and nothing else: 120° symmetric about
# the centre, nothing tells the thirds apart (a merge must never be accepted, whatever the
# robots see of each other on the circle).
name: triangle_120_bare
description: "Triangular room (circumradius 5.6 m), three pillars 120° apart, no object"
center: [0.0, 0.0]
circle_radius_m: 1.5
first_angle_deg: 90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[0.0, 5.6], [-4.8497, -2.8], [4.8497, -2.8]]
  - {type: box, label: pillar_1, center: [0.0, -2.1], size: [0.3, 0.3]}
  - {type: box, label: pillar_2, center: [1.8187, 1.05], size: [0.3, 0.3]}
  - {type: box, label: pillar_3, center: [-1.8187, 1.05], size: [0.3, 0.3]}
suite:
  split: tune
  cases:
    - {robots: 3, seed: 41}
