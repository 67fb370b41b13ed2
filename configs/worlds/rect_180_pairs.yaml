# A rectangular room whose objects come in pairs 180° apart about the centre: the whole
# scene is 180° symmetric (like Table 3.1's scene 6, in another room and layout).
name: rect_180_pairs
description: "8 x 5.5 m room, two chairs and two boxes in 180°-symmetric pairs"
center: [0.0, 0.0]
circle_radius_m: 1.3
first_angle_deg: -90.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-4.0, -2.75], [4.0, -2.75], [4.0, 2.75], [-4.0, 2.75]]
  - {type: chair, label: chair_1, center: [0.4, 0.3], angle_deg: 10.0}
  - {type: chair, label: chair_2, center: [-0.4, -0.3], angle_deg: 190.0}
  - {type: box, label: box_1, center: [2.9, 1.6], size: [0.5, 0.3], angle_deg: 20.0}
  - {type: box, label: box_2, center: [-2.9, -1.6], size: [0.5, 0.3], angle_deg: 200.0}
suite:
  split: holdout
  cases:
    - {robots: 2, seed: 26}
    - {robots: 4, seed: 27}
