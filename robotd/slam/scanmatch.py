"""Hill-climbing scan matcher and the sampled Gaussian proposal (report eqs. 2.13-2.17).

``hill_climb`` is gmapping's ``ScanMatcher::optimize``: from the initial guess, try a step
forward, back, left, right and a turn each way; move to the best improvement; halve the steps
whenever nothing improves, and stop after ``iterations`` halvings without improvement. It
finds the peak of the likelihood, i.e. the region L of eq. 2.13.

``fit_proposal`` then evaluates K poses on a grid around that peak (llsamplerange/step,
lasamplerange/step) with the observation likelihood times the odometry motion model, and
returns mean (eq. 2.14), covariance (eq. 2.15) and log normaliser eta (eq. 2.16), which is
the particle's weight factor (eq. 2.17).

numba's on-disk cache is checked against each function's own file only: after editing
likelihood.py or motion.py, delete robotd/slam/__pycache__/*.nb[ic] or these kernels keep
the old code inlined.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.slam.likelihood import scan_likelihood, scan_score
from robotd.slam.motion import motion_log_density

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]


@njit(cache=True, nogil=True)
def hill_climb(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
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
    out: FloatArray,
) -> float:
    """Best pose into ``out``; returns its score (0 when no beam matched anything)."""
    work = np.empty(ranges.shape[0])
    current = init.copy()
    trial = np.empty(3)
    current_score = scan_score(
        table, acc, cnt, ox, oy, delta, current, laser, ca, sa, ranges, use, kernel, sigma, work
    )
    best_score = -1.0
    ldelta, adelta = lstep, astep
    refinement = 0
    while True:
        if best_score >= current_score:
            refinement += 1
            ldelta *= 0.5
            adelta *= 0.5
        best_score = current_score
        best_x, best_y, best_t = current[0], current[1], current[2]
        for move in range(6):
            trial[0], trial[1], trial[2] = current[0], current[1], current[2]
            if move == 0:
                trial[0] += ldelta
            elif move == 1:
                trial[0] -= ldelta
            elif move == 2:
                trial[1] -= ldelta
            elif move == 3:
                trial[1] += ldelta
            elif move == 4:
                trial[2] += adelta
            else:
                trial[2] -= adelta
            sc = scan_score(
                table,
                acc,
                cnt,
                ox,
                oy,
                delta,
                trial,
                laser,
                ca,
                sa,
                ranges,
                use,
                kernel,
                sigma,
                work,
            )
            if sc > current_score:
                current_score = sc
                best_x, best_y, best_t = trial[0], trial[1], trial[2]
        current[0], current[1], current[2] = best_x, best_y, best_t
        if not (current_score > best_score or refinement < iterations):
            break
    out[:] = current
    return best_score


@njit(cache=True, nogil=True)
def fit_proposal(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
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
    mean: FloatArray,
    cov: FloatArray,
) -> float:
    """Gaussian fit of likelihood x motion model over ``peak + offsets`` (eqs. 2.14-2.16).

    Writes mean and covariance; returns log eta. Weights are taken relative to their maximum
    so that the exponentials cannot underflow.
    """
    k = offsets.shape[0]
    work = np.empty(ranges.shape[0])
    logs = np.empty(k)
    xs = np.empty((k, 3))
    for j in range(k):
        for d in range(3):
            xs[j, d] = peak[d] + offsets[j, d]
        logs[j] = scan_likelihood(
            table,
            acc,
            cnt,
            ox,
            oy,
            delta,
            xs[j],
            laser,
            ca,
            sa,
            ranges,
            use,
            kernel,
            lsigma,
            work,
        ) + motion_log_density(prev, odom_delta, motion_sigma, xs[j])
    top = logs.max()
    eta = 0.0
    mean[:] = 0.0
    for j in range(k):
        w = math.exp(logs[j] - top)
        eta += w
        for d in range(3):
            mean[d] += w * xs[j, d]
    mean /= eta
    cov[:, :] = 0.0
    for j in range(k):
        w = math.exp(logs[j] - top) / eta
        for a in range(3):
            for b in range(3):
                cov[a, b] += w * (xs[j, a] - mean[a]) * (xs[j, b] - mean[b])
    return float(top + math.log(eta))


def sample_offsets(
    llsamplerange: float, llsamplestep: float, lasamplerange: float, lasamplestep: float
) -> FloatArray:
    """The K pose offsets of the proposal grid (x, y over the linear range, theta angular)."""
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
) -> tuple[FloatArray, float]:
    """Plain-Python :func:`hill_climb` over any score function of a pose."""
    moves = [(1, 0, 0), (-1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1)]
    current = np.array(init, dtype=np.float64)
    current_score = score(current)
    best_score = -1.0
    ldelta, adelta = lstep, astep
    refinement = 0
    while True:
        if best_score >= current_score:
            refinement += 1
            ldelta, adelta = ldelta * 0.5, adelta * 0.5
        best_score = current_score
        best = current
        for mx, my, mt in moves:
            trial = current + np.array([mx * ldelta, my * ldelta, mt * adelta])
            sc = score(trial)
            if sc > current_score:
                current_score, best = sc, trial
        current = best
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
