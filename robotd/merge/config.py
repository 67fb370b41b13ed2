"""The ``merge`` section: the merge's method, thresholds and search steps."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from robotd.section import Section


class MergeConfig(Section):
    profile: Literal["robotd", "report"] = "robotd"
    """``report``: the report's method as printed (§3.3.1, eq. 3.10-3.12), to see what each
    addition buys: no translation search, no symmetry vote, no polish, every occupied cell
    in the coarse search, the best accepted order taken without a margin, and every accept
    taken as the merge in use (``confirmations`` and ``flip_switch`` ignored)."""
    method: Literal["similarity", "hough"] = "similarity"
    roi_size: float = Field(5.7, gt=0.0)
    """Side of the square region of interest about the centre, metres (§3.3)."""
    nu_min: float = Field(0.40, ge=0.0, le=1.0)
    """Whole-map ω̃ every pair must reach (eq. 3.12)."""
    n_min: int = Field(100, ge=0)
    """Whole-map agr + dis cells every pair must have."""
    flip_min: int = Field(8, ge=0)
    """Symmetry-breaking votes (cells) by which a hypothesis must beat every symmetric
    rival: each map turned by 180°, or by any angle of a symmetry the maps show."""
    pair_dissent: int = Field(2, ge=1)
    """Votes against its own relative angle that make any one pair refuse a hypothesis."""
    sum_margin: float = Field(0.05, ge=0.0)
    """Σν by which the best hypothesis must beat a distinct accepted rival."""
    vote_cells: int = Field(2, ge=0)
    """Tolerance of a symmetry-breaking vote, cells."""
    mirror_cells: int = Field(3, ge=0)
    """Tolerance of the symmetry test that finds symmetry-breaking cells, cells."""
    precision_margin: float = Field(0.0, ge=0.0, le=1.0)
    """ω̃ by which two maps must fit better at their merge's angle than 2-3° away: they have
    no cycle to check each other (eq. 3.10), so a flat fit could be 2° off."""
    symmetry_min: float = Field(0.65, ge=0.0, le=1.0)
    """Fraction of a map's occupied cells that a rotation by 360°/n must leave on occupied
    cells for the scene to count as n-fold symmetric (180° is always checked)."""
    coarse_step_deg: float = Field(1.0, gt=0.0)
    fine_step_deg: float = Field(0.1, gt=0.0)
    fine_span_deg: float = Field(1.0, gt=0.0)
    translation_search: float = Field(0.10, ge=0.0)
    """Half-width of the translation search about the centre, metres (0 = off)."""
    translation_step: float = Field(0.05, gt=0.0)
    confirmations: int = Field(2, ge=1)
    """Accepts in a row that a change of the merge in use needs: its first rotations, a new
    peer, or a rotation contradicting it."""
    flip_switch: int = Field(12, ge=0)
    """Symmetry-breaking votes a change turning a merged peer by 180° must win by."""
    confirm_hold_s: float = Field(5.0, gt=0.0)
    """A first merge or new peers accepted once, whose inputs then stay the same this long
    (robots stopped: SLAM and the peers publish no new map), are computed again on them:
    cycles run on new inputs, so a static scene would leave them pending for ever."""
    share: bool = True
    """Use the peers' merges (issue 18): verify a peer's merge in use on our maps and adopt
    it, and follow the first robot by name whose merge covers ours instead of searching.
    False: every robot searches alone (what bench/fleet.py compares against)."""
