"""The knobs of a merge (SI units) and how they come from the config's ``merge`` section."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from robotd.config import MergeConfig


@dataclass(frozen=True, slots=True)
class MergeParams:
    """The knobs of a merge, SI units (built from ``MergeConfig`` by :func:`params_from`)."""

    method: str = "similarity"
    roi_size: float = 5.7
    nu_min: float = 0.40
    n_min: int = 100
    flip_min: int = 8
    pair_dissent: int = 2
    sum_margin: float = 0.05
    coarse_step: float = math.radians(1.0)
    fine_step: float = math.radians(0.1)
    fine_span: float = math.radians(1.0)
    translation: float = 0.10
    translation_step: float = 0.05
    vote_cells: int = 2
    mirror_cells: int = 3
    symmetry_min: float = 0.65
    precision_margin: float = 0.0
    same_tol: float = math.radians(2.0)
    polish: bool = True
    coarse_subset: bool = True
    symmetry_vote: bool = True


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
            coarse_subset=False, symmetry_vote=False, sum_margin=0.0,
        )  # fmt: skip
    return params
