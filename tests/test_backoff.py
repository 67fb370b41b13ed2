"""The one backoff formula: doubling from the initial delay, capped, any attempt count."""

from __future__ import annotations

from robotd.backoff import backoff_s


def test_doubles_then_caps() -> None:
    assert [backoff_s(a, 0.05, 0.3) for a in range(5)] == [0.05, 0.1, 0.2, 0.3, 0.3]
    assert backoff_s(10**9, 0.5, 30.0) == 30.0
