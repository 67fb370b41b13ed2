"""Rotation hypotheses from Hough spectra (§3.3.2, eqs 2.22-2.24, after Carpin [7]).

The discrete Hough transform of a ROI's occupied cells (ρ = x cos θ + y sin θ about the
centre, eq. 2.22) is reduced to its spectrum HS(k) = Σ_i H(i, k)² (eq. 2.24), which keeps
only line directions. Rotating a map by θ shifts its spectrum by θ, so the peaks of the
circular cross-correlation of two spectra are rotation candidates. Line directions repeat
every 180°, so each peak τ stands for τ and τ + 180°; all of them are refined on the ROI
(0.1° steps) and ranked by ω̃ on the whole maps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit

from robotd.arrays import FloatArray, Points
from robotd.merge.similarity import Candidate, Prepared, circular_peaks, omega, refine

"""Centre-relative points, metres (float32 or float64)."""

N_THETA = 180
"""Spectrum bins over [0°, 180°): 1° each, as in the report."""


@njit(cache=True, nogil=True)
def hough_spectrum(pts: Points, n_theta: int, rho_res: float, rho_max: float) -> FloatArray:
    """HS(k) = Σ_i H(i, k)² of the points (eq. 2.24), θ_k = k·180°/n_theta."""
    n_rho = math.ceil(2.0 * rho_max / rho_res) + 1
    acc = np.zeros(n_rho, np.float64)
    hs = np.zeros(n_theta, np.float64)
    for k in range(n_theta):
        th = math.pi * k / n_theta
        c, s = math.cos(th), math.sin(th)
        acc[:] = 0.0
        for p in range(pts.shape[0]):
            i = math.floor((pts[p, 0] * c + pts[p, 1] * s + rho_max) / rho_res)
            if 0 <= i < n_rho:
                acc[i] += 1.0
        hs[k] = np.sum(acc * acc)
    return hs


def hough_spectrum_py(pts: Points, n_theta: int, rho_res: float, rho_max: float) -> FloatArray:
    """Plain-numpy reference of :func:`hough_spectrum` (tests compare the two)."""
    n_rho = math.ceil(2.0 * rho_max / rho_res) + 1
    th = np.pi * np.arange(n_theta) / n_theta
    rho = pts[:, :1] * np.cos(th)[None, :] + pts[:, 1:2] * np.sin(th)[None, :]
    idx = np.floor((rho + rho_max) / rho_res).astype(np.int64)
    hs = np.zeros(n_theta)
    for k in range(n_theta):
        col = idx[:, k]
        col = col[(col >= 0) & (col < n_rho)]
        hs[k] = float(np.sum(np.bincount(col, minlength=n_rho).astype(np.float64) ** 2))
    return hs


def spectrum_correlation(hs_a: FloatArray, hs_b: FloatArray) -> FloatArray:
    """CC(τ) = Σ_k HS_A(k) HS_B(k - τ) of the zero-mean, unit-norm spectra (circular)."""

    def norm(h: FloatArray) -> FloatArray:
        z = h - h.mean()
        n = float(np.linalg.norm(z))
        return np.asarray(z / n if n > 0 else z, np.float64)

    a, b = norm(hs_a), norm(hs_b)
    return np.asarray(np.real(np.fft.ifft(np.fft.fft(a) * np.conj(np.fft.fft(b)))), np.float64)


def align_hough(
    a: Prepared,
    b: Prepared,
    *,
    fine_step: float,
    fine_span: float,
    verify: Callable[[float], tuple[int, int]],
    max_peaks: int = 8,
    refine_top: int = 3,
) -> list[Candidate]:
    """Candidates from the correlation peaks (both τ and τ + 180°), best whole-map ω̃ first;
    only the ``refine_top`` best of them get the 0.1° refinement."""
    rho_max = a.half * math.sqrt(2.0) + a.map.resolution
    hs_a = hough_spectrum(a.roi, N_THETA, a.map.resolution, rho_max)
    b_in = b.reach[np.all(np.abs(b.reach) <= b.half, axis=1)]
    hs_b = hough_spectrum(np.ascontiguousarray(b_in), N_THETA, a.map.resolution, rho_max)
    cc = spectrum_correlation(hs_a, hs_b)
    step = math.pi / N_THETA
    raw = [base for k in circular_peaks(cc, max_peaks) for base in (k * step, k * step + math.pi)]
    # rank the 1° candidates on the whole maps, refine the best few, rank those again
    ranked = sorted(raw, key=lambda th: -float(omega(*verify(th))))[:refine_top]
    scored = []
    for base in ranked:
        c = refine(a, b, base, max(fine_span, step), fine_step)
        scored.append((float(omega(*verify(c.theta))), c))
    scored.sort(key=lambda sc: -sc[0])
    return [c for _, c in scored]
