"""Hill-climbing scan matcher and the sampled Gaussian proposal (report eqs. 2.13-2.17).

``hill_climb`` is gmapping's ``ScanMatcher::optimize``: from the initial guess, try a step
forward, back, left, right and a turn each way; move to the best improvement; halve the steps
whenever nothing improves, and stop after ``iterations`` halvings without improvement. It
finds the peak of the likelihood, i.e. the region L of eq. 2.13. The move straight back to
the previous pose is not tried again (its score is the one just beaten), and the other
moves are scored in one pass over the beams. As in gmapping, the score may be weighed by
how far a move strays from the initial guess (``m_angularOdometryReliability`` and
``m_linearOdometryReliability``, off in slam_gmapping).

``fit_proposal`` then evaluates K poses on a grid around that peak (llsamplerange/step,
lasamplerange/step) with the observation likelihood times the odometry motion model, and
returns mean (eq. 2.14), covariance (eq. 2.15) and log normaliser eta (eq. 2.16), which is
the particle's weight factor (eq. 2.17).

``propose`` runs steps 1-5 of the report for every particle in one call; copies of one
particle (just resampled: the same pose on the same map) share the match and the fit and
differ only in their draw. A match that strays from the odometry's guess by more than
``match_gate`` standard deviations of the motion model (``strays``; not in gmapping) is
treated as no match: the pose is drawn from the motion model, weighed by the likelihood at
the guess.

numba's on-disk cache is checked against each function's own file only: after editing
likelihood.py, motion.py or grid.py, delete robotd/slam/__pycache__/*.nb[ic] or these
kernels keep the old code inlined.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import Float32Array, FloatArray, IndexArray, Int32Array
from robotd.slam.heading import pull_heading
from robotd.slam.likelihood import Beams, beam_errors, evaluate_poses
from robotd.slam.motion import compose, motion_log_density, sample_motion

RELOCALISE_STEP_XY = 0.1
RELOCALISE_STEP_THETA = math.radians(2.0)
RELOCALISE_REFINED = 5
STRAY_FLOOR_M = 0.1
"""A match within this of the odometry's guess never strays (:func:`strays`): updated at
every scan (the log benchmarks), the motion model's deviations are millimetres, less than
what the lidar's noise alone moves a match by."""


@njit(cache=True, nogil=True, inline="always")
def _odometry_gain(
    pose: FloatArray, init: FloatArray, angular_reliability: float, linear_reliability: float
) -> float:
    """gmapping's odo_gain: exp(-a dtheta^2) exp(-l drho^2) from the initial guess."""
    gain = 1.0
    if angular_reliability > 0.0:
        dth = (pose[2] - init[2] + math.pi) % (2.0 * math.pi) - math.pi
        gain *= math.exp(-angular_reliability * dth * dth)
    if linear_reliability > 0.0:
        dx, dy = pose[0] - init[0], pose[1] - init[1]
        gain *= math.exp(-linear_reliability * (dx * dx + dy * dy))
    return gain


@njit(cache=True, nogil=True, inline="always")
def strays(
    prev: FloatArray, guess: FloatArray, peak: FloatArray, motion_sigma: FloatArray, gate: float
) -> bool:
    """Whether a match moved the position from the odometry's ``guess`` by more than
    ``gate`` of the motion model's standard deviations (x, y in the frame of ``prev``, the
    pose before the step, where ``motion_sigma`` holds) and by more than STRAY_FLOOR_M;
    ``gate`` <= 0: never.

    Where the map holds the position along one axis only (a wall in a hall whose far
    walls are out of range or not yet mapped), the hill climb may walk along that axis on
    the few beams that newly overlap the map: 0.73 m back in 1 m on hall_large
    (docs/slam.md). A match that far from what the wheels say is not believed.
    """
    if gate <= 0.0:
        return False
    dx, dy = peak[0] - guess[0], peak[1] - guess[1]
    if dx * dx + dy * dy <= STRAY_FLOOR_M * STRAY_FLOOR_M:
        return False
    c, s = math.cos(prev[2]), math.sin(prev[2])
    along = (c * dx + s * dy) / motion_sigma[0]
    across = (-s * dx + c * dy) / motion_sigma[1]
    return bool(along * along + across * across > gate * gate)


@njit(cache=True, nogil=True)
def hill_climb(
    table: Int32Array,
    mean: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    init: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    sigma: float,
    lstep: float,
    astep: float,
    iterations: int,
    angular_reliability: float,
    linear_reliability: float,
    out: FloatArray,
) -> float:
    """Best pose into ``out``; returns its score (0 when no beam matched anything).

    ``init`` and ``out`` float64 ``(3,)`` (x, y metres, θ radians in the map); ``lstep``
    (metres) and ``astep`` (radians) the first step sizes, halved whenever no move improves
    until ``iterations`` halvings are done; the grid, beam and ``sigma`` arguments as for
    :func:`robotd.slam.likelihood.evaluate_poses`.
    """
    trials = np.empty((6, 3))
    moves = np.empty(6, np.int64)
    scores = np.empty(6)
    current = init.copy()
    trials[0] = current
    evaluate_poses(
        table, mean, ox, oy, delta, trials, 1, laser, ca, sa, ranges, use, kernel, sigma,
        False, scores,
    )  # fmt: skip
    current_score = scores[0]
    best_score = -1.0
    ldelta, adelta = lstep, astep
    refinement = 0
    came = -1  # the move that led to ``current``; its opposite leads back
    while True:
        if best_score >= current_score:
            refinement += 1
            ldelta *= 0.5
            adelta *= 0.5
        best_score = current_score
        m = 0
        for move in range(6):
            if came >= 0 and move == came ^ 1:
                continue
            trials[m, 0], trials[m, 1], trials[m, 2] = current[0], current[1], current[2]
            if move == 0:
                trials[m, 0] += ldelta
            elif move == 1:
                trials[m, 0] -= ldelta
            elif move == 2:
                trials[m, 1] -= ldelta
            elif move == 3:
                trials[m, 1] += ldelta
            elif move == 4:
                trials[m, 2] += adelta
            else:
                trials[m, 2] -= adelta
            moves[m] = move
            m += 1
        evaluate_poses(
            table, mean, ox, oy, delta, trials, m, laser, ca, sa, ranges, use, kernel, sigma,
            False, scores,
        )  # fmt: skip
        winner = -1
        for j in range(m):
            sc = scores[j] * _odometry_gain(
                trials[j], init, angular_reliability, linear_reliability
            )
            if sc > current_score:
                current_score = sc
                winner = j
        came = -1
        if winner >= 0:
            current[0] = trials[winner, 0]
            current[1] = trials[winner, 1]
            current[2] = trials[winner, 2]
            came = int(moves[winner])
        if not (current_score > best_score or refinement < iterations):
            break
    out[:] = current
    return float(best_score)


@njit(cache=True, nogil=True)
def fit_proposal(
    table: Int32Array,
    mean: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    peak: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    lsigma: float,
    offsets: FloatArray,
    prev: FloatArray,
    odom_delta: FloatArray,
    motion_sigma: FloatArray,
    mean_out: FloatArray,
    cov: FloatArray,
) -> float:
    """Gaussian fit of likelihood x motion model over ``peak + offsets`` (eqs. 2.14-2.16).

    Writes mean and covariance; returns log eta. Weights are taken relative to their maximum
    so that the exponentials cannot underflow.

    ``peak``, ``prev`` (the particle's pose before the step), ``odom_delta`` (the odometry
    increment in ``prev``'s frame) and ``motion_sigma`` (its standard deviations) float64
    ``(3,)``, metres and radians; ``offsets`` float64 ``(K, 3)`` (:func:`sample_offsets`);
    ``lsigma`` (m²) divides each beam's squared error in the log likelihood; ``mean_out``
    float64 ``(3,)`` and ``cov`` float64 ``(3, 3)`` (m², m·rad, rad²) are written in place;
    the grid and beam arguments as for :func:`robotd.slam.likelihood.evaluate_poses`.
    """
    k = offsets.shape[0]
    xs = np.empty((k, 3))
    for j in range(k):
        for d in range(3):
            xs[j, d] = peak[d] + offsets[j, d]
    logs = np.empty(k)
    evaluate_poses(
        table, mean, ox, oy, delta, xs, k, laser, ca, sa, ranges, use, kernel, lsigma, True,
        logs,
    )  # fmt: skip
    for j in range(k):
        logs[j] += motion_log_density(prev, odom_delta, motion_sigma, xs[j])
    top = logs.max()
    eta = 0.0
    mean_out[:] = 0.0
    for j in range(k):
        w = math.exp(logs[j] - top)
        eta += w
        for d in range(3):
            mean_out[d] += w * xs[j, d]
    mean_out /= eta
    cov[:, :] = 0.0
    for j in range(k):
        w = math.exp(logs[j] - top) / eta
        for a in range(3):
            for b in range(3):
                cov[a, b] += w * (xs[j, a] - mean_out[a]) * (xs[j, b] - mean_out[b])
    return float(top + math.log(eta))


@njit(cache=True, nogil=True, inline="always")
def gaussian_draw(mu: FloatArray, cov: FloatArray, normals: FloatArray, out: FloatArray) -> None:
    """``mu + L normals`` with L the Cholesky factor of ``cov``; a pivot that is not
    positive (a degenerate fit) contributes nothing along its axis. ``mu``, ``normals``
    (standard normal draws) and ``out`` float64 ``(3,)``, ``cov`` float64 ``(3, 3)``; the
    angle of ``out`` is wrapped to [-π, π)."""
    l00 = math.sqrt(max(cov[0, 0], 0.0))
    l10 = cov[1, 0] / l00 if l00 > 1e-12 else 0.0
    l20 = cov[2, 0] / l00 if l00 > 1e-12 else 0.0
    l11 = math.sqrt(max(cov[1, 1] - l10 * l10, 0.0))
    l21 = (cov[2, 1] - l20 * l10) / l11 if l11 > 1e-12 else 0.0
    l22 = math.sqrt(max(cov[2, 2] - l20 * l20 - l21 * l21, 0.0))
    out[0] = mu[0] + l00 * normals[0]
    out[1] = mu[1] + l10 * normals[0] + l11 * normals[1]
    t = mu[2] + l20 * normals[0] + l21 * normals[1] + l22 * normals[2]
    out[2] = (t + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, nogil=True)
def propose(
    tables: Int32Array,
    mean: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    poses: FloatArray,
    copy_of: IndexArray,
    odom_delta: FloatArray,
    motion_sigma: FloatArray,
    draws: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    sigma: float,
    lsigma: float,
    lstep: float,
    astep: float,
    iterations: int,
    angular_reliability: float,
    linear_reliability: float,
    minimum_score: float,
    offsets: FloatArray,
    heading_information: float,
    valley: FloatArray,
    gate: float,
    log_eta: FloatArray,
) -> tuple[int, int]:
    """Steps 1-5 for every particle: ``poses`` are replaced by the new poses, ``log_eta``
    receives the weight factors; returns how many scan matches succeeded, and how many
    were refused because they strayed from the odometry (:func:`strays`, ``gate``).

    ``copy_of[i]`` is an earlier particle with the same pose and map as particle i (or -1):
    its match and fit are reused. When the matcher finds nothing (score at most
    ``minimum_score``) or its peak strays from the odometry by more than ``gate`` standard
    deviations, the pose is drawn from the motion model alone.

    For N particles: ``tables`` int32 ``(N, tiles_y, tiles_x)``, each particle's tile slots
    in the shared pool ``mean`` float32 ``(slots, TILE, TILE, 2)``; ``poses`` float64
    ``(N, 3)`` (metres, radians, in the map), replaced in place; ``copy_of`` int64 ``(N,)``;
    ``draws`` float64 ``(N, 3)`` standard normal draws; ``log_eta`` float64 ``(N,)``,
    written. ``odom_delta`` and ``motion_sigma`` as for :func:`fit_proposal`; ``sigma``
    (the score's, m²), ``lstep``, ``astep``, ``iterations`` and the reliabilities as for
    :func:`hill_climb`; ``lsigma`` and ``offsets`` as for :func:`fit_proposal`; the beam
    arguments as for :func:`robotd.slam.likelihood.evaluate_poses`. With
    ``heading_information`` at least 0 each fit's mean is pulled towards the odometry's
    heading by :func:`robotd.slam.heading.pull_heading` (``valley`` float64 ``(2,)``); a
    negative value leaves the fits as gmapping's.
    """
    n = poses.shape[0]
    fits = np.empty((n, 3))
    covs = np.empty((n, 3, 3))
    matched_fit = np.zeros(n, np.bool_)
    strayed = np.zeros(n, np.bool_)
    peak = np.empty(3)
    work = np.empty((1, 3))
    lik = np.empty(1)
    new = np.empty(3)
    matched = 0
    for i in range(n):
        prev = poses[i].copy()
        j = copy_of[i]
        if j >= 0 and matched_fit[j]:
            fits[i] = fits[j]
            covs[i] = covs[j]
            log_eta[i] = log_eta[j]
            matched_fit[i] = True
        elif j >= 0 and strayed[j]:
            strayed[i] = True
        else:
            guess = compose(prev, odom_delta)
            table = tables[i]
            score = hill_climb(
                table, mean, ox, oy, delta, guess, laser, ca, sa, ranges, use, kernel, sigma,
                lstep, astep, iterations, angular_reliability, linear_reliability, peak,
            )  # fmt: skip
            if score > minimum_score:
                if strays(prev, guess, peak, motion_sigma, gate):
                    strayed[i] = True
                else:
                    log_eta[i] = fit_proposal(
                        table, mean, ox, oy, delta, peak, laser, ca, sa, ranges, use, kernel,
                        lsigma, offsets, prev, odom_delta, motion_sigma, fits[i], covs[i],
                    )  # fmt: skip
                    if heading_information >= 0.0:
                        pull_heading(
                            fits[i], guess[2], motion_sigma[2], heading_information, valley
                        )
                    matched_fit[i] = True
        if matched_fit[i]:
            matched += 1
            gaussian_draw(fits[i], covs[i], draws[i], new)
        else:
            new[:] = sample_motion(prev, odom_delta, motion_sigma, draws[i])
            # a strayed match is weighed where the wheels say, not at a draw the same
            # biased map would pick
            work[0] = compose(prev, odom_delta) if strayed[i] else new
            evaluate_poses(
                tables[i], mean, ox, oy, delta, work, 1, laser, ca, sa, ranges, use, kernel,
                lsigma, True, lik,
            )  # fmt: skip
            log_eta[i] = lik[0] + motion_log_density(prev, odom_delta, motion_sigma, work[0])
        poses[i] = new
    return matched, int(strayed.sum())


def relocalise(
    table: Int32Array,
    mean: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    beams: Beams,
    laser: FloatArray,
    kernel: int,
    sigma: float,
    predicted: FloatArray,
    reach_xy: float,
    reach_theta: float,
) -> tuple[FloatArray, float]:
    """The pose near ``predicted`` (within ``reach_xy`` metres and ``reach_theta``
    radians) where a scan fits the map best, and the fraction of its beams that end
    within two cells of a hit there (what says whether to believe it).

    Poses on a grid over the window (a tenth of a metre, two degrees: the score is smooth
    on that scale) are scored, and the best few are refined by the hill climber.

    ``predicted`` float64 ``(3,)`` (metres, radians, in the map); the grid arguments as for
    :func:`robotd.slam.likelihood.evaluate_poses`. Returns the pose, float64 ``(3,)``.
    """
    steps = max(1, math.ceil(reach_xy / RELOCALISE_STEP_XY))
    turns = max(1, math.ceil(reach_theta / RELOCALISE_STEP_THETA))
    lin = np.linspace(-reach_xy, reach_xy, 2 * steps + 1)
    ang = np.linspace(-reach_theta, reach_theta, 2 * turns + 1)
    gx, gy, gt = np.meshgrid(lin, lin, ang, indexing="ij")
    c, s = math.cos(predicted[2]), math.sin(predicted[2])
    candidates = np.column_stack(
        (
            predicted[0] + c * gx.ravel() - s * gy.ravel(),
            predicted[1] + s * gx.ravel() + c * gy.ravel(),
            predicted[2] + gt.ravel(),
        )
    )
    scores = np.empty(candidates.shape[0])
    ca, sa, ranges, use = beams.ca, beams.sa, beams.ranges, beams.use
    evaluate_poses(
        table, mean, ox, oy, delta, candidates, candidates.shape[0], laser, ca, sa, ranges,
        use, kernel, sigma, False, scores,
    )  # fmt: skip
    best, best_score = np.asarray(predicted, np.float64).copy(), -1.0
    peak = np.empty(3)
    for k in np.argsort(-scores)[:RELOCALISE_REFINED]:
        score = hill_climb(
            table, mean, ox, oy, delta, candidates[k], laser, ca, sa, ranges, use, kernel,
            sigma, 0.05, 0.05, 5, 0.0, 0.0, peak,
        )  # fmt: skip
        if score > best_score:
            best, best_score = peak.copy(), score
    errors = np.empty(ranges.shape[0])
    beam_errors(table, mean, ox, oy, delta, best, laser, ca, sa, ranges, use, kernel, errors)
    close = (errors >= 0.0) & (errors <= (2.0 * delta) ** 2)
    return best, float(close.sum() / max(int(beams.use.sum()), 1))


def sample_offsets(
    llsamplerange: float, llsamplestep: float, lasamplerange: float, lasamplestep: float
) -> FloatArray:
    """The K pose offsets of the proposal grid (x, y over the linear range, theta angular):
    float64 ``(K, 3)``, metres and radians; ranges and steps in the same units."""
    nl = round(llsamplerange / llsamplestep) if llsamplestep > 0 else 0
    na = round(lasamplerange / lasamplestep) if lasamplestep > 0 else 0
    lin = np.arange(-nl, nl + 1) * llsamplestep
    ang = np.arange(-na, na + 1) * lasamplestep
    gx, gy, gt = np.meshgrid(lin, lin, ang, indexing="ij")
    return np.ascontiguousarray(np.column_stack((gx.ravel(), gy.ravel(), gt.ravel())))


def hill_climb_reference(
    score: Callable[[FloatArray], float],
    init: FloatArray,
    lstep: float,
    astep: float,
    iterations: int,
    angular_reliability: float = 0.0,
    linear_reliability: float = 0.0,
) -> tuple[FloatArray, float]:
    """Plain-Python :func:`hill_climb` over any score function of a pose."""
    moves = [(1, 0, 0), (-1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1)]

    def gain(p: FloatArray) -> float:
        dth = math.remainder(float(p[2] - init[2]), 2.0 * math.pi)
        drho = float((p[0] - init[0]) ** 2 + (p[1] - init[1]) ** 2)
        return math.exp(-angular_reliability * dth * dth - linear_reliability * drho)

    current = np.array(init, dtype=np.float64)
    current_score = score(current)
    best_score = -1.0
    ldelta, adelta = lstep, astep
    refinement = 0
    came: int | None = None
    while True:
        if best_score >= current_score:
            refinement += 1
            ldelta, adelta = ldelta * 0.5, adelta * 0.5
        best_score = current_score
        best, winner = current, None
        for k, (mx, my, mt) in enumerate(moves):
            if came is not None and k == came ^ 1:
                continue  # straight back to where the last move came from
            trial = current.copy()
            trial += np.array([mx * ldelta, my * ldelta, mt * adelta])
            sc = score(trial) * gain(trial)
            if sc > current_score:
                current_score, best, winner = sc, trial, k
        current, came = best, winner
        if not (current_score > best_score or refinement < iterations):
            return current, best_score


def fit_proposal_reference(
    log_likelihood: Callable[[FloatArray], float],
    log_motion: Callable[[FloatArray], float],
    peak: FloatArray,
    offsets: FloatArray,
) -> tuple[FloatArray, FloatArray, float]:
    """Plain-Python eqs. 2.14-2.16: mean, covariance and log eta."""
    xs = peak + offsets
    logs = np.array([log_likelihood(x) + log_motion(x) for x in xs])
    top = logs.max()
    w = np.exp(logs - top)
    eta = w.sum()
    mean = (w[:, None] * xs).sum(axis=0) / eta
    d = xs - mean
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0) / eta
    return mean, cov, float(top + math.log(eta))
