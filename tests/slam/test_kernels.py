"""The numba kernels of robotd.slam against their plain-Python references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.slam.grid import NO_HIT, TiledGrids, register_scan_reference
from robotd.slam.likelihood import (
    Beams,
    beam_errors,
    beam_errors_reference,
    evaluate_poses,
    likelihood_reference,
    score_reference,
)
from robotd.slam.motion import (
    motion_log_density,
    motion_log_density_reference,
    motion_sigmas,
)
from robotd.slam.rbpf import effective_sample_size, normalized_weights, systematic_resample
from robotd.slam.scanmatch import (
    fit_proposal,
    fit_proposal_reference,
    hill_climb,
    hill_climb_reference,
    sample_offsets,
)
from tests.slam.support_world import cast, scan_angles

LASER = np.array([0.1, -0.05, 0.0])
ANGLES = scan_angles(48)


def _grid_with_scans(trace_free: bool, poses: list[tuple[float, float, float]]) -> TiledGrids:
    g = TiledGrids(1, 0.05, -1.0, -1.0, 9.0, 7.0)
    for p in poses:
        pose = np.array(p)
        ranges = cast(_laser_pose(pose), ANGLES)
        g.register(np.zeros(1, np.intp), pose, LASER, ANGLES, ranges, 30.0, 5.0, trace_free)
    return g


def _laser_pose(pose: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array(
        [pose[0] + c * LASER[0] - s * LASER[1], pose[1] + s * LASER[0] + c * LASER[1], pose[2]]
    )


@pytest.mark.parametrize("trace_free", [True, False])
def test_register_scan_matches_reference(trace_free: bool) -> None:
    poses = [(2.0, 2.0, 0.3), (5.5, 4.0, -2.0), (6.5, 1.0, 1.0)]
    g = _grid_with_scans(trace_free, poses)
    h, w = g.shape
    cnt = np.zeros((h, w, 2), np.int64)
    sums = np.zeros((h, w, 2))
    for p in poses:
        pose = np.array(p)
        ranges = cast(_laser_pose(pose), ANGLES)
        register_scan_reference(
            cnt, sums, g.ox, g.oy, g.delta, pose, LASER, ANGLES, ranges, 30.0, 5.0, trace_free
        )
    got_cnt, got_mean = g.counts(0)
    np.testing.assert_array_equal(got_cnt, cnt)
    hit = cnt[..., 0] > 0
    np.testing.assert_allclose(got_mean[hit], sums[hit] / cnt[..., :1][hit], atol=1e-5)
    assert np.all(got_mean[~hit] == NO_HIT)
    if not trace_free:
        assert np.array_equal(got_cnt[..., 0], got_cnt[..., 1])  # hits only


def _errors_setup() -> tuple[TiledGrids, Beams, np.ndarray]:
    g = _grid_with_scans(False, [(2.0, 2.0, 0.3), (2.3, 2.1, 0.5), (5.5, 4.0, -2.0)])
    pose = np.array([2.15, 2.02, 0.42])
    ranges = cast(_laser_pose(pose + np.array([0.02, -0.01, 0.01])), ANGLES)
    ranges[::7] = 0.0  # invalid beams are skipped
    ranges[3] = 40.0  # beyond maxUrange
    return g, Beams.prepare(ANGLES, ranges, 5.0, 0), pose


def test_beam_errors_score_and_likelihood_match_reference() -> None:
    g, beams, pose = _errors_setup()
    cnt, mean = g.counts(0)
    want = beam_errors_reference(cnt, mean, g.ox, g.oy, g.delta, pose, LASER, beams, 1)
    got = np.empty(len(ANGLES))
    table = g.tables[0]
    grid = (table, g.mean, g.ox, g.oy, g.delta)
    beam_errors(*grid, pose, LASER, beams.ca, beams.sa, beams.ranges, beams.use, 1, got)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert (got >= 0).sum() >= 15
    assert np.all(got[~beams.use] == -1.0)
    # several poses in one pass: each as if alone
    poses = pose + np.array([[0.0, 0.0, 0.0], [0.03, -0.02, 0.01], [-0.05, 0.04, -0.02]])
    scores, liks = np.empty(3), np.empty(3)
    beam_args = (LASER, beams.ca, beams.sa, beams.ranges, beams.use, 1)
    evaluate_poses(*grid, poses, 3, *beam_args, 0.05, False, scores)
    evaluate_poses(*grid, poses, 3, *beam_args, 0.075, True, liks)
    for p, sc, lik in zip(poses, scores, liks, strict=True):
        e = beam_errors_reference(cnt, mean, g.ox, g.oy, g.delta, p, LASER, beams, 1)
        assert sc == pytest.approx(score_reference(e, 0.05), rel=1e-9)
        assert lik == pytest.approx(likelihood_reference(e, beams.use, 0.075), rel=1e-9)


def test_lskip_uses_every_other_beam() -> None:
    b = Beams.prepare(ANGLES, np.ones(len(ANGLES)), 5.0, 1)
    assert b.use.sum() == len(ANGLES) // 2
    assert b.use[0]
    assert not b.use[1]


@pytest.mark.parametrize("reliability", [(0.0, 0.0), (300.0, 50.0)])
def test_hill_climb_matches_reference_and_recovers_offset(
    reliability: tuple[float, float],
) -> None:
    g, beams, _ = _errors_setup()
    cnt, mean = g.counts(0)

    def score(p: np.ndarray) -> float:
        e = beam_errors_reference(cnt, mean, g.ox, g.oy, g.delta, p, LASER, beams, 1)
        return score_reference(e, 0.05)

    truth = np.array([2.17, 2.01, 0.43])
    init = truth + np.array([0.06, -0.04, 0.03])
    want_pose, want_score = hill_climb_reference(score, init, 0.05, 0.05, 3, *reliability)
    out = np.empty(3)
    got_score = hill_climb(
        g.tables[0], g.mean, g.ox, g.oy, g.delta, init, LASER, beams.ca, beams.sa,
        beams.ranges, beams.use, 1, 0.05, 0.05, 0.05, 3, *reliability, out,
    )  # fmt: skip
    np.testing.assert_allclose(out, want_pose, atol=1e-9)
    assert got_score == pytest.approx(want_score, rel=1e-9)
    assert got_score >= score(init)


def test_fit_proposal_matches_reference() -> None:
    g, beams, pose = _errors_setup()
    cnt, grid_mean = g.counts(0)
    offsets = sample_offsets(0.01, 0.01, 0.005, 0.005)
    assert offsets.shape == (27, 3)
    prev = np.array([1.9, 1.95, 0.35])
    u = np.array([0.25, 0.05, 0.07])
    sigma = motion_sigmas(u, 0.1, 0.2, 0.1, 0.2)

    def lik(p: np.ndarray) -> float:
        e = beam_errors_reference(cnt, grid_mean, g.ox, g.oy, g.delta, p, LASER, beams, 1)
        return likelihood_reference(e, beams.use, 0.075)

    def mot(p: np.ndarray) -> float:
        return motion_log_density_reference(prev, u, sigma, p)

    want_mean, want_cov, want_eta = fit_proposal_reference(lik, mot, pose, offsets)
    mean, cov = np.empty(3), np.empty((3, 3))
    log_eta = fit_proposal(
        g.tables[0], g.mean, g.ox, g.oy, g.delta, pose, LASER, beams.ca, beams.sa,
        beams.ranges, beams.use, 1, 0.075, offsets, prev, u, sigma, mean, cov,
    )  # fmt: skip
    np.testing.assert_allclose(mean, want_mean, atol=1e-9)
    np.testing.assert_allclose(cov, want_cov, atol=1e-12)
    assert log_eta == pytest.approx(want_eta, rel=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-15)


finite = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite))
def test_motion_density_matches_reference(prev: tuple[float, ...], pose: tuple[float, ...]) -> None:
    u = np.array([0.3, -0.1, 0.2])
    sigma = motion_sigmas(u, 0.1, 0.2, 0.1, 0.2)
    p, q = np.array(prev), np.array(pose)
    want = motion_log_density_reference(p, u, sigma, q)
    assert motion_log_density(p, u, sigma, q) == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_motion_sigmas_follow_gmapping() -> None:
    s = motion_sigmas(np.array([1.0, 0.0, 0.5]), 0.1, 0.2, 0.1, 0.2)
    np.testing.assert_allclose(s, [0.1 + 0.05, 0.05 + 0.03, 0.1 + 0.2])
    assert np.all(motion_sigmas(np.zeros(3), 0.1, 0.2, 0.1, 0.2) > 0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-50.0, 0.0), min_size=2, max_size=40), st.floats(0.0, 0.999))
def test_systematic_resample_counts(logs: list[float], u0: float) -> None:
    w = normalized_weights(np.array(logs), 3.0)
    assert w.sum() == pytest.approx(1.0)
    assert 1.0 <= effective_sample_size(w) <= len(logs) + 1e-9
    idx = systematic_resample(w, u0)
    assert idx.shape == (len(logs),)
    assert np.all(np.diff(idx) >= 0)
    counts = np.bincount(idx, minlength=len(logs))
    assert np.all(np.abs(counts - w * len(logs)) < 1.0 + 1e-9)
