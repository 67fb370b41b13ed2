"""Who may hold an inbound connection that has not authenticated yet (pure, no sockets).

Before its hello a connection is anybody's: a peer redialling, or one of a hundred clients
that connect and say nothing. Such connections are bounded in number (``max_pending``), in
time (the handshake budget, ``net.handshake_timeout_s``, enforced by the plugin) and per
source address (``max_pending_per_source``). When a newcomer finds no room, the space goes
to whoever holds least: it takes the oldest pending connection of the source holding the
most, if that source holds more than the newcomer's own; otherwise the newcomer is refused.
So a flood from one address (or a few) keeps at most its share, and a peer connecting
from an address of its own always gets a slot at once. Evictions for a stranger's address,
and a source replacing its own oldest connection at its limit (so a peer's half-open
leftovers never lock it out), wait until the evicted connection has had ``min_age_s``;
before that the newcomer is refused: a refusal costs an accept and a close, an admitted
connection a task and a challenge, and a flood should cost the former. The configured
peers' addresses (``protected``) evict at once, and are spared among equals.

Authenticated links are not counted here: there is at most one per configured peer (a new
one replaces the old), so the peers keep their slots whatever strangers do.

What this cannot do: tell a stranger from a peer on the *same* address before its hello
(the sim's loopback fleet). Such a flood can still delay that peer; the refusals are
counted and logged ("N refused from X"), see bench/net.py.
"""

from __future__ import annotations

import ipaddress
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T", bound=Hashable)


def source_of(peername: object) -> str:
    """The address part of a socket's peer name, IPv4-mapped IPv6 written as IPv4."""
    host = peername[0] if isinstance(peername, tuple) and peername else peername
    text = str(host)
    try:
        addr = ipaddress.ip_address(text)
    except ValueError:
        return text
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        return str(addr.ipv4_mapped)
    return str(addr)


@dataclass(frozen=True, slots=True)
class Admission(Generic[T]):
    """The verdict on a newcomer: whether it may stay, and who must go to make room."""

    admitted: bool
    evicted: T | None = None


class PendingSlots(Generic[T]):
    """Pending (unauthenticated) connections by source, oldest first within each."""

    def __init__(
        self,
        total: int,
        per_source: int,
        min_age_s: float = 0.0,
        protected: frozenset[str] = frozenset(),
    ) -> None:
        if total < 1 or per_source < 1:
            raise ValueError("limits must be at least 1")
        self.total = total
        self.per_source = per_source
        self.min_age_s = min_age_s
        self.protected = protected
        """Sources spared when several hold the most (the configured peers' addresses)."""
        self._by_source: dict[str, OrderedDict[T, float]] = {}
        """Each source's pending connections, oldest first, with when they were admitted."""
        self._source_of: dict[T, str] = {}

    def __len__(self) -> int:
        return len(self._source_of)

    def held(self, source: str) -> int:
        return len(self._by_source.get(source, ()))

    def admit(self, source: str, conn: T, now: float) -> Admission[T]:
        """Room for ``conn`` from ``source`` at time ``now``, or its refusal. An evicted
        connection is no longer counted; the caller closes it."""
        evicted: T | None = None
        mine = self._by_source.get(source)
        if mine is not None and len(mine) >= self.per_source:
            if now - next(iter(mine.values())) < self.min_age_s:
                return Admission(False)
            evicted = self._pop_oldest(source)
        elif len(self) >= self.total:
            victim = self._greediest(self.held(source))
            if victim is None:
                return Admission(False)
            young = now - next(iter(self._by_source[victim].values())) < self.min_age_s
            if young and source not in self.protected:
                return Admission(False)
            evicted = self._pop_oldest(victim)
        self._by_source.setdefault(source, OrderedDict())[conn] = now
        self._source_of[conn] = source
        return Admission(True, evicted)

    def release(self, conn: T) -> None:
        """``conn`` authenticated or ended: it no longer holds a slot (no-op if it did not)."""
        source = self._source_of.pop(conn, None)
        if source is None:
            return
        mine = self._by_source[source]
        del mine[conn]
        if not mine:
            del self._by_source[source]

    def _greediest(self, newcomer_holds: int) -> str | None:
        """The source to take a slot from: the one holding the most, if more than the
        newcomer's source; among equals an unprotected one, then the oldest connection."""
        best: tuple[int, bool, float] | None = None
        chosen = None
        for source, conns in self._by_source.items():
            key = (len(conns), source not in self.protected, -next(iter(conns.values())))
            if best is None or key > best:
                best, chosen = key, source
        if best is None or best[0] <= newcomer_holds:
            return None
        return chosen

    def _pop_oldest(self, source: str) -> T:
        mine = self._by_source[source]
        conn, _ = mine.popitem(last=False)
        del self._source_of[conn]
        if not mine:
            del self._by_source[source]
        return conn
