"""Copy-on-write tiles, growth and the ROS int8 export of robotd.slam.grid."""

from __future__ import annotations

import itertools

import numpy as np

from robotd.slam.grid import TILE, VISITS_LIMIT, TiledGrids, bresenham

ANGLES = np.linspace(-np.pi / 2, np.pi / 2, 31)
LASER = np.zeros(3)


def _register(
    g: TiledGrids,
    particle: int,
    pose: np.ndarray,
    angles: np.ndarray,
    ranges: np.ndarray,
    max_range: float,
    max_urange: float,
    trace_free: bool,
) -> int:
    return g.register(
        np.array([particle]), pose, LASER, angles, ranges, max_range, max_urange, trace_free
    )


def test_bresenham_is_connected_and_inclusive() -> None:
    cells = bresenham(0, 0, 7, -3)
    assert cells[0] == (0, 0)
    assert cells[-1] == (7, -3)
    for (a, b), (c, d) in itertools.pairwise(cells):
        assert max(abs(a - c), abs(b - d)) == 1


def test_resample_shares_tiles_and_writes_copy_on_write() -> None:
    g = TiledGrids(3, 0.05, -2.0, -2.0, 2.0, 2.0)
    _register(g, 0, np.zeros(3), ANGLES, np.full(31, 1.5), 10.0, 10.0, True)
    before = g.tiles_in_use
    g.resample(np.array([0, 0, 0]))
    assert g.tiles_in_use == before  # only the tables were copied
    assert np.array_equal(g.tables[0], g.tables[2])
    snapshot = g.counts(0)[0].copy()
    _register(g, 1, np.array([0.3, 0.2, 1.0]), ANGLES, np.full(31, 1.2), 10.0, 10.0, True)
    np.testing.assert_array_equal(g.counts(0)[0], snapshot)  # particle 0 untouched
    np.testing.assert_array_equal(g.counts(2)[0], snapshot)
    assert g.counts(1)[0].sum() > snapshot.sum()
    assert g.tiles_in_use > before
    assert not np.array_equal(g.tables[1], g.tables[0])
    # dropping particle 1's lineage frees its private tiles for reuse
    g.resample(np.array([0, 0, 2]))
    assert g.tiles_in_use == before


def test_grid_grows_to_cover_far_scans() -> None:
    g = TiledGrids(2, 0.05, -1.0, -1.0, 1.0, 1.0)
    h0, w0 = g.shape
    _register(g, 0, np.array([0.0, 0.0, 0.0]), ANGLES, np.full(31, 6.0), 10.0, 10.0, True)
    h, w = g.shape
    assert h > h0
    assert w > w0
    assert g.ox <= -0.1
    assert g.ox + w * g.delta >= 6.0
    assert g.oy <= -6.0
    assert h % TILE == 0
    assert w % TILE == 0
    occ = g.occupancy(0, 0.25)
    assert (occ == 100).sum() >= 20
    assert g.occupancy(1, 0.25).max() == -1  # the other particle saw nothing


def test_occupancy_int8_convention() -> None:
    g = TiledGrids(1, 0.1, -1.0, -1.0, 3.0, 1.0)
    # one beam along +x, twice: the end cell is hit, the cells before it are free
    angles, ranges = np.array([0.0]), np.array([2.0])
    for _ in range(2):
        _register(g, 0, np.array([0.05, 0.05, 0.0]), angles, ranges, 10.0, 10.0, True)
    occ = g.occupancy(0, 0.25)
    row = int((0.05 - g.oy) / g.delta)
    x0, x_end = int((0.05 - g.ox) / g.delta), int((2.05 - g.ox) / g.delta)
    assert occ.dtype == np.int8
    assert np.all(occ[row, x0:x_end] == 0)
    assert occ[row, x_end] == 100
    assert occ[row + 2, x0] == -1
    # a beam past maxUrange (along +y) clears free space up to maxUrange, marks no hit
    _register(g, 0, np.array([0.05, 0.05, 0.0]), np.array([np.pi / 2]), np.array([9.0]),
               10.0, 0.5, True)  # fmt: skip
    occ = g.occupancy(0, 0.25)
    col = int((0.05 - g.ox) / g.delta)
    y = lambda v: int((v - g.oy) / g.delta)  # noqa: E731
    assert np.all(occ[y(0.1) : y(0.55) + 1, col] == 0)
    assert occ[y(0.8), col] == -1


def test_counts_stay_bounded_over_a_long_mission_and_keep_their_ratio() -> None:
    """Issue 14's soak: the map update's encode grew by half from 1 h to 4 h of robot time
    (side by side, 14.6 → 21.5 ms), because a cell's (hits, visits) grow without bound and
    compress worse. Past VISITS_LIMIT both are halved, so they stay bounded and the
    occupancy ratio, and the map, stay as they were."""
    g = TiledGrids(1, 0.1, -1.0, -1.0, 3.0, 1.0)
    angles, ranges = np.array([0.0]), np.array([2.0])
    pose = np.array([0.05, 0.05, 0.0])
    _register(g, 0, pose, angles, ranges, 10.0, 10.0, True)
    first = g.occupancy(0, 0.25).copy()
    for _ in range(10_000):  # a few hours of one cell next to a robot
        _register(g, 0, pose, angles, ranges, 10.0, 10.0, True)
    cnt, _ = g.counts(0)
    assert cnt.max() <= VISITS_LIMIT < 10_000
    row, x_end = int((0.05 - g.oy) / g.delta), int((2.05 - g.ox) / g.delta)
    hits, visits = cnt[row, x_end]
    assert hits == visits  # the end cell: hit by every beam, before and after halving
    np.testing.assert_array_equal(g.occupancy(0, 0.25), first)
