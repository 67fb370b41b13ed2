"""Map merging about the shared scene centre (§3.3).

- ``grid``: the three-state view of a map (unknown/free/occupied) with its centre.
- ``similarity``: ω̃ (eq. 3.11) by rotating occupied cells; brute force 1° + 0.1°.
- ``hough``: rotation candidates from Hough spectra (eq. 2.24), verified by ω̃.
- ``evidence``: symmetry-breaking votes deciding θ against θ + 180°.
- ``verify``: the merge orders (eq. 3.10), whole-map checks (eq. 3.12), N robots.
- ``worker``: the ``merge`` plugin; ``offline``: ``robotd merge`` on map_server files;
  ``mapfile``: the map_server reader; ``synthetic``: the report's room for tests/bench.
"""
