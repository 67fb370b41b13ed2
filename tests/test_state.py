"""Persisted state (robotd.state) and the log throttle (robotd.log.Throttle)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robotd.log import Throttle
from robotd.state import StateError, StateStore


def test_round_trip_and_missing(tmp_path: Path) -> None:
    store = StateStore(tmp_path / "state")
    assert store.load_json("center") is None
    store.save_json("center", {"x": 1.5, "y": -0.25})
    assert store.load_json("center") == {"x": 1.5, "y": -0.25}
    assert (store.path("center.json").stat().st_mode & 0o777) == 0o600
    assert not list((tmp_path / "state").glob(".*.tmp"))


def test_unusable_files_are_named(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.path("a.json").write_text("{not json")
    with pytest.raises(StateError, match=r"a\.json: not JSON"):
        store.load_json("a")
    store.path("b.json").write_text(json.dumps({"format": 99, "value": {}}))
    with pytest.raises(StateError, match="not a format-1"):
        store.load_json("b")


def test_non_finite_values_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="Out of range float"):
        StateStore(tmp_path).save_json("x", {"x": float("nan")})


@pytest.mark.parametrize("name", ["", "../x", ".hidden", "a/b"])
def test_names_stay_inside(tmp_path: Path, name: str) -> None:
    with pytest.raises(ValueError, match="bad state name"):
        StateStore(tmp_path).path(name)


def test_throttle_counts_what_it_holds_back() -> None:
    now = [0.0]
    throttle = Throttle(60.0, clock=lambda: now[0])
    assert throttle.allow("x") == 0
    for _ in range(5):
        now[0] += 1.0
        assert throttle.allow("x") is None
    assert throttle.allow("y") == 0, "keys are independent"
    now[0] = 61.0
    assert throttle.allow("x") == 5
    assert throttle.allow("x") is None
    assert throttle.forget("x") == 1
    assert throttle.allow("x") == 0, "a forgotten key passes at once"
