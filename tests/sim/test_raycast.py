"""Ray casting and disc clearance: numba kernels against their numpy references and geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.sim.raycast import (
    NO_ARCS,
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
    got = cast_rays(ox, oy, ang, segs, circles, NO_ARCS)
    ref = cast_rays_reference(ox, oy, ang, segs, circles, NO_ARCS)
    assert np.isfinite(got).sum() > 300
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(got)], ref[np.isfinite(ref)], rtol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_disc_clearance_matches_reference(seed: int) -> None:
    segs, circles = random_layout(seed)
    rng = np.random.default_rng(200 + seed)
    for x, y in rng.uniform(-4, 4, (200, 2)):
        got = disc_clearance(x, y, 0.177, segs, circles, NO_ARCS)
        ref = disc_clearance_reference(x, y, 0.177, segs, circles, NO_ARCS)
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
    d = cast_rays(np.array([x]), np.array([y]), np.array([a]), segs, np.zeros((0, 4)), NO_ARCS)[0]
    hx, hy = x + d * math.cos(a), y + d * math.sin(a)
    assert max(abs(hx), abs(hy)) == pytest.approx(3.0, abs=1e-9)


def test_circle_hit_distance_and_misses() -> None:
    circles = np.array([[2.0, 0.0, 0.5, 0.0]])
    none = np.zeros((0, 5))
    d = cast_rays(np.zeros(3), np.zeros(3), np.array([0.0, math.pi, 0.3]), none, circles, NO_ARCS)
    assert d[0] == pytest.approx(1.5)
    assert math.isinf(d[1])  # behind the origin
    assert math.isinf(d[2])  # passes beside (atan(0.5/2) = 0.245 rad)
    # A ray from inside a circle does not see it.
    inside = cast_rays(np.array([2.0]), np.zeros(1), np.zeros(1), none, circles, NO_ARCS)
    assert math.isinf(inside[0])


def test_clearance_contact_point_and_empty_scene() -> None:
    segs = np.array([[1.0, -1.0, 1.0, 1.0, 3.0]])
    gap, label, px, py = disc_clearance(0.5, 0.2, 0.177, segs, np.zeros((0, 4)), NO_ARCS)
    assert gap == pytest.approx(0.5 - 0.177)
    assert (label, px, py) == (3, 1.0, pytest.approx(0.2))
    gap, label, _, _ = disc_clearance(0.0, 0.0, 0.177, np.zeros((0, 5)), np.zeros((0, 4)), NO_ARCS)
    assert math.isinf(gap)
    assert label == -1


def random_arcs(seed: int, n: int = 12) -> np.ndarray:
    """Arcs of every span, some whole circles, labels after the segments' and circles'."""
    rng = np.random.default_rng(300 + seed)
    span = rng.uniform(0.2, 2 * math.pi, n)
    span[::4] = 2 * math.pi
    return np.column_stack(
        [
            rng.uniform(-4, 4, (n, 2)),
            rng.uniform(0.2, 3.0, n),
            rng.uniform(-2 * math.pi, 2 * math.pi, n),
            span,
            np.arange(40.0, 40.0 + n),
        ]
    )


@pytest.mark.parametrize("seed", range(5))
def test_cast_rays_with_arcs_matches_reference(seed: int) -> None:
    segs, circles = random_layout(seed)
    arcs = random_arcs(seed)
    rng = np.random.default_rng(400 + seed)
    ox, oy = rng.uniform(-4, 4, 500), rng.uniform(-4, 4, 500)
    ang = rng.uniform(-math.pi, math.pi, 500)
    got = cast_rays(ox, oy, ang, segs[:3], circles[:3], arcs)
    ref = cast_rays_reference(ox, oy, ang, segs[:3], circles[:3], arcs)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(got)], ref[np.isfinite(ref)], rtol=1e-9)
    # The arcs are what most rays hit: without them the answers differ.
    alone = cast_rays(ox, oy, ang, segs[:3], circles[:3], NO_ARCS)
    assert (
        np.abs(np.where(np.isfinite(got), got, 99) - np.where(np.isfinite(alone), alone, 99)) > 1e-6
    ).sum() > 200


@pytest.mark.parametrize("seed", range(5))
def test_disc_clearance_with_arcs_matches_reference(seed: int) -> None:
    segs, circles = random_layout(seed)
    arcs = random_arcs(seed)
    rng = np.random.default_rng(500 + seed)
    labels = set()
    for x, y in rng.uniform(-4, 4, (200, 2)):
        got = disc_clearance(x, y, 0.177, segs[:3], circles[:3], arcs)
        ref = disc_clearance_reference(x, y, 0.177, segs[:3], circles[:3], arcs)
        assert got[0] == pytest.approx(ref[0], abs=1e-12)
        assert got[1] == ref[1]
        assert got[2:] == pytest.approx(ref[2:], abs=1e-9)
        labels.add(got[1])
    assert len(labels & set(range(40, 52))) >= 4


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 2.5), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_ray_inside_a_round_room_ends_on_its_wall(r0: float, phi: float, a: float) -> None:
    # A round room of radius 3 about (0.5, -0.2): every ray from inside ends on the wall.
    centre = np.array([0.5, -0.2])
    room = np.array([[*centre, 3.0, 0.0, 2 * math.pi, 0.0]])
    o = centre + r0 * np.array([math.cos(phi), math.sin(phi)])
    d = cast_rays(o[:1], o[1:], np.array([a]), np.zeros((0, 5)), np.zeros((0, 4)), room)[0]
    hit = o + d * np.array([math.cos(a), math.sin(a)])
    assert np.linalg.norm(hit - centre) == pytest.approx(3.0, abs=1e-9)
    gap, _, px, py = disc_clearance(*o, 0.177, np.zeros((0, 5)), np.zeros((0, 4)), room)
    assert gap == pytest.approx(3.0 - r0 - 0.177, abs=1e-9)
    assert np.linalg.norm(np.array([px, py]) - centre) == pytest.approx(3.0)


def test_a_partial_arc_is_missed_beyond_its_ends_and_hit_from_both_sides() -> None:
    # The upper half of a unit circle about the origin (0° to 180°).
    arc = np.array([[0.0, 0.0, 1.0, 0.0, math.pi, 7.0]])
    none_s, none_c = np.zeros((0, 5)), np.zeros((0, 4))
    up, down = math.pi / 2, -math.pi / 2
    d = cast_rays(np.zeros(3), np.zeros(3), np.array([up, down, 0.1]), none_s, none_c, arc)
    assert d[0] == pytest.approx(1.0)
    assert math.isinf(d[1])  # the lower half is open
    assert d[2] == pytest.approx(1.0)
    # From outside below, through the open half, the upper half's inside is hit.
    below = cast_rays(np.zeros(1), np.array([-2.0]), np.array([up]), none_s, none_c, arc)
    assert below[0] == pytest.approx(3.0)
    above = cast_rays(np.zeros(1), np.array([2.0]), np.array([down]), none_s, none_c, arc)
    assert above[0] == pytest.approx(1.0)
    # Below the open half, the nearest point of the arc is an end point.
    gap, label, px, py = disc_clearance(0.9, -0.5, 0.1, none_s, none_c, arc)
    assert (label, px, py) == (7, pytest.approx(1.0), pytest.approx(0.0, abs=1e-12))
    assert gap == pytest.approx(math.hypot(0.1, 0.5) - 0.1)
