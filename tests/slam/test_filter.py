"""The particle filter on a simulated room: beats odometry, and is deterministic per seed."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from robotd.slam.config import SlamConfig
from robotd.slam.rbpf import Rbpf, map_along_path
from tests.slam.support_world import (
    cast,
    loop_error,
    loop_path,
    noisy_odometry,
    relative,
    scan_angles,
)

ANGLES = scan_angles(180)


def _run(seed: int, odom_seed: int = 3, **overrides: float) -> tuple[Rbpf, np.ndarray, np.ndarray]:
    truth = loop_path(64)
    truth = np.vstack([truth, truth[:12]])  # close the loop and go on a bit
    odom = noisy_odometry(truth, odom_seed)
    rng = np.random.default_rng(100 + odom_seed)
    params = {"linearUpdate": 0.0, "angularUpdate": 0.0, "maxUrange": 10.0, "maxRange": 12.0}
    params.update(overrides)
    cfg = SlamConfig(particles=8, seed=seed, **params)
    slam = Rbpf(cfg, keep_history=True)
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        ranges = cast(p, ANGLES) + rng.normal(0.0, 0.01, ANGLES.shape)
        slam.process(0.2 * k, o, ANGLES, ranges)
    return slam, truth, odom


def _max_error(path: np.ndarray, truth: np.ndarray) -> float:
    return max(
        float(np.hypot(*(relative(path[0], p) - relative(truth[0], t))[:2]))
        for p, t in zip(path, truth, strict=True)
    )


def test_corrected_trajectory_beats_odometry() -> None:
    slam, truth, odom = _run(seed=1)
    stamps, path = slam.trajectory()
    assert path.shape == truth.shape
    assert len(stamps) == len(truth)
    assert loop_error(odom, truth) > 0.5
    assert loop_error(path, truth) < 0.1
    assert _max_error(path, truth) < 0.25 * _max_error(odom, truth)
    grid = slam.grid_map()
    assert grid.data.dtype == np.int8
    assert (grid.data == 100).sum() > 300


def test_resampling_keeps_the_filter_on_track() -> None:
    # resampleThreshold 1: resample whenever the weights are not exactly equal (eq. 2.18)
    slam, truth, _ = _run(seed=2, resampleThreshold=1.0)
    assert slam.resamples > 10
    # tiles freed as lineages die: at most one private map per particle, not one per resample
    one_map = int((slam.grids.tables[0] >= 0).sum())
    assert slam.grids.tiles_in_use <= (8 + 1) * one_map
    assert loop_error(slam.trajectory()[1], truth) < 0.1


def test_same_seed_same_result_other_seed_differs() -> None:
    a, _, _ = _run(seed=5)
    b, _, _ = _run(seed=5)
    c, _, _ = _run(seed=6)
    np.testing.assert_array_equal(a.trajectory()[1], b.trajectory()[1])
    np.testing.assert_array_equal(a.grid_map().data, b.grid_map().data)
    assert not np.array_equal(a.poses, c.poses)


def test_update_thresholds_skip_small_motions() -> None:
    cfg = SlamConfig(particles=2, linearUpdate=0.5, angularUpdate=0.4, maxUrange=10.0)
    slam = Rbpf(cfg)
    ranges = cast(np.array([4.0, 1.5, 0.0]), ANGLES)
    steps = [(0.0, 0.0), (0.2, 0.0), (0.4, 0.0), (0.6, 0.0), (0.6, 0.45)]
    done = [slam.process(float(i), np.array([4.0 + x, 1.5, th]), ANGLES, ranges).processed
            for i, (x, th) in enumerate(steps)]  # fmt: skip
    assert done == [True, False, False, True, True]
    assert slam.processed == 3
    timed = Rbpf(SlamConfig(particles=2, temporalUpdate=1.0, maxUrange=10.0))
    odom = np.array([4.0, 1.5, 0.0])
    assert [timed.process(t, odom, ANGLES, ranges).processed for t in (0.0, 0.5, 1.6)] == [
        True,
        False,
        True,
    ]


def test_extrapolate_composes_odometry_since_update() -> None:
    slam, _, odom = _run(seed=1)
    moved = odom[-1].copy()
    moved[0] += 0.3 * np.cos(moved[2])
    moved[1] += 0.3 * np.sin(moved[2])
    p = slam.extrapolate(moved)
    best = slam.best_pose()
    assert np.hypot(p[0] - best[0], p[1] - best[1]) == pytest.approx(0.3, abs=1e-9)


def _laps(slam: Rbpf, laps: int, start_lap: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Drive the loop ``laps`` times more (biased odometry, noisy scans); the scans fed."""
    truth = loop_path(64)
    rng = np.random.default_rng(7 + start_lap)
    odom = noisy_odometry(np.vstack([truth] * (start_lap + laps)), 3)[64 * start_lap :]
    scans = []
    for k, (p, o) in enumerate(zip(np.vstack([truth] * laps), odom, strict=True)):
        ranges = cast(p, ANGLES) + rng.normal(0.0, 0.01, ANGLES.shape)
        if slam.process(0.2 * (k + 64 * start_lap), o, ANGLES, ranges).processed:
            scans.append((ANGLES, ranges))
    return scans


def test_best_particles_own_map_is_the_map_of_its_path() -> None:
    cfg = SlamConfig(particles=8, seed=4, linearUpdate=0.0, angularUpdate=0.0, maxUrange=10.0)
    slam = Rbpf(cfg, keep_history=True)
    scans = _laps(slam, 1)
    assert slam.resamples > 0  # the best particle's ancestry is not its own all along
    _, path = slam.trajectory()
    own = slam.grid_map()
    rebuilt = map_along_path(cfg, slam.laser, path, scans)
    assert own.origin == rebuilt.origin
    np.testing.assert_array_equal(own.data, rebuilt.data)


def test_memory_stays_flat_lap_after_lap() -> None:
    # What a robot keeps grows with the room, not with the mission: after the room is known,
    # six more laps add nothing (slam_gmapping keeps every scan to rebuild its map).
    cfg = SlamConfig(particles=8, seed=2, linearUpdate=0.0, angularUpdate=0.0, maxUrange=10.0)
    slam = Rbpf(cfg)
    tracemalloc.start()
    try:
        _laps(slam, 2)
        slam.grid_map()
        after_two, _ = tracemalloc.get_traced_memory()
        _laps(slam, 6, start_lap=2)
        slam.grid_map()
        after_eight, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert slam.processed == 8 * 64
    assert after_eight < 1.1 * after_two
