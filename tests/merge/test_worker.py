"""The pure merge cycle's bookkeeping: the tracker of the merge in use, symmetric turns and
what is worth a log line."""

from __future__ import annotations

import math

from robotd.merge.worker import MergeTracker, change_of, turns


def test_tracker_keeps_good_merge_and_confirms_every_change() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    assert t.update(False, {"b": 1.0}) is None
    assert t.update(True, {"b": 1.0}) is None  # a first merge waits for its confirmation
    assert t.update(True, {"b": 1.01}) == {"b": 1.01}
    assert t.update(False, {"b": 2.0}) == {"b": 1.01}  # a rejection never unsets
    assert t.update(True, {"b": 1.0}) == {"b": 1.0}  # refinement: at once
    assert t.update(True, {"b": 1.0, "c": 0.5}) == {"b": 1.0}  # a new peer is a change
    assert t.update(True, {"b": 1.0, "c": 0.51}) == {"b": 1.0, "c": 0.51}
    assert t.update(True, {"b": 1.5}) == {"b": 1.0, "c": 0.51}  # contradiction: first win
    assert t.update(False, {}) == {"b": 1.0, "c": 0.51}  # the row is broken
    assert t.update(True, {"b": 1.5}) == {"b": 1.0, "c": 0.51}
    assert t.update(True, {"b": 1.51}) == {"b": 1.51}  # second in a row: replaces


def test_tracker_turns_a_merged_peer_by_180_only_on_strong_evidence() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    t.update(True, {"b": 1.0}, 8)
    t.update(True, {"b": 1.0}, 8)
    flipped = {"b": 1.0 + math.pi}
    for _ in range(3):  # as well supported as the merge in use: never enough
        assert t.update(True, flipped, 8) == {"b": 1.0}
    assert t.update(True, flipped, 12) == {"b": 1.0}
    assert t.update(True, flipped, 13) == flipped


def test_turns_by_a_symmetry_angle_of_the_scene() -> None:
    a = {"b": 0.3, "c": -1.0}
    quarter = {"b": 0.3 + math.pi / 2, "c": -1.0}
    assert turns(a, quarter, 4)
    assert not turns(a, quarter, 2)  # a 90° change is no symmetric turn in a 2-fold scene
    assert turns(a, {"b": 0.3 + math.pi}, 2)
    assert turns(a, {"c": -1.0 + 2 * math.pi / 3 + math.radians(5)}, 6)
    assert not turns(a, {"b": 0.31, "d": 2.0}, 4)  # a refinement and a new peer


def test_tracker_turns_a_merged_peer_by_90_only_on_strong_evidence() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    t.update(True, {"b": 1.0}, 20, 4)
    t.update(True, {"b": 1.0}, 20, 4)
    turned = {"b": 1.0 + math.pi / 2}
    for _ in range(3):
        assert t.update(True, turned, 8, 4) == {"b": 1.0}
    assert t.update(True, turned, 13, 4) == {"b": 1.0}
    assert t.update(True, turned, 13, 4) == turned


def test_only_changes_that_matter_are_news() -> None:
    assert change_of(None, {"b": 1.0}) == "first"
    assert change_of({"b": 1.0}, {"b": 1.0 + math.radians(1.5)}) is None  # a refinement
    assert change_of({"b": 1.0}, {"b": 1.1}) == "rotation"
    assert change_of({"b": 1.0}, {"b": 1.0, "c": 2.0}) == "peers"
    assert change_of({"b": 1.0}, None) is None


def test_only_a_first_merge_or_new_peers_wait_extending_the_merge_in_use() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    assert not t.extending
    t.update(True, {"b": 1.0})
    assert t.extending  # a first merge waits
    t.update(True, {"b": 1.0})
    assert not t.extending  # in use
    t.update(True, {"b": 1.0, "c": 0.5})
    assert t.extending  # a new peer waits
    t.update(True, {"b": 1.0, "c": 0.5})
    t.update(True, {"b": 2.0})
    assert t.pending is not None
    assert not t.extending  # a contradiction takes new maps
