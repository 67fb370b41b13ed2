"""Merge core: kernels against their references, synthetic rooms with known rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from robotd.merge import hough
from robotd.merge.config import MergeConfig
from robotd.merge.evidence import (
    Evidence,
    rival_margin,
    rival_margin_py,
    tolerance_marks,
    tolerance_marks_py,
)
from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap
from robotd.merge.hypothesis import Hypothesis, Pair
from robotd.merge.merger import Merger
from robotd.merge.params import MergeParams, params_from
from robotd.merge.raster import on_canvas, superpose, superpose_codes
from robotd.merge.similarity import Prepared, agreement_counts_py, counts, omega, scan
from robotd.merge.synthetic import robot_map, room
from robotd.merge.verify import merge


def random_map(seed: int, shape: tuple[int, int] = (60, 70)) -> GridMap:
    rng = np.random.default_rng(seed)
    codes = rng.choice([UNKNOWN, FREE, OCC], size=shape, p=[0.3, 0.55, 0.15]).astype(np.uint8)
    return GridMap(codes, 0.05, (-1.2, -1.6), (0.3, 0.1), 0.0, f"m{seed}")


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    theta=st.floats(-math.pi, math.pi),
    tx=st.floats(-0.1, 0.1),
    ty=st.floats(-0.1, 0.1),
    roi=st.booleans(),
)
@example(seed=433, theta=0.0, tx=0.075, ty=0.0, roi=False)
def test_agreement_kernel_matches_reference(
    seed: int, theta: float, tx: float, ty: float, roi: bool
) -> None:
    a, b = random_map(seed), random_map(seed + 1, (50, 80))
    pa, pb = Prepared.of(a, 2.0, 4.0), Prepared.of(b, 2.0, 4.0)
    agr, dis = counts(pa, pb, theta, roi=roi, t=(tx, ty))
    # The kernel computes in float32: a lookup exactly on a cell border may fall either way.
    # A shift of a cell and a half at 0° puts every lookup on one (seed 433, tx 0.075 m), so
    # the reference is also taken a hair to each side, and the kernel lies between.
    half = 1.0 if roi else 0.0
    hair = 1e-5
    refs = [
        agreement_counts_py(a, b, theta, half, (tx + dx, ty + dy))
        for dx in (-hair, 0.0, hair)
        for dy in (-hair, 0.0, hair)
    ]
    for got, ref in ((agr, [r[0] for r in refs]), (dis, [r[1] for r in refs])):
        assert min(ref) - 2 - 0.01 * ref[4] <= got <= max(ref) + 2 + 0.01 * ref[4]


def test_scan_is_counts_at_each_angle() -> None:
    a, b = random_map(1), random_map(2)
    pa, pb = Prepared.of(a, 2.0, 4.0), Prepared.of(b, 2.0, 4.0)
    angles = np.radians([0.0, 33.0, 181.0])
    agr, dis = scan(pa, pb, angles)
    for k, th in enumerate(angles):
        assert (int(agr[k]), int(dis[k])) == counts(pa, pb, float(th), roi=True)


def test_scan_refuses_points_beyond_the_raster() -> None:
    a, b = random_map(1), random_map(2)
    with pytest.raises(ValueError, match="beyond"):
        counts(Prepared.of(a, 2.0, 4.0), Prepared.of(b, 2.0, 0.5), 0.3, roi=False)


@pytest.mark.parametrize("r", [0, 1, 2, 3])
@pytest.mark.parametrize("room_map", [False, True])
def test_tolerance_marks_match_reference(r: int, room_map: bool) -> None:
    # random cells have few all-free windows; a robot's room map has many
    codes = maps(True, 1)[0].codes if room_map else random_map(r).codes
    marks = tolerance_marks(codes, r)
    assert np.array_equal(marks, tolerance_marks_py(codes, r))
    if room_map:
        assert np.count_nonzero(marks & 2) > 1000


def test_hough_spectrum_matches_reference() -> None:
    pts = np.random.default_rng(3).uniform(-2.5, 2.5, (300, 2))
    got = hough.hough_spectrum(pts, 180, 0.05, 4.1)
    assert np.allclose(got, hough.hough_spectrum_py(pts, 180, 0.05, 4.1))


def test_hough_correlation_peaks_at_the_rotation() -> None:
    rng = np.random.default_rng(4)
    # a few line segments: the spectrum has distinct peaks
    segs = [np.column_stack((np.linspace(-2, 2, 80), np.full(80, y))) for y in (-1.0, 0.4)]
    segs.append(np.column_stack((np.full(60, 0.7), np.linspace(-1.5, 1.5, 60))))
    segs.append(np.column_stack((np.linspace(-1, 1, 40), np.linspace(-1, 1, 40) * 0.4 + 1.2)))
    b = np.vstack(segs) + rng.normal(0, 0.01, (260, 2))
    th = math.radians(37.0)
    a = b @ np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]).T
    cc = hough.spectrum_correlation(
        hough.hough_spectrum(a, 180, 0.05, 4.1), hough.hough_spectrum(b, 180, 0.05, 4.1)
    )
    assert int(np.argmax(cc)) in (36, 37, 38)


def test_superposition_occupied_wins() -> None:
    a = np.array([[UNKNOWN, FREE, OCC, FREE]], np.uint8)
    b = np.array([[FREE, FREE, FREE, OCC]], np.uint8)
    assert superpose_codes(a, b).tolist() == [[UNKNOWN, FREE, OCC, OCC]]


FRAMES = [(0.0, 10.0), (120.0, -75.0), (240.0, 160.0)]
"""(start angle on the circle, frame rotation) of three robots, degrees."""


def truth(k: int) -> float:
    return FRAMES[k][1] - FRAMES[0][1]


def maps(objects: bool, n: int = 3, arc: float = 30.0) -> list[GridMap]:
    w = room(objects)
    return [robot_map(w, s, arc, 2.0, f, f"r{k}") for k, (s, f) in enumerate(FRAMES[:n])]


def err_deg(rot: float, k: int) -> float:
    return abs((math.degrees(rot) - truth(k) + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("method", ["similarity", "hough"])
@pytest.mark.parametrize("n", [2, 3])
def test_two_pillar_room_with_objects_merges_within_0_2_deg(method: str, n: int) -> None:
    out = merge(maps(True, n), MergeParams(method=method))
    assert out.accepted, out.reason
    for k in range(1, n):
        assert err_deg(out.rotations[f"r{k}"], k) <= 0.2


def test_merge_with_the_plain_search_of_the_report() -> None:
    # no translation search, no polish, every occupied cell in the coarse search
    out = merge(maps(True), MergeParams(translation=0.0, polish=False, coarse_subset=False))
    assert out.accepted, out.reason
    assert max(err_deg(out.rotations[f"r{k}"], k) for k in (1, 2)) <= 0.2


@pytest.mark.parametrize("objects", [True, False])
def test_coarse_subset_finds_the_coarse_peak_of_all_cells(objects: bool) -> None:
    a, b = (Prepared.of(m, 5.7) for m in maps(objects, 2))
    angles = np.radians(np.arange(360.0))
    best = [
        math.degrees(angles[int(np.argmax(omega(*scan(a, b, angles, coarse=coarse))))])
        for coarse in (False, True)
    ]
    assert len(a.roi_coarse) < 0.6 * len(a.roi)
    assert abs((best[0] - best[1] + 180.0) % 360.0 - 180.0) <= 1.0, best


@pytest.mark.parametrize("n", [2, 3])
def test_symmetric_room_without_objects_is_rejected(n: int) -> None:
    out = merge(maps(False, n), MergeParams())
    assert not out.accepted
    assert "180" in out.reason


def evidence(m: GridMap) -> Evidence:
    return Evidence(m, Prepared.of(m, 5.7).occ, 2, 3)


@pytest.mark.parametrize("rival_deg", [180.0, 90.0, -120.0])
def test_rival_margin_at_own_shifts_is_antisymmetric(rival_deg: float) -> None:
    a, b = (evidence(m) for m in maps(True, 2))
    th, t, f = math.radians(truth(1)), (0.05, -0.05), (-0.1, 0.0)
    rival = th + math.radians(rival_deg)
    margin, votes = rival_margin(a, b, th, t, rival, f)
    assert votes > 0
    assert rival_margin(a, b, rival, f, th, t) == (-margin, votes)


def test_flip_evidence_favours_truth_only_with_objects() -> None:
    for objects, expect_positive in ((True, True), (False, False)):
        a, b = (evidence(m) for m in maps(objects, 2))
        th = math.radians(truth(1))
        margin, _ = rival_margin(a, b, th, (0.0, 0.0), th + math.pi, (0.0, 0.0))
        assert (margin >= 8) == expect_positive, margin


def test_map_yaw_is_folded_into_the_rotation() -> None:
    m0, m1 = maps(True, 2)
    # the same grid, declared rotated by 20° in its map frame, needs 20° less
    # the grid rotated by 20° in its map frame: the centre moves with it
    yaw = math.radians(20.0)
    cx, cy = m1.center_cells()
    px, py = cx * m1.resolution, cy * m1.resolution
    c, s = math.cos(yaw), math.sin(yaw)
    center = (m1.origin[0] + c * px - s * py, m1.origin[1] + s * px + c * py)
    m1_rot = GridMap(m1.codes, m1.resolution, m1.origin, center, yaw, "r1")
    out = merge([m0, m1_rot], MergeParams())
    assert out.accepted, out.reason
    want = truth(1) - 20.0
    assert abs((math.degrees(out.rotations["r1"]) - want + 180.0) % 360.0 - 180.0) <= 0.2


def test_too_few_maps_is_an_error() -> None:
    with pytest.raises(ValueError, match="two maps"):
        merge(maps(True, 1), MergeParams())


def test_four_robots_merge_through_pairwise_trees() -> None:
    w = room(True)
    frames = [(0.0, 10.0), (90.0, -75.0), (180.0, 160.0), (270.0, 47.0)]
    ms = [robot_map(w, s, 30.0, 2.0, f, f"r{k}") for k, (s, f) in enumerate(frames)]
    out = merge(ms, MergeParams())
    assert out.accepted, out.reason
    for k in range(1, 4):
        want = frames[k][1] - frames[0][1]
        got = math.degrees(out.rotations[f"r{k}"])
        assert abs((got - want + 180.0) % 360.0 - 180.0) <= 0.2


def test_cropping_keeps_geometry() -> None:
    m = maps(True, 1)[0]
    padded = np.zeros((m.height + 40, m.width + 30), np.uint8)
    padded[10 : 10 + m.height, 20 : 20 + m.width] = m.codes
    big = GridMap(padded, m.resolution, (m.origin[0] - 1.0, m.origin[1] - 0.5), m.center)
    small = big.cropped()
    assert small.height < big.height
    assert small.width < big.width
    ref = Prepared.of(m, 5.7).occ
    assert np.allclose(np.sort(Prepared.of(small, 5.7).occ, axis=0), np.sort(ref, axis=0))


def test_superposition_kernel_matches_canvas_reference() -> None:
    a, b = maps(True, 2)
    half_cells = 40
    prep = [Prepared.of(m, 5.7) for m in (a, b)]
    canvas, occ = superpose(*prep, 0.7, (0.05, -0.05), half_cells * a.resolution)
    got = canvas.codes
    assert np.allclose(occ, canvas.occupied_offsets(), atol=1e-6)
    ref = superpose_codes(
        on_canvas(a, half_cells, a.resolution, 0.0, (0.0, 0.0)),
        on_canvas(b, half_cells, a.resolution, 0.7, (0.05, -0.05)),
    )
    centre = np.arange(2 * half_cells) + 0.5 - half_cells
    ref[np.hypot(*np.meshgrid(centre, centre)) > half_cells] = UNKNOWN
    assert (got != UNKNOWN).sum() > 1000
    # the kernel floors by truncation on its padded rasters: a lookup on a border may differ
    assert np.count_nonzero(got != ref) <= 3


@settings(max_examples=15, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    phi=st.sampled_from([180.0, 90.0, 120.0, -72.0]),
    tx=st.floats(-0.1, 0.1),
    ty=st.floats(-0.1, 0.1),
    fx=st.floats(-0.1, 0.1),
    fy=st.floats(-0.1, 0.1),
    band=st.sampled_from([None, (0.8, 1.4), (1.7, 2.6)]),
)
def test_rival_margin_kernel_matches_reference(
    theta: float,
    phi: float,
    tx: float,
    ty: float,
    fx: float,
    fy: float,
    band: tuple[float, float] | None,
) -> None:
    a, b = maps(True, 2)
    ev = [Evidence(m, Prepared.of(m, 5.7).occ, 2, 3, band) for m in (a, b)]
    rival = theta + math.radians(phi)
    got = rival_margin(ev[0], ev[1], theta, (tx, ty), rival, (fx, fy))
    ref = rival_margin_py(a, b, theta, (tx, ty), rival, (fx, fy), 2, 3, band)
    # float32 cell offsets in the kernel: a point on a cell border may fall either way
    assert abs(got[0] - ref[0]) <= 3
    assert abs(got[1] - ref[1]) <= 3


def test_worse_fit_of_an_ambiguous_merge_is_refused() -> None:
    # made-up hypotheses: the local rivals (the maps turned a few degrees) are not theirs
    merger = Merger(maps(True, 2), MergeParams(local_rivals=False))

    def hyp(deg: float, nu: float, margin: int) -> Hypothesis:
        pairs = {(0, 1): Pair(nu, 900, 0, 0)}
        return Hypothesis((0.0, math.radians(deg)), f"at {deg}", pairs, margin)

    better, worse, apart = hyp(10.0, 0.75, 4), hyp(12.5, 0.5, 8), hyp(20.0, 0.5, 8)
    hyps = [better, worse, apart]
    for h in hyps:
        merger.check(h)
    assert [h.accepted for h in hyps] == [False, True, True]
    merger.refuse_worse_fits_of_ambiguous(hyps)
    # 2.5° from an ambiguous better fit: the same evidence; 10° away: another merge
    assert [h.accepted for h in hyps] == [False, False, True]
    assert "better fit at 10.0" in worse.reason


def test_a_pair_whose_evidence_dissents_refuses_the_merge() -> None:
    merger = Merger(maps(True, 3), MergeParams(pair_dissent=2, local_rivals=False))

    def hyp(flips: tuple[int, int, int]) -> Hypothesis:
        pairs = {
            k: Pair(0.7, 900, f, 20) for k, f in zip(((0, 1), (0, 2), (1, 2)), flips, strict=True)
        }
        return Hypothesis((0.0, 1.0, 2.0), "h", pairs, 20)

    agreeing, silent, dissenting = hyp((30, 10, 4)), hyp((30, 10, -1)), hyp((30, 10, -2))
    for h in (agreeing, silent, dissenting):
        merger.check(h)
    assert agreeing.accepted
    assert silent.accepted
    assert not dissenting.accepted
    assert "pair 12 dissents by 2" in dissenting.reason


def test_params_from_converts_each_config_field() -> None:
    # MergeParams takes its defaults from MergeConfig; params_from must carry every field
    # across, degrees to radians, whatever its value
    cfg = MergeConfig(
        nu_min=0.5, n_min=50, flip_min=3, pair_dissent=1, sum_margin=0.1, roi_size=4.0,
        coarse_step_deg=2.0, fine_step_deg=0.2, fine_span_deg=2.0, translation_search=0.2,
        translation_step=0.1, vote_cells=1, mirror_cells=2, symmetry_min=0.5,
        precision_margin=0.01, method="hough",
    )  # fmt: skip
    assert params_from(MergeConfig()) == MergeParams()
    assert params_from(cfg) == MergeParams(
        method="hough", roi_size=4.0, nu_min=0.5, n_min=50, flip_min=3, pair_dissent=1,
        sum_margin=0.1, coarse_step=math.radians(2.0), fine_step=math.radians(0.2),
        fine_span=math.radians(2.0), translation=0.2, translation_step=0.1, vote_cells=1,
        mirror_cells=2, symmetry_min=0.5, precision_margin=0.01,
    )  # fmt: skip


def test_polish_climbs_back_from_a_few_degrees_off() -> None:
    # an ROI hypothesis several degrees off (a centre error tilts the ROI fit) used to be
    # polished by two passes of ±1° and accepted 1.8° off; the polish now runs until it
    # stops moving
    merger = Merger(maps(True, 3), MergeParams())
    off = (0.0, math.radians(truth(1) + 3.5), math.radians(truth(2) - 0.5))
    h = Hypothesis(off, "3.5° off")
    merger.score(h)
    polished = merger.polish(h)
    assert polished.converged
    assert max(err_deg(polished.thetas[k], k) for k in (1, 2)) <= 0.5


def test_two_maps_need_their_fit_to_be_sharp() -> None:
    merger = Merger(maps(True, 2), MergeParams(nu_min=0.0))  # the fit's level aside
    right = Hypothesis((0.0, math.radians(truth(1))), "right")
    tilted = Hypothesis((0.0, math.radians(truth(1) + 2.5)), "2.5° off")
    for h in (right, tilted):
        merger.score(h)
        h.flip_margin = 50
        merger.check(h)
    assert merger.sharpness(right) > 0.0 > merger.sharpness(tilted)
    assert right.accepted, right.reason
    assert not tilted.accepted
    assert tilted.reason.startswith("imprecise")
