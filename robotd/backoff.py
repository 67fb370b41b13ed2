"""The exponential backoff every reconnecting loop uses (plugin restarts, serial ports,
peer and station links): one formula, each caller adding its own jitter."""

from __future__ import annotations


def backoff_s(attempt: int, initial_s: float, maximum_s: float) -> float:
    """Delay before retry ``attempt`` (0 for the first): ``initial_s`` doubled per attempt,
    capped at ``maximum_s`` (the exponent is bounded, so a huge count cannot overflow)."""
    return min(maximum_s, initial_s * 2.0 ** min(attempt, 64))
