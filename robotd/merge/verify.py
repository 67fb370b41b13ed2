"""A merge cycle's entry points: search and verify (:func:`merge`), verify a merge found
elsewhere (:func:`verify_merge`), and the outcome they report in map-frame angles.

The search and the checks are :class:`robotd.merge.merger.Merger`'s; the knobs are
:class:`robotd.merge.params.MergeParams`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from robotd.frames import wrap_angle
from robotd.merge.evidence import Band
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.hypothesis import Hypothesis
from robotd.merge.merger import Merger
from robotd.merge.params import MergeParams

PAIR_SCORES = 12
"""A result lists each verified pair's ν and n up to this many pairs; beyond, their minima
(the wire carries at most ``net.max_entries`` scores)."""


@dataclass(frozen=True, slots=True)
class MergeOutcome:
    """The result of :func:`merge`: map-frame rotations of every map into map 0's frame."""

    accepted: bool
    rotations: dict[str, float]
    scores: dict[str, float]
    order: str
    reason: str
    compute_ms: float


def merge(maps: list[GridMap], params: MergeParams, band: Band | None = None) -> MergeOutcome:
    """Merge maps about their centres; rotations keyed by map name (map 0 excluded).
    ``band``: the distances from the centre where robots have been, whose cells are no
    symmetry-breaking evidence (:mod:`robotd.merge.evidence`)."""
    t0 = time.perf_counter()
    merger = Merger(maps, params, band)
    best, _ = merger.run()
    return outcome(merger, best, maps, t0)


def verify_merge(
    maps: list[GridMap],
    rotations: dict[str, float],
    params: MergeParams,
    band: Band | None = None,
) -> MergeOutcome:
    """Verification only of a merge found elsewhere (a peer's, §3.3.1 eq. 3.12): the
    rotations (map frame, into map 0's frame, keyed by map name) scored on our own maps by
    the checks of :meth:`Merger.check`, with no alignment search and no polish; a
    symmetric variant better supported than it (:meth:`Merger.resolve_flips`) refuses it.
    Every map but map 0 must have a rotation (KeyError otherwise); ``band`` as for
    :func:`merge`."""
    t0 = time.perf_counter()
    merger = Merger(maps, params, band)
    yaw0 = maps[0].yaw
    thetas = (0.0, *(wrap_angle(rotations[m.name] - yaw0 + m.yaw) for m in maps[1:]))
    h = Hypothesis(thetas, "shared")
    if params.symmetry_vote:
        h = merger.resolve_flips(h)
    else:
        merger.score(h)
    merger.check(h)
    if h.accepted and h.thetas != thetas:
        h.accepted, h.reason = False, f"{merger.ambiguity}: a turned variant is better supported"
    return outcome(merger, h, maps, t0, {m.name: rotations[m.name] for m in maps[1:]})


def outcome(
    merger: Merger,
    best: Hypothesis,
    maps: list[GridMap],
    t0: float,
    rotations: dict[str, float] | None = None,
) -> MergeOutcome:
    """The MergeOutcome of ``best`` (its map-frame rotations unless given) and its scores."""
    yaw0 = maps[0].yaw
    if rotations is None:
        rotations = {
            m.name: wrap_angle(th + yaw0 - m.yaw)
            for m, th in zip(maps[1:], best.thetas[1:], strict=True)
        }
    if len(best.pairs) <= PAIR_SCORES:
        scores = {f"nu{i}{j}": round(v.nu, 4) for (i, j), v in best.pairs.items()}
        scores.update({f"n{i}{j}": float(v.n) for (i, j), v in best.pairs.items()})
    else:
        scores = {
            "nu_min": round(min(v.nu for v in best.pairs.values()), 4),
            "n_min": float(min(v.n for v in best.pairs.values())),
            "pairs": float(len(best.pairs)),
        }
    scores["flip_margin"] = float(best.flip_margin)
    scores["symmetry_order"] = float(merger.order)
    scores["searched"] = float(merger.searched)
    scores["verified"] = float(len(best.pairs))
    scores["flip_votes"] = float(sum(v.votes for v in best.pairs.values()))
    return MergeOutcome(
        best.accepted, rotations, scores, best.order, best.reason,
        (time.perf_counter() - t0) * 1000.0,
    )  # fmt: skip


def warm_up(params: MergeParams) -> float:
    """Merge three tiny maps once so that numba has loaded every kernel (ms spent); a cold
    process otherwise pays that inside its first real merge."""
    t0 = time.perf_counter()
    codes = np.full((24, 24), FREE, np.uint8)
    codes[[0, -1], :] = OCC
    codes[:, [0, -1]] = OCC
    codes[5:8, 14:17] = OCC
    tiny = [GridMap(codes, 0.05, (0.0, 0.0), (0.6, 0.6), 0.0, f"w{k}") for k in range(3)]
    merge(tiny, params)
    return (time.perf_counter() - t0) * 1000.0
