"""Map merging about the shared scene centre (§3.3).

- ``grid``: the three-state view of a map (unknown/free/occupied) with its centre.
- ``similarity``: ω̃ (eq. 3.11) by rotating occupied cells; brute force 1° + 0.1°.
- ``hough``: rotation candidates from Hough spectra (eq. 2.24), verified by ω̃.
- ``evidence``: the scene's rotational symmetry read off the maps, and the
  symmetry-breaking votes deciding θ against each symmetric rival θ + 360°k/n.
- ``verify``: the merge orders (eq. 3.10), whole-map checks (eq. 3.12), N robots.
- ``worker``: the merge cycle and the merge in use (tracker, shared merges);
  ``plugin``: the ``merge`` plugin; ``offline``: ``robotd merge`` on map_server files;
  ``mapfile``: map_server files; ``synthetic``: rooms of any symmetry for tests/bench;
  ``cases``: merge cases (folders + truth) from buildings' logs (``buildings``) and
  synthetic rooms.
"""
