# A hexagonal room with three pillars 120° apart: 120° symmetric about the centre (the
# hexagon alone would be 60° symmetric), nothing else to tell the thirds apart.
name: hexagon_120
description: "Hexagonal room (circumradius 4 m), three pillars 120° apart, no object"
center: [0.0, 0.0]
circle_radius_m: 1.6
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[4.0, 0.0], [2.0, 3.4641], [-2.0, 3.4641], [-4.0, 0.0], [-2.0, -3.4641],
             [2.0, -3.4641]]
  - {type: circle, label: pillar_1, center: [2.2517, 1.3], radius: 0.2}
  - {type: circle, label: pillar_2, center: [-2.2517, 1.3], radius: 0.2}
  - {type: circle, label: pillar_3, center: [0.0, -2.6], radius: 0.2}
suite:
  split: holdout
  cases:
    - {robots: 3, seed: 34}
