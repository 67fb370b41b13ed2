"""The gyro's heading where a scan does not constrain rotation (docs/slam.md, "Simulated
rooms: the heading in a round room").

A round wall matches itself turned about its centre: the scan matcher's hill climb may turn
the pose along that valley on little more than noise, and the map comes out turned. The
Kobuki's gyro knows the heading change far better than such a scan. gmapping weighs every
match by a fixed ``angularOdometryReliability``, which also pulls well-constrained matches
towards the odometry (and costs every other room 7-50 % more translation error). Here the
scan's own geometry says how much it constrains rotation, and the gyro weighs in by that:

- :func:`scan_heading_constraint` linearises point-to-line matching about the robot: each
  endpoint ``p`` with surface normal ``n`` (from its neighbours) gives the row
  ``g = (n_x, n_y, p × n)`` of the residual's Jacobian in (x, y, θ). Of the information
  ``J = Σ g gᵀ / σ²`` it keeps what rotation retains once the translation is free (the Schur
  complement ``J_θθ - J_θt J_tt⁻¹ J_tθ``, rad⁻²) and the translation that best follows a
  turn (``-J_tt⁻¹ J_tθ``, m/rad in the robot's frame): the valley's direction.
- :func:`pull_heading` fuses a match with the odometry's heading in information form: the
  heading moves towards the odometry's by ``P / (I + P)`` (``P = 1/σ_odom²``), and the
  position along the valley with it. A well-constrained scan (I ≫ P) is left as it is.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from robotd.arrays import FloatArray
from robotd.slam.motion import compose, wrap

NEIGHBOUR_GAP_BEAMS = 4.0
"""Neighbours farther apart than this many beam spacings (at their range), plus 2 cm, lie
on different surfaces: that endpoint gets no normal."""
FREE_TRANSLATION = 0.05
"""A translation held by less than this share of the best-held one counts as free."""
MIN_NORMALS = 10
"""Fewer endpoints with a normal than this: the scan says nothing of its rotation."""


def scan_heading_constraint(
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: np.ndarray,
    point_sigma: float,
) -> tuple[float, FloatArray]:
    """``(information, valley)`` of one scan: the rotation's information once translation
    is free (rad⁻²) and the translation that follows a unit turn (float64 ``(2,)``, m/rad,
    robot frame).

    ``laser`` float64 ``(3,)`` the laser's pose on the robot (its angle 0); ``ca``, ``sa``,
    ``ranges`` float64 ``(B,)`` and ``use`` bool ``(B,)`` as in
    :class:`robotd.slam.likelihood.Beams`, in scan order; ``point_sigma`` (m) the matching
    noise of one endpoint.
    """
    valid = use & (ranges > 0.0)
    x = laser[0] + ranges * ca
    y = laser[1] + ranges * sa
    spacing = float(np.median(np.abs(np.diff(np.arctan2(sa, ca))))) if len(ca) > 1 else 0.0
    # central differences along the scan: the tangent at i from i - 1 to i + 1
    both = valid[:-2] & valid[2:] & valid[1:-1]
    tx, ty = x[2:] - x[:-2], y[2:] - y[:-2]
    gap = np.hypot(tx, ty)
    near = gap <= 2.0 * NEIGHBOUR_GAP_BEAMS * spacing * ranges[1:-1] + 0.02
    ok = both & near & (gap > 0.0)
    if int(ok.sum()) < MIN_NORMALS:
        return 0.0, np.zeros(2)
    nx, ny = -ty[ok] / gap[ok], tx[ok] / gap[ok]
    px, py = x[1:-1][ok], y[1:-1][ok]
    g = np.stack([nx, ny, px * ny - py * nx], axis=1)
    info = g.T @ g / (point_sigma * point_sigma)
    # J_tt's pseudo-inverse: a translation the scan hardly holds (along a corridor) is not
    # one a turn is followed by; its noise would otherwise be divided by almost nothing.
    values, vectors = np.linalg.eigh(info[:2, :2])
    kept = values > FREE_TRANSLATION * values[-1]
    inverse = (vectors[:, kept] / values[kept]) @ vectors[:, kept].T
    follow = -inverse @ info[:2, 2]
    rotation = float(info[2, 2] + info[2, :2] @ follow)
    return max(rotation, 0.0), follow


@njit(cache=True, nogil=True, inline="always")
def pull_heading(
    pose: FloatArray, odom_theta: float, odom_sigma: float, information: float, valley: FloatArray
) -> None:
    """Move ``pose`` (float64 ``(3,)``, map frame, in place) towards the odometry's heading
    ``odom_theta`` (rad, σ ``odom_sigma``) by the weight the scan's ``information`` (rad⁻²)
    leaves it, along the ``valley`` (m/rad, robot frame) of :func:`scan_heading_constraint`."""
    prior = 1.0 / max(odom_sigma * odom_sigma, 1e-12)
    turn = wrap(odom_theta - pose[2]) * prior / (information + prior)
    pose[:] = compose(pose, np.array([valley[0] * turn, valley[1] * turn, turn]))
