# A large hall with one corner cut off, the circle (2.5 m) off the middle: walls beyond the
# lidar's useful range from most of the circle.
name: hall_cut_corner
description: "11 x 8.5 m hall with a cut corner, 2.5 m circle off the middle, medium clutter"
center: [1.5, 0.0]
circle_radius_m: 2.5
first_angle_deg: 180.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-5.0, -4.0], [6.0, -4.0], [6.0, 2.0], [3.0, 4.5], [-5.0, 4.5]]
  - {type: chair, label: chair_1, center: [1.0, 0.6], angle_deg: 10.0}
  - {type: chair, label: chair_2, center: [2.4, -0.9], angle_deg: 50.0}
  - {type: box, label: box_1, center: [-3.5, -2.5], size: [0.8, 0.5], angle_deg: -15.0}
  - {type: circle, label: pillar_1, center: [-2.5, 3.0], radius: 0.3}
suite:
  split: tune
  cases:
    - {robots: 4, seed: 10}
