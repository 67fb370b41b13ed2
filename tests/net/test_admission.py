"""Pending slots for unauthenticated connections: per-source limits and fair eviction."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.net.admission import PendingSlots, source_of

PEER = "192.168.1.12"


def test_source_of_peernames() -> None:
    assert source_of(("10.0.0.7", 4711)) == "10.0.0.7"
    assert source_of(("::ffff:10.0.0.7", 4711, 0, 0)) == "10.0.0.7"
    assert source_of(("fe80::1", 1, 0, 2)) == "fe80::1"
    assert source_of("/run/x.sock") == "/run/x.sock"


def test_a_source_at_its_limit_replaces_its_oldest_once_it_had_its_time() -> None:
    slots: PendingSlots[str] = PendingSlots(total=8, per_source=2, min_age_s=0.25)
    assert slots.admit("a", "a1", 0.0).admitted
    assert slots.admit("a", "a2", 0.1).admitted
    refused = slots.admit("a", "a3", 0.2)
    assert (refused.admitted, refused.evicted) == (False, None)
    replaced = slots.admit("a", "a4", 0.3)
    assert (replaced.admitted, replaced.evicted) == (True, "a1")
    assert slots.held("a") == 2


def test_when_all_are_taken_the_greediest_source_gives_way() -> None:
    slots: PendingSlots[str] = PendingSlots(total=4, per_source=4, min_age_s=0.25)
    for k in range(3):
        slots.admit("flood", f"f{k}", 0.0)
    slots.admit("b", "b0", 0.0)
    assert slots.admit("b", "b1", 0.1).admitted is False, "young: a refusal is cheaper"
    fair = slots.admit("c", "c0", 1.0)
    assert (fair.admitted, fair.evicted) == (True, "f0")
    assert slots.admit("c", "c1", 2.0).evicted == "f1"
    assert slots.admit("c", "c2", 3.0).admitted is False, "c holds as much as anyone"
    assert len(slots) == 4


def test_a_peer_address_gets_in_at_once_and_is_spared_among_equals() -> None:
    slots: PendingSlots[str] = PendingSlots(4, 2, min_age_s=10.0, protected=frozenset({PEER}))
    for k in range(4):
        slots.admit(f"10.0.0.{k}", f"s{k}", 0.0)
    peer = slots.admit(PEER, "peer", 0.1)
    assert (peer.admitted, peer.evicted) == (True, "s0"), "evicts at once, however young"
    for k in range(4, 40):  # strangers keep coming, each from an address of its own
        slots.admit(f"10.0.0.{k}", f"s{k}", 100.0 + k)
    assert slots.held(PEER) == 1, "never the victim while strangers hold as much"
    slots.release("peer")
    assert slots.held(PEER) == 0
    slots.release("peer")  # twice: no-op


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["a", "b", "c", PEER]), st.booleans(), st.floats(0.0, 0.5)),
        max_size=60,
    )
)
def test_bounds_hold_whatever_arrives(events: list[tuple[str, bool, float]]) -> None:
    slots: PendingSlots[int] = PendingSlots(5, 2, min_age_s=0.3, protected=frozenset({PEER}))
    now, live = 0.0, []
    for n, (source, release, step) in enumerate(events):
        now += step
        if release and live:
            slots.release(live.pop(0))
            continue
        holds_none = slots.held(source) == 0
        verdict = slots.admit(source, n, now)
        if verdict.admitted:
            live.append(n)
        if verdict.evicted is not None:
            live.remove(verdict.evicted)
        if source == PEER and holds_none:
            assert verdict.admitted, "a peer's address with no pending connection gets in"
        assert len(slots) == len(live) <= 5
        assert all(slots.held(s) <= 2 for s in ("a", "b", "c", PEER))
