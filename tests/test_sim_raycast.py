"""Ray casting and disc clearance: numba kernels against their numpy references and geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.sim.raycast import (
    cast_rays,
    cast_rays_reference,
    disc_clearance,
    disc_clearance_reference,
)


def random_layout(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    segs = np.column_stack([rng.uniform(-4, 4, (25, 4)), np.arange(25.0)])
    circles = np.column_stack(
        [rng.uniform(-4, 4, (15, 2)), rng.uniform(0.005, 0.4, 15), np.arange(25.0, 40.0)]
    )
    return segs, circles


@pytest.mark.parametrize("seed", range(5))
def test_cast_rays_matches_reference(seed: int) -> None:
    segs, circles = random_layout(seed)
    rng = np.random.default_rng(100 + seed)
    ox, oy = rng.uniform(-4, 4, 500), rng.uniform(-4, 4, 500)
    ang = rng.uniform(-math.pi, math.pi, 500)
    got = cast_rays(ox, oy, ang, segs, circles)
    ref = cast_rays_reference(ox, oy, ang, segs, circles)
    assert np.isfinite(got).sum() > 300
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(got)], ref[np.isfinite(ref)], rtol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_disc_clearance_matches_reference(seed: int) -> None:
    segs, circles = random_layout(seed)
    rng = np.random.default_rng(200 + seed)
    for x, y in rng.uniform(-4, 4, (200, 2)):
        got = disc_clearance(x, y, 0.177, segs, circles)
        ref = disc_clearance_reference(x, y, 0.177, segs, circles)
        assert got[0] == pytest.approx(ref[0], abs=1e-12)
        assert got[1] == ref[1]
        assert got[2:] == pytest.approx(ref[2:], abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-math.pi, math.pi),
)
def test_ray_to_a_wall_square_has_the_cosine_distance(x: float, y: float, a: float) -> None:
    # A 6 x 6 square of walls around the origin.
    c = [(-3, -3), (3, -3), (3, 3), (-3, 3)]
    segs = np.array([[*c[i], *c[(i + 1) % 4], 0.0] for i in range(4)])
    d = cast_rays(np.array([x]), np.array([y]), np.array([a]), segs, np.zeros((0, 4)))[0]
    hx, hy = x + d * math.cos(a), y + d * math.sin(a)
    assert max(abs(hx), abs(hy)) == pytest.approx(3.0, abs=1e-9)


def test_circle_hit_distance_and_misses() -> None:
    circles = np.array([[2.0, 0.0, 0.5, 0.0]])
    none = np.zeros((0, 5))
    d = cast_rays(np.zeros(3), np.zeros(3), np.array([0.0, math.pi, 0.3]), none, circles)
    assert d[0] == pytest.approx(1.5)
    assert math.isinf(d[1])  # behind the origin
    assert math.isinf(d[2])  # passes beside (atan(0.5/2) = 0.245 rad)
    # A ray from inside a circle does not see it.
    inside = cast_rays(np.array([2.0]), np.zeros(1), np.zeros(1), none, circles)
    assert math.isinf(inside[0])


def test_clearance_contact_point_and_empty_scene() -> None:
    segs = np.array([[1.0, -1.0, 1.0, 1.0, 3.0]])
    gap, label, px, py = disc_clearance(0.5, 0.2, 0.177, segs, np.zeros((0, 4)))
    assert gap == pytest.approx(0.5 - 0.177)
    assert (label, px, py) == (3, 1.0, pytest.approx(0.2))
    gap, label, _, _ = disc_clearance(0.0, 0.0, 0.177, np.zeros((0, 5)), np.zeros((0, 4)))
    assert math.isinf(gap)
    assert label == -1
