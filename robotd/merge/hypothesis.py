"""A merge hypothesis (a rotation per map into map 0's frame), its verification pair by
pair, and which pairs a hypothesis of n maps is verified on; :mod:`robotd.merge.merger`
finds and checks them."""

from __future__ import annotations

from dataclasses import dataclass, field


def verified_pairs(n: int) -> list[tuple[int, int]]:
    """The pairs of n maps a hypothesis is searched and verified on: all three for three
    maps (eq. 3.10); beyond, a star about map 0 and a chain through the others, 2n - 3
    pairs instead of n(n-1)/2 (issue 18). Every map is in two pairs at least, and each
    chain link closes a triangle with the star (0, k, k+1): turning one map by a wrong
    angle spoils two pairs, as around the cycle of eq. 3.10."""
    if n <= 3:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    return [(0, k) for k in range(1, n)] + [(k, k + 1) for k in range(1, n - 1)]


@dataclass
class Pair:
    """Whole-map verification of one pair at one relative angle (eq. 3.12); ``flip`` is
    the pair's own evidence margin over its strongest symmetric rival, ``votes`` the votes
    cast in that comparison."""

    nu: float
    n: int
    flip: int
    votes: int
    t: tuple[float, float] = (0.0, 0.0)


@dataclass
class Hypothesis:
    """A rotation for every map into map 0's grid frame, and how it was found."""

    thetas: tuple[float, ...]
    order: str
    pairs: dict[tuple[int, int], Pair] = field(default_factory=dict)
    flip_margin: int = 0
    converged: bool = True
    """False for a polish stopped while it still moved the angles (:meth:`Merger.polish`)."""
    accepted: bool = False
    reason: str = ""

    @property
    def nu_sum(self) -> float:
        return sum(p.nu for p in self.pairs.values())
