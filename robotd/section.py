"""The base of every config section, here so that each owner's config module can use it
without importing the root config (which imports them all).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A config section: unknown keys are errors and every float is finite (NaN or ±inf
    from YAML's ``.nan``/``.inf`` or an environment override never reaches a plugin)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
