"""The knobs of a merge (SI units) and how they come from the config's ``merge`` section."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from robotd.merge.config import MergeConfig

_DEFAULTS = MergeConfig()


@dataclass(frozen=True, slots=True)
class MergeParams:
    """The knobs of a merge, SI units (built from ``MergeConfig`` by :func:`params_from`);
    the defaults are the config's, converted, so that there is one source of them."""

    method: str = _DEFAULTS.method
    roi_size: float = _DEFAULTS.roi_size
    nu_min: float = _DEFAULTS.nu_min
    n_min: int = _DEFAULTS.n_min
    flip_min: int = _DEFAULTS.flip_min
    pair_dissent: int = _DEFAULTS.pair_dissent
    sum_margin: float = _DEFAULTS.sum_margin
    coarse_step: float = math.radians(_DEFAULTS.coarse_step_deg)
    fine_step: float = math.radians(_DEFAULTS.fine_step_deg)
    fine_span: float = math.radians(_DEFAULTS.fine_span_deg)
    translation: float = _DEFAULTS.translation_search
    translation_step: float = _DEFAULTS.translation_step
    vote_cells: int = _DEFAULTS.vote_cells
    mirror_cells: int = _DEFAULTS.mirror_cells
    symmetry_min: float = _DEFAULTS.symmetry_min
    precision_margin: float = _DEFAULTS.precision_margin
    same_tol: float = math.radians(2.0)
    """Two hypotheses closer than this on every map are one (not in the config)."""
    polish: bool = True
    coarse_subset: bool = True
    symmetry_vote: bool = True
    local_rivals: bool = True
    """An accept must also beat each map turned by 6-15° by the evidence margin
    (:meth:`Merger.local_margin`; with the symmetry vote only)."""


def params_from(
    cfg: MergeConfig, *, method: str | None = None, translation: float | None = None
) -> MergeParams:
    """MergeParams from the config section (degrees there, radians here); the ``report``
    profile turns robotd's additions off."""
    params = MergeParams(
        method=method or cfg.method,
        roi_size=cfg.roi_size,
        nu_min=cfg.nu_min,
        n_min=cfg.n_min,
        flip_min=cfg.flip_min,
        pair_dissent=cfg.pair_dissent,
        sum_margin=cfg.sum_margin,
        coarse_step=math.radians(cfg.coarse_step_deg),
        fine_step=math.radians(cfg.fine_step_deg),
        fine_span=math.radians(cfg.fine_span_deg),
        translation=cfg.translation_search if translation is None else translation,
        translation_step=cfg.translation_step,
        vote_cells=cfg.vote_cells,
        mirror_cells=cfg.mirror_cells,
        symmetry_min=cfg.symmetry_min,
        precision_margin=cfg.precision_margin,
    )
    if cfg.profile == "report":
        params = replace(
            params, translation=0.0 if translation is None else translation, polish=False,
            coarse_subset=False, symmetry_vote=False, local_rivals=False, sum_margin=0.0,
        )  # fmt: skip
    return params
