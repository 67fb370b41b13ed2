# The dense set-up of the report's earlier online and offline experiments (§3.3.3: "four or
# five objects were present around the center ... approximately equally distributed to each
# side of the scene"). Not a row of Table 3.1.
name: dense
description: "Five objects around the centre, spread to every side (the §3.3.1-3.3.2 runs)"
extends: room
objects:
  - {type: chair, label: chair_1, center: [0.75, 0.35], angle_deg: 20.0}
  - {type: chair, label: chair_2, center: [-0.2, 0.8], angle_deg: -10.0}
  - {type: box, label: box_1, center: [-0.6, -0.5], size: [0.30, 0.22], angle_deg: 15.0}
  - {type: box, label: overturned_chair, center: [0.3, -0.65], size: [0.80, 0.45], angle_deg: -20.0}
  - {type: circle, label: bin, center: [-0.85, 0.15], radius: 0.15}
suite: {split: tune, cases: [{robots: 4, seed: 109}]}
