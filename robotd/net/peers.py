"""What the peers plugin (:mod:`robotd.net.peers_plugin`) and its transports
(:mod:`robotd.net.tcp`, :mod:`robotd.net.zenoh`) share: the state message of a send cycle
(:func:`local_state`), the redial delay, the per-peer traffic counters, an outgoing
stream's progress and the transports' interface. Apart from the plugin so that a transport
and the station's links (which redial with the same backoff) read these without the
plugin's machinery.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Protocol

from robotd import frames as fr
from robotd.backoff import backoff_s
from robotd.messages import (
    Frames,
    MergeResult,
    SceneCenter,
)
from robotd.net.wire.peer_bodies import CompressedMap, State
from robotd.plugins import PluginContext

OFFLOAD_BYTES = 64 * 1024
"""Frames larger than this are authenticated and decoded in a worker thread."""

Outgoing = State | CompressedMap | MergeResult


def backoff_delay(attempt: int, lo: float, hi: float, u: float) -> float:
    """Redial delay after ``attempt`` consecutive failures: ``min(hi, lo·2^attempt)`` with
    its upper half jittered by ``u`` ∈ [0, 1), so robots restarted together do not redial
    in lockstep."""
    cap = backoff_s(attempt, lo, hi)
    return cap * (0.5 + 0.5 * u)


def _lookup(tree: fr.FrameTree, target: str, source: str) -> fr.Pose2D | None:
    try:
        return tree.lookup(target, source)
    except fr.FrameError:
        return None


def local_state(
    seq: int, center: SceneCenter | None, frames: Frames | None, map_version: int | None
) -> State:
    """What we tell peers each cycle: the centre in our map frame, our pose and depart point
    in our centre frame (§3.2.3), each None while unknown."""
    pose = depart = None
    if frames is not None and fr.CENTER in frames.tree:
        pose = _lookup(frames.tree, fr.CENTER, fr.BASE_LINK)
        depart = _lookup(frames.tree, fr.CENTER, fr.DEPART)
    return State(
        seq=seq,
        center=None if center is None else (center.x, center.y),
        pose=pose,
        depart=depart,
        map_version=map_version,
    )


@dataclass
class LinkStats:
    """Traffic with one peer, both directions, since the plugin started."""

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0
    frames_out: int = 0
    connects_out: int = 0
    """Our sessions this peer authenticated: TCP, outbound connections that completed the
    handshake; Zenoh, challenges from this peer we answered."""
    accepts_in: int = 0
    """Sessions of this peer we authenticated (TCP: inbound connections; Zenoh: answered
    challenges)."""
    outbound_ends: collections.Counter[str] = field(default_factory=collections.Counter)
    """Why outbound attempts or links ended: "closed" by the peer, "timeout", a WireError
    reason (the peer's challenge failed: a wrong fleet key shows as "bad_mac"), an OSError."""
    rejected: collections.Counter[str] = field(default_factory=collections.Counter)
    """Input from this (authenticated) peer refused for a bad frame."""


@dataclass
class Progress:
    """What one outgoing stream has sent so far (a TCP connection, or Zenoh's publisher)."""

    seq: int = 0
    map_version: int | None = None
    merge: MergeResult | None = None
    map_due: float = 0.0

    def restart(self) -> None:
        """A new receiver: the map and merge result go out again at the next cycle."""
        self.map_version, self.merge, self.map_due = None, None, 0.0


class Transport(Protocol):
    async def run(self, ctx: PluginContext) -> None: ...

    def counters(self) -> dict[str, int]:
        """The transport's own counts, for status reports."""
        ...
