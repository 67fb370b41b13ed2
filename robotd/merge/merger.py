"""Hypotheses for a set of maps and their verification on the whole maps (§3.3.1, eqs 3.10, 3.12).

For three maps the three merge orders of eq. 3.10 each give a hypothesis (the third map is
aligned to the superposition of the first two, occupied winning); every pairwise alignment
also gives tree-shaped hypotheses (θ_k = θ_0k, or θ_0j + θ_jk), which is how N > 3 maps are
merged. A hypothesis is a rotation per map into map 0's frame, so it is consistent around
every cycle by construction; its checks are:

* whole-map ω̃ ν_ij ≥ ν_min and agr + dis ≥ n_min for every pair (eq. 3.12);
* no turn of any subset of the maps by a symmetry angle of the scene (180°, and 90°,
  120°, ... when the maps show such symmetry: evidence.py) is as well supported by the
  symmetry-breaking evidence: turning one map changes all pairs it belongs to, so a weak
  pair is outvoted by the others — the cycle argument against a symmetric error on one pair;
* and no pair's own evidence is against its relative angle by ``pair_dissent`` votes or
  more: when the pairs disagree, one map's evidence is not to be trusted (a corrupted map's
  ghost walls look like symmetry-breaking objects), and outvoting it is a guess;
* in a round room, no map turned by 9-15° is as well supported
  (:meth:`Merger.local_margin`): the symmetry rivals are 30° apart there and a merge a few
  degrees off beats them all;
* the best hypothesis must beat every distinct accepted rival by a margin in Σν.

Angles are radians in the grids' axes here; :func:`merge` reports map-frame angles.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from robotd.arrays import Int64Array
from robotd.frames import wrap_angle
from robotd.merge import hough
from robotd.merge.evidence import Band, Evidence, rival_margin, symmetry_order
from robotd.merge.grid import GridMap
from robotd.merge.hypothesis import Hypothesis, Pair, verified_pairs
from robotd.merge.params import MergeParams
from robotd.merge.raster import superpose
from robotd.merge.similarity import (
    Candidate,
    Prepared,
    align_similarity,
    counts,
    omega,
    omega_of,
    poses_of,
    scan_poses,
    shift_grid,
)

TWO_PI = 2.0 * math.pi
POLISH_SLACK_NU = 0.15
POLISH_SLACK_N = 0.7
POLISH_PASSES = 8
"""Polish passes (each ±fine_span) before a hypothesis counts as unconverged."""
PRECISION_SPAN = math.radians(3.0)
"""How far from a two-map merge's angle its sharpness looks (:meth:`Merger.sharpness`)."""
EXHAUSTIVE_VARIANTS = 4096
""":meth:`Merger.resolve_flips` weighs every symmetric variant of a hypothesis up to this
many (order^(n-1)); beyond, it climbs to the best one map at a time."""
LOCAL_TURNS = tuple(math.radians(sign * deg) for deg in (6.0, 9.0, 12.0, 15.0) for sign in (1, -1))
"""The turns of one map by which :meth:`Merger.local_margin` tries the near rivals of a
merge: from just past the precision a merge is held to (2°, with the maps' own heading
errors of 1-3°) up to half the finest symmetry rivals' spacing (30° in a round room).
6° was chosen on the tune scene round_hall (real time: 1492 → 103 cycles with a wrong merge
in use); it refuses right merges of perfect maps of rooms whose rotation only a small pillar
pins down (synthetic round rooms: 24 of 48 off-centre, 42 of 60 centred; 9°: 16 and 11).
"""


class Merger:
    """Prepared maps plus the memoised pairwise work of one merge cycle."""

    def __init__(self, maps: list[GridMap], params: MergeParams, band: Band | None = None) -> None:
        """``band``: where robots have been (:mod:`robotd.merge.evidence`), if known."""
        if len(maps) < 2:
            raise ValueError("merging needs at least two maps")
        maps = [m.cropped() for m in maps]
        self.maps = maps
        self.p = params
        res = max(m.resolution for m in maps)
        self.disc = 0.5 * params.roi_size * math.sqrt(2.0) + 2.0 * res
        """Radius of the superpositions: the ROI's circumcircle and a margin."""
        self.radius = (
            max(max(m.extent() for m in maps), self.disc + res)
            + math.sqrt(2.0) * params.translation
            + 2.0 * res
        )
        """What the rasters cover: every map, a superposition, each moved by a shift."""
        self.prep = [Prepared.of(m, params.roi_size, self.radius) for m in maps]
        self.evidence = (
            [
                Evidence(m, pr.occ, params.vote_cells, params.mirror_cells, band)
                for m, pr in zip(maps, self.prep, strict=True)
            ]
            if params.symmetry_vote
            else []
        )
        self.order = symmetry_order(self.evidence, params.symmetry_min) if self.evidence else 1
        """The scene's rotational symmetry: every hypothesis has order - 1 symmetric rivals
        θ + 2πk/order for each map (none without the symmetry vote)."""
        self.rivals = [TWO_PI * k / self.order for k in range(self.order)]
        self.pairs = verified_pairs(len(maps))
        self.neighbours = [
            sorted({j for p in self.pairs if k in p for j in p} - {k}) for k in range(len(maps))
        ]
        """The maps each map is verified (and polished) against."""
        self.searched = 0
        """Alignments searched this cycle (the cost that :func:`verified_pairs` bounds)."""
        self._fits: dict[tuple[int, int, int], tuple[int, int, tuple[float, float]]] = {}
        self._margins: dict[tuple[int, int, int], tuple[Int64Array, Int64Array]] = {}
        shifts = shift_grid(params.translation, params.translation_step)
        self.shift_poses = np.array([(0.0, tx, ty) for tx, ty in shifts])
        """(0, tx, ty) for every shift of the translation search; a pair fills in its angle."""

    # -- alignment ------------------------------------------------------------------------
    def align(self, a: Prepared, b: Prepared) -> Candidate:
        """Best rotation of B into A on A's ROI, by the configured method."""
        p = self.p
        self.searched += 1
        if p.method == "hough":
            # candidates are ranked on the whole maps; a superposition only exists on its ROI
            whole = a in self.prep and b in self.prep
            cands = hough.align_hough(
                a, b, fine_step=p.fine_step, fine_span=p.fine_span,
                verify=lambda th: counts(a, b, th, roi=not whole),
            )  # fmt: skip
            return cands[0]
        return align_similarity(
            a, b, coarse_step=p.coarse_step, fine_step=p.fine_step, fine_span=p.fine_span,
            coarse_subset=p.coarse_subset,
        )  # fmt: skip

    def superposed(self, i: int, j: int, c: Candidate) -> Prepared:
        """Map j rotated into map i and superposed with it, over i's ROI disc."""
        canvas, occ = superpose(self.prep[i], self.prep[j], c.theta, c.t, self.disc)
        return Prepared.of_canvas(canvas, self.p.roi_size, occ)

    def hypotheses(self) -> list[Hypothesis]:
        """The three orders of eq. 3.10 for three maps; for more, trees of the pairwise
        alignments of :func:`verified_pairs`: the star (n - 1 pairs searched) and, when
        some map fits the star badly, the chain too (2n - 3), not every pair."""
        n = len(self.maps)
        pair = {(0, k): self.align(self.prep[0], self.prep[k]) for k in range(1, n)}
        if n == 2:
            c = pair[(0, 1)]
            return [Hypothesis((0.0, c.theta), "0<-1")]
        out: list[Hypothesis] = []
        if n == 3:
            for j, k in ((1, 2), (2, 1)):  # (0 <- j) <- k
                s = self.superposed(0, j, pair[(0, j)])
                ck = self.align(s, self.prep[k])
                th = [0.0, 0.0, 0.0]
                th[j], th[k] = pair[(0, j)].theta, ck.theta
                out.append(Hypothesis(tuple(th), f"(0<-{j})<-{k}"))
            c12 = self.align(self.prep[1], self.prep[2])
            s12 = self.superposed(1, 2, c12)
            c0 = self.align(self.prep[0], s12)
            out.append(Hypothesis((0.0, c0.theta, c0.theta + c12.theta), "0<-(1<-2)"))
            spokes = (0.0, pair[(0, 1)].theta, pair[(0, 2)].theta)
            out.append(Hypothesis(spokes, "star"))
            for j, k in ((1, 2), (2, 1)):
                th = list(spokes)
                th[k] = spokes[j] + (c12.theta if j == 1 else -c12.theta)
                out.append(Hypothesis(tuple(th), f"via{j}"))
            return out
        star = [0.0, *(pair[(0, k)].theta for k in range(1, n))]
        out.append(Hypothesis(tuple(star), "star"))
        weak = {k for k in range(1, n) if not self.fits_well(0, k, star[k])}
        if not weak:
            return out  # the chain is verified on the star's angles (score), not searched
        link = [self.align(self.prep[k], self.prep[k + 1]).theta for k in range(1, n - 1)]
        chain = [0.0, star[1]]
        for d in link:
            chain.append(chain[-1] + d)
        out.append(Hypothesis(tuple(chain), "chain"))
        if len(weak) < n - 1:
            out.append(Hypothesis(tuple(self.repaired(star, link, weak)), "star+chain"))
        return out

    def fits_well(self, i: int, j: int, delta: float) -> bool:
        """Whether map j at delta from map i passes eq. 3.12's thresholds (fit only; with
        the rivals in the same scan, as the symmetry vote needs them next)."""
        g, d, _ = self.fit(i, j, delta, with_rivals=self.p.symmetry_vote)
        return omega_of(g, d) >= self.p.nu_min and g + d >= self.p.n_min

    @staticmethod
    def repaired(star: list[float], link: list[float], weak: set[int]) -> list[float]:
        """The star with each weakly fitting map placed through its chain neighbours
        instead (``link[k-1]`` is map k+1's angle from map k), outward from the good ones."""
        th = list(star)
        placed = set(range(len(star))) - weak
        while weak:
            done = set()
            for k in sorted(weak):
                if k - 1 in placed and k - 1 >= 1:
                    th[k] = th[k - 1] + link[k - 2]
                elif k + 1 in placed and k + 1 < len(star):
                    th[k] = th[k + 1] - link[k - 1]
                else:
                    continue
                done.add(k)
            if not done:
                break
            placed |= done
            weak -= done
        return th

    # -- verification ---------------------------------------------------------------------
    def fit(
        self, i: int, j: int, delta: float, *, with_rivals: bool = False
    ) -> tuple[int, int, tuple[float, float]]:
        """Whole-map (agr, dis) of map j rotated by delta into map i at its best shift,
        and that shift, memoised per 0.1°; ``with_rivals`` fits the symmetric rivals of
        delta in the same scan when delta is new (:meth:`margins` needs them all)."""
        hit = self._fits.get(self.fit_key(i, j, delta))
        if hit is not None:
            return hit
        angles = [delta + psi for psi in self.rivals] if with_rivals else [delta]
        m = len(self.shift_poses)
        poses = np.vstack([self.shift_poses] * len(angles))
        for side, angle in enumerate(angles):
            poses[side * m : (side + 1) * m, 0] = angle
        agr, dis = scan_poses(self.prep[i], self.prep[j], poses, roi=False)
        nu = omega(agr, dis)
        for side, angle in enumerate(angles):
            k = side * m + int(np.argmax(nu[side * m : (side + 1) * m]))
            fitted = (int(agr[k]), int(dis[k]), (float(poses[k, 1]), float(poses[k, 2])))
            self._fits[self.fit_key(i, j, angle)] = fitted
        return self._fits[self.fit_key(i, j, delta)]

    @staticmethod
    def fit_key(i: int, j: int, delta: float) -> tuple[int, int, int]:
        return (i, j, round(math.degrees(wrap_angle(delta)) * 10.0))

    def margins(self, i: int, j: int, delta: float) -> tuple[Int64Array, Int64Array]:
        """Evidence margins among the symmetric states of map j rotated into map i by
        delta: M[a, b] = margin of delta + ψ_a over delta + ψ_b (ψ_k = 2πk/order), each at
        its own best shift, antisymmetric; and the votes cast in each comparison."""
        key = self.fit_key(i, j, delta)
        hit = self._margins.get(key)
        if hit is not None:
            return hit
        angles = [delta + psi for psi in self.rivals]
        shifts = [self.fit(i, j, a, with_rivals=True)[2] for a in angles]
        n = self.order
        margin = np.zeros((n, n), np.int64)
        votes = np.zeros((n, n), np.int64)
        for a in range(n):
            for b in range(a + 1, n):
                m, v = rival_margin(
                    self.evidence[i], self.evidence[j], angles[a], shifts[a], angles[b], shifts[b]
                )
                margin[a, b], margin[b, a] = m, -m
                votes[a, b] = votes[b, a] = v
        self._margins[key] = (margin, votes)
        return margin, votes

    def pair(self, i: int, j: int, delta: float) -> Pair:
        """ν_ij and agr+dis of map j rotated by delta into map i, and its margin over its
        strongest symmetric rival."""
        g, d, t = self.fit(i, j, delta, with_rivals=True)
        margin, votes = self.margins(i, j, delta)
        k = 1 + int(np.argmin(margin[0, 1:]))
        return Pair(omega_of(g, d), g + d, int(margin[0, k]), int(votes[0, k]), t)

    def score(self, h: Hypothesis) -> None:
        """Every pair verified on the whole maps (eq. 3.12), with its evidence against its
        symmetric rivals unless the symmetry vote is off."""
        pair = self.pair if self.p.symmetry_vote else self.fit_only
        h.pairs = {(i, j): pair(i, j, h.thetas[j] - h.thetas[i]) for i, j in self.pairs}

    def fit_only(self, i: int, j: int, delta: float) -> Pair:
        g, d, t = self.fit(i, j, delta)
        return Pair(omega_of(g, d), g + d, 0, 0, t)

    def resolve_flips(self, h: Hypothesis) -> Hypothesis:
        """Replace h by its best-supported symmetric variant; record the margin over all
        the others.

        A variant turns each map k by one of the scene's symmetry angles ψ_{s_k} (map 0
        stays); a pair's relative angle then moves by ψ_{s_j - s_i}, and the evidence of
        one variant over another is the sum of its pairs' margins between their states
        (:meth:`margins`). The best variant is the one best supported against h itself;
        its margin is its worst against any other variant. A variant keeps the turned
        angles as they are, so that its pairs are the states already fitted; the polish
        refines it on the whole maps.
        """
        n, order = len(h.thetas), self.order
        self.score(h)
        relative = []
        for i, j in h.pairs:
            margin, _ = self.margins(i, j, h.thetas[j] - h.thetas[i])
            relative.append((i, j, margin))
        if order ** (n - 1) <= EXHAUSTIVE_VARIANTS:
            states = np.array(list(itertools.product(range(order), repeat=n - 1)), np.int64)
            zero = np.zeros((len(states), 1), np.int64)
            full = np.hstack([zero, states.reshape(len(states), -1)])
            support = np.zeros(len(full), np.int64)
            for i, j, margin in relative:
                support += margin[(full[:, j] - full[:, i]) % order, 0]
            best = int(np.argmax(support))  # the first maximum: h itself on a tie
        else:
            full = self.turns_of(self.climb(n, relative))
            best = 0
        against = np.zeros(len(full), np.int64)
        for i, j, margin in relative:
            rel = (full[:, j] - full[:, i]) % order
            against += margin[rel[best], rel]
        against[best] = np.iinfo(np.int64).max
        worst = int(np.min(against)) if len(full) > 1 else 0
        if full[best].any():
            thetas = tuple(
                th + self.rivals[int(k)] for th, k in zip(h.thetas, full[best], strict=True)
            )
            h = Hypothesis(thetas, h.order + "+turn")
            self.score(h)
        h.flip_margin = worst
        return h

    def climb(self, n: int, relative: list[tuple[int, int, Int64Array]]) -> Int64Array:
        """The symmetric variant (a state per map, map 0's 0) reached from the hypothesis
        itself by turning one map at a time to its best-supported state, until none moves:
        :meth:`resolve_flips` beyond EXHAUSTIVE_VARIANTS, each sweep linear in the pairs."""
        order = self.order
        states = np.arange(order)
        touching: list[list[tuple[int, int, Int64Array]]] = [[] for _ in range(n)]
        for i, j, margin in relative:
            touching[i].append((i, j, margin))
            touching[j].append((i, j, margin))
        state = np.zeros(n, np.int64)
        for _ in range(n):
            moved = False
            for k in range(1, n):
                support = np.zeros(order, np.int64)
                for i, j, margin in touching[k]:
                    if k == i:
                        support += margin[(state[j] - states) % order, 0]
                    else:
                        support += margin[(states - state[i]) % order, 0]
                s = int(np.argmax(support))
                if support[s] > support[state[k]]:
                    state[k], moved = s, True
            if not moved:
                break
        return state

    def turns_of(self, state: Int64Array) -> Int64Array:
        """``state`` first, then every variant that turns one more map (map 0 too: all the
        others turned back), and the hypothesis itself: the rivals its margin is over."""
        order, n = self.order, len(state)
        rows = [state]
        for k in range(n):
            for s in range(1, order):
                v = state.copy()
                v[k] = (v[k] + s) % order
                rows.append((v - v[0]) % order)
        rows.append(np.zeros(n, np.int64))
        out, seen = [], set()
        for r in rows:  # a variant once: a copy of ``state`` would be a rival with no margin
            if (key := tuple(r.tolist())) not in seen:
                seen.add(key)
                out.append(r)
        return np.array(out, np.int64)

    def polish(self, h: Hypothesis) -> Hypothesis:
        """Fine search of each map's angle (±fine_span) on the whole maps against all the
        others, pooled agr / (agr + dis), each pair at its best shift: far walls give the
        angle a longer lever arm than the ROI, the shift absorbs the centre error. Passes
        are repeated, each with the shifts re-estimated at the last one's angles, until one
        moves no angle: an ROI hypothesis can be a few degrees off (a centre error tilts
        the ROI fit), and one stopped on the way is that far off whatever it scores. A
        hypothesis still moving after POLISH_PASSES is marked unconverged (:meth:`check`).

        The flip evidence stays the unpolished hypothesis's: its flips were decided there
        (:meth:`resolve_flips`), and the polish moves each angle by a few degrees at most.
        """
        thetas = list(h.thetas)
        settled = [k == 0 for k in range(len(thetas))]
        converged = False
        for _ in range(POLISH_PASSES):
            moved = self.polish_pass(thetas, settled)
            converged = all(
                abs(a - b) < 1.5 * self.p.fine_step for a, b in zip(moved, thetas, strict=True)
            )
            thetas = moved
            if converged:
                break
        pairs = {}
        for (i, j), before in h.pairs.items():
            g, d, t = self.fit(i, j, thetas[j] - thetas[i])
            pairs[(i, j)] = Pair(omega_of(g, d), g + d, before.flip, before.votes, t)
        return Hypothesis(tuple(thetas), h.order, pairs, h.flip_margin, converged=converged)

    def polish_pass(self, thetas: list[float], settled: list[bool]) -> list[float]:
        """One pass of :meth:`polish`: each map in turn to its best angle within ±fine_span
        of its own, against its neighbours' angles as they are. ``settled[k]`` (updated):
        map k stayed put and no neighbour moved since, so the same scans would keep it
        there again and they are skipped (a pass over settled maps changes nothing)."""
        p = self.p
        n = len(thetas)
        thetas = list(thetas)
        steps = round(p.fine_span / p.fine_step)
        offsets = p.fine_step * np.arange(-steps, steps + 1)
        for k in range(1, n):
            if settled[k]:
                continue
            agr_sum = np.zeros(len(offsets))
            n_sum = np.zeros(len(offsets))
            for j in self.neighbours[k]:
                a, b = min(j, k), max(j, k)
                delta = thetas[b] - thetas[a]
                t = self.fit(a, b, delta)[2]
                sign = 1.0 if k == b else -1.0
                angles = np.asarray(delta + sign * offsets, np.float64)
                agr, dis = scan_poses(self.prep[a], self.prep[b], poses_of(angles, t), roi=False)
                agr_sum += agr
                n_sum += agr + dis
            best = int(np.argmax(omega(agr_sum, n_sum - agr_sum)))
            settled[k] = best == steps
            if best != steps:
                thetas[k] += float(offsets[best])
                for j in self.neighbours[k]:
                    settled[j] = j == 0
        return thetas

    def distinct(self, hyps: list[Hypothesis]) -> list[Hypothesis]:
        """Hypotheses that differ from every earlier one by more than a fine step."""
        out: list[Hypothesis] = []
        for h in hyps:
            if not any(
                all(
                    abs(wrap_angle(x - y)) <= 2.0 * self.p.fine_step
                    for x, y in zip(h.thetas, o.thetas, strict=False)
                )
                for o in out
            ):
                out.append(h)
        return out

    def promising(self, h: Hypothesis) -> bool:
        """Worth polishing: a ±1° polish can lift ν a little, never a flip or a wrong angle,
        so hypotheses far below the thresholds or losing to a flip are left as they are."""
        p = self.p
        return h.flip_margin >= p.flip_min and all(
            v.nu >= p.nu_min - POLISH_SLACK_NU and v.n >= p.n_min * POLISH_SLACK_N
            for v in h.pairs.values()
        )

    def polished(self, hyps: list[Hypothesis]) -> list[Hypothesis]:
        """The promising hypotheses polished, one per group of the same merge (within twice
        ``same_tol``, the polish's reach): the best-scoring one stands for its group, whose
        others would climb to the same optimum, and only a *different* rival can make the
        decision ambiguous (:meth:`run`)."""
        out: list[Hypothesis] = []
        representatives: list[Hypothesis] = []
        for h in sorted(hyps, key=lambda h: h.nu_sum, reverse=True):
            if not self.promising(h):
                out.append(h)
            elif not any(self.same(h, r, 2.0 * self.p.same_tol) for r in representatives):
                representatives.append(h)
                out.append(self.polish(h))
        return out

    def check(self, h: Hypothesis) -> None:
        p = self.p
        bad = [
            f"nu{i}{j}={v.nu:.2f}" if v.nu < p.nu_min else f"n{i}{j}={v.n}"
            for (i, j), v in h.pairs.items()
            if v.nu < p.nu_min or v.n < p.n_min
        ]
        if bad:
            h.accepted, h.reason = False, "below threshold: " + ", ".join(bad)
        elif not h.converged:
            h.accepted, h.reason = False, f"imprecise: still moving after {POLISH_PASSES} polishes"
        elif not p.symmetry_vote:
            h.accepted, h.reason = True, "ok"
        elif h.flip_margin < p.flip_min:
            h.accepted, h.reason = False, f"{self.ambiguity}: margin {h.flip_margin}"
        elif (worst := min(h.pairs.items(), key=lambda kv: kv[1].flip))[1].flip <= -p.pair_dissent:
            (i, j), v = worst
            h.accepted, h.reason = False, f"{self.ambiguity}: pair {i}{j} dissents by {-v.flip}"
        elif len(h.thetas) == 2 and (sharp := self.sharpness(h)) < p.precision_margin:
            h.accepted, h.reason = False, f"imprecise: nu 2° away within {sharp:.3f}"
        elif p.local_rivals and (near := self.local_margin(h))[0] < p.flip_min:
            margin, k, turn = near
            h.accepted, h.reason = (
                False,
                (
                    f"imprecise: map {k} turned {math.degrees(turn):+.0f}° is as well supported "
                    f"(margin {margin})"
                ),
            )
        else:
            h.accepted, h.reason = True, "ok"

    def local_margin(self, h: Hypothesis) -> tuple[int, int, float]:
        """The least evidence margin of h over h with one map turned by a LOCAL_TURNS angle
        (summed over that map's verified pairs, each at its own best shift), the map and
        the turn.

        The symmetric rivals are the scene's symmetry angles apart; in a round room the
        walls fit at every angle and the rivals are 30° apart, so a map turned by 11° (the
        few features that tell being a pillar) would beat no rival and fit well: its
        accept must beat the turns in between too. It is asked in every room: a round wall
        whose centre is off the scene centre shows no symmetry about it, yet fits every
        turn once the translation search shifts it (round_hall). A map whose rotation no
        cell outside the robot band pins down is not merged, rather than merged off."""
        n = len(h.thetas)
        worst = (np.iinfo(np.int64).max, 0, 0.0)
        for k in range(1 if n == 2 else 0, n):  # two maps: turning either is the same
            its_pairs = [(i, j, pair) for (i, j), pair in h.pairs.items() if k in (i, j)]
            for turn in LOCAL_TURNS:
                total = 0
                for i, j, pair in its_pairs:
                    delta = h.thetas[j] - h.thetas[i]
                    turned = delta + (turn if k == j else -turn)
                    margin, _ = rival_margin(
                        self.evidence[i], self.evidence[j], delta, pair.t,
                        turned, self.fit(i, j, turned)[2],
                    )  # fmt: skip
                    total += margin
                worst = min(worst, (total, k, turn), key=lambda w: w[0])
        return worst

    def sharpness(self, h: Hypothesis) -> float:
        """How much better two maps fit at h's angle than at any angle ``same_tol`` to
        PRECISION_SPAN away, each at its best shift (ν at h minus the best of those).

        Three maps check each other around the cycle of eq. 3.10: one pair turned wrong
        spoils the other two. Two maps have no cycle, and a fit that is as good 2° away
        may be 2° off; so their accept needs its own margin, ``precision_margin``."""
        p = self.p
        k = round(PRECISION_SPAN / p.fine_step)
        offsets = p.fine_step * np.arange(-k, k + 1)
        far = offsets[np.abs(offsets) >= p.same_tol - 1e-9]
        poses = np.vstack([self.shift_poses] * len(far))
        poses[:, 0] = np.repeat(h.thetas[1] + far, len(self.shift_poses))
        agr, dis = scan_poses(self.prep[0], self.prep[1], poses, roi=False)
        return h.pairs[(0, 1)].nu - float(np.max(omega(agr, dis)))

    @property
    def ambiguity(self) -> str:
        """How a symmetric rejection is named: by the scene's smallest symmetry angle."""
        return f"{360 / self.order:g}° ambiguity"

    def same(self, a: Hypothesis, b: Hypothesis, tol: float | None = None) -> bool:
        tol = self.p.same_tol if tol is None else tol
        return all(abs(wrap_angle(x - y)) <= tol for x, y in zip(a.thetas, b.thetas, strict=True))

    def refuse_worse_fits_of_ambiguous(self, hyps: list[Hypothesis]) -> None:
        """Refuse an accepted hypothesis when a better-fitting one of nearly the same merge
        (within twice ``same_tol``) was refused as 180°-ambiguous: the two differ by an
        alignment error, so their symmetry-breaking evidence is the same evidence, and a
        margin that only the worse fit reaches is noise."""
        p = self.p
        for h in hyps:
            if not h.accepted:
                continue
            better = next(
                (
                    o
                    for o in hyps
                    if o.flip_margin < p.flip_min
                    and o.nu_sum > h.nu_sum
                    and self.same(o, h, 2.0 * p.same_tol)
                ),
                None,
            )
            if better is not None:
                h.accepted = False
                h.reason = (
                    f"{self.ambiguity}: the better fit {better.order} of this merge has "
                    f"margin {better.flip_margin}"
                )

    def run(self) -> tuple[Hypothesis, list[Hypothesis]]:
        """The chosen hypothesis (accepted or the best rejected) and all scored ones."""
        if self.p.symmetry_vote:
            hyps = self.distinct([self.resolve_flips(h) for h in self.distinct(self.hypotheses())])
        else:
            hyps = self.distinct(self.hypotheses())
            for h in hyps:
                self.score(h)
        if self.p.polish:
            hyps = self.polished(hyps)
        for h in hyps:
            self.check(h)
        if self.p.symmetry_vote:
            self.refuse_worse_fits_of_ambiguous(hyps)
        ranked = sorted(hyps, key=lambda h: (h.accepted, h.nu_sum), reverse=True)
        best = ranked[0]
        if best.accepted:
            rival = next((h for h in ranked[1:] if h.accepted and not self.same(h, best)), None)
            if rival is not None and best.nu_sum - rival.nu_sum < self.p.sum_margin:
                best.accepted = False
                best.reason = (
                    f"ambiguous: {rival.order} differs and scores within "
                    f"{best.nu_sum - rival.nu_sum:.3f}"
                )
        return best, hyps
