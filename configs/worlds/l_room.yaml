# An L-shaped room: the upper right quarter is missing, and the circle sits in the lower
# left arm, so the centre is far off the room's middle and the right arm is seen from afar.
name: l_room
description: "L-shaped room, centre in one arm, a chair inside the circle, a box and a pillar outside"
center: [-1.5, -0.5]
circle_radius_m: 1.2
first_angle_deg: -60.0
objects:
  - type: polyline
    label: wall
    closed: true
    points: [[-4.0, -3.0], [3.0, -3.0], [3.0, 0.5], [0.5, 0.5], [0.5, 3.0], [-4.0, 3.0]]
  - {type: chair, label: chair_1, center: [-1.6, -0.4], angle_deg: 25.0}
  - {type: box, label: box_1, center: [2.0, -1.8], size: [0.5, 0.4], angle_deg: 10.0}
  - {type: circle, label: pillar_1, center: [-3.3, 2.3], radius: 0.2}
suite:
  split: tune
  cases:
    - {robots: 3, seed: 2, subsets: [smoke]}
    - {robots: 5, seed: 3}
