"""The Zenoh transport of the peers plugin (``net.transport: zenoh``; issue 18, docs/fleet.md).

Each robot publishes its frames once on ``{prefix}/peers/{name}`` and subscribes to
``{prefix}/peers/*``: in peer mode robots on one LAN find each other by multicast scouting,
in client mode they talk through the routers in ``net.zenoh.connect``. Whom we listen to is
``net.zenoh.allow`` (name patterns), not addresses, so a robot joins without a change on the
others. The frames are the TCP transport's (:mod:`robotd.net.wire`: the same bodies, the same
HMAC over the same envelope, the same limits) with the recipient empty, as every peer
receives them.

Pub/sub has no connection to hang a challenge on, so replay protection is explicit:

* Each sample is ``session id (16 bytes) | frame``, the frame sealed with the session's key
  :func:`session_key` (fleet key, session id): a session id cannot be put on another
  session's frames, and within a session the counter must rise strictly.
* A session is believed only once its sender answered a fresh challenge: the receiver
  queries ``{prefix}/challenge/{sender}`` with a CHALLENGE (fresh nonce, fleet key, to the
  sender) and the sender replies with a HELLO (its current session id and that nonce, fleet
  key, to the querier) whose counter is its current one. Frames of the session with a
  counter up to that one are stale and dropped quietly; frames of another session (a
  recording of an old boot) are refused as ``replay``; frames of a session nobody answers
  for are never delivered (``unverified``, counted once per challenge that went
  unanswered).
* A sender that answers a challenge sends its map and merge result again at its next cycle:
  the new receiver has neither (maps otherwise go only when they change).
* A peer silent for ``silence_timeout_s`` is disconnected (its last state published with
  ``connected=False``) and must answer a new challenge to be heard again.

Sizes are checked on the sample's length before its bytes are copied out of Zenoh, and
Zenoh's own reassembly is capped (``transport/link/rx/max_message_size``) a little above
``net.max_frame_bytes``, so nobody makes us hold more than about two frames' worth per
sample. Samples wait for the event loop in a queue bounded in bytes (``backlog`` refusals
beyond it).
"""

from __future__ import annotations

import asyncio
import contextlib
import fnmatch
import hashlib
import hmac
import json
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zenoh

from robotd.messages import MergeResult, OccupancyGrid
from robotd.net.peers import OFFLOAD_BYTES, LinkStats, Outgoing, Progress
from robotd.net.wire.base import (
    _NAME,
    HANDSHAKE_FRAME_BYTES,
    LEN_BYTES,
    NONCE_BYTES,
    SESSION_BYTES,
    TAG_BYTES,
    MalformedFrame,
    ProtocolError,
    ReplayError,
    WireError,
)
from robotd.net.wire.framing import Envelope, encode_frame, open_frame
from robotd.net.wire.peer_bodies import Challenge, Hello, State
from robotd.plugins import PluginContext

if TYPE_CHECKING:
    # the plugin owns its transport, which calls back into it: for the types only
    from robotd.net.peers_plugin import PeersPlugin

RX_SLACK_BYTES = 64 * 1024
"""Zenoh's reassembly cap is this much above ``max_frame_bytes + SESSION_BYTES``."""
BACKLOG_FRAMES = 4
"""Samples waiting for the event loop may hold this many largest frames' worth of bytes."""
WATCH_S = 0.25
"""How often silence is looked for."""


def session_key(key: bytes, session: bytes) -> bytes:
    """The key one boot of a robot seals its published frames with (derived: a frame of one
    session does not authenticate under another's id)."""
    mac = hmac.new(key, b"robotd-zenoh-session\x00", hashlib.sha256)
    mac.update(session)
    return mac.digest()


def zenoh_config(plugin: PeersPlugin) -> zenoh.Config:
    """The Zenoh session's configuration from ``net.zenoh`` (mode, endpoints, scouting)."""
    z = plugin.net.zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("connect/endpoints", json.dumps(z.connect))
    if z.listen:
        conf.insert_json5("listen/endpoints", json.dumps(z.listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.scouting and z.mode == "peer"))
    rx_max = plugin.net.max_frame_bytes + SESSION_BYTES + RX_SLACK_BYTES
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(rx_max))
    return conf


@dataclass
class _Sender:
    """What we know of one peer's sessions."""

    session: bytes | None = None
    """The session it answered a challenge for (None: not believed)."""
    baseline: int = 0
    """Its counter when it answered: frames up to this one are stale."""
    counter: int = 0
    """The last counter delivered."""
    heard: float = 0.0
    asking: bytes | None = None
    """The session a challenge is out for."""
    asked_at: float = -1.0e9


class ZenohTransport:
    """Publishes our frames, takes the allowed peers' ones, answers their challenges."""

    def __init__(self, plugin: PeersPlugin, key: bytes) -> None:
        self.plugin, self.key, self.net = plugin, key, plugin.net
        self.me = plugin.robot.name
        self.prefix = self.net.zenoh.prefix
        self.allow = tuple(self.net.zenoh.allow)
        self.our_key = session_key(key, plugin.session)
        self.counter = 0
        """The counter of our last published frame (read by the challenge answerer)."""
        self.progress = Progress()
        self.bytes_out = 0
        self.frames_out = 0
        self.stale = 0
        """Frames of a believed session sent before it answered our challenge (dropped)."""
        self.unverified = 0
        """Frames dropped because their session was not believed (yet)."""
        self.senders: dict[str, _Sender] = {}
        self.session: zenoh.Session | None = None
        self._queue: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue()
        self._queued_bytes = 0
        self._backlog = BACKLOG_FRAMES * (self.net.max_frame_bytes + SESSION_BYTES)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ctx: PluginContext | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._declared: list[Any] = []

    def allowed(self, name: str) -> bool:
        return (
            name != self.me
            and _NAME.fullmatch(name) is not None
            and any(fnmatch.fnmatchcase(name, p) for p in self.allow)
        )

    async def run(self, ctx: PluginContext) -> None:
        self._loop, self._ctx = asyncio.get_running_loop(), ctx
        session = await asyncio.to_thread(zenoh.open, zenoh_config(self.plugin))
        self.session = session
        try:
            publisher = session.declare_publisher(f"{self.prefix}/peers/{self.me}")
            self._declared = [
                publisher,
                session.declare_queryable(f"{self.prefix}/challenge/{self.me}", self._on_query),
                session.declare_subscriber(f"{self.prefix}/peers/*", self._on_sample),
            ]
            self.plugin.listening.set()
            ctx.log.info("peers.zenoh", mode=self.net.zenoh.mode, zid=str(session.info.zid()))

            async def write(frames: list[bytes]) -> None:
                for frame in frames:
                    if len(frame) > OFFLOAD_BYTES:
                        await asyncio.to_thread(publisher.put, frame)
                    else:
                        publisher.put(frame)
                    self.bytes_out += len(frame)
                    self.frames_out += 1
                    for stats in self.plugin.links.values():  # each publication reaches all
                        stats.bytes_out += len(frame)
                        stats.frames_out += 1

            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                tg.create_task(self._receive(ctx), name="peers.zenoh.receive")
                tg.create_task(self._watch(ctx), name="peers.zenoh.watch")
                tg.create_task(
                    self.plugin._send_cycles(ctx, "zenoh", self._seal, write, self.progress),
                    name="peers.zenoh.send",
                )
        finally:
            self.session, self._tg, self._declared = None, None, []
            await asyncio.to_thread(session.close)

    def counters(self) -> dict[str, int]:
        return {
            "bytes_out": self.bytes_out,
            "frames_out": self.frames_out,
            "stale": self.stale,
            "unverified": self.unverified,
            "connections": self.connections(),
        }

    def connections(self) -> int:
        """Zenoh sessions this robot holds open (to peers and routers)."""
        s = self.session
        return 0 if s is None else len(list(s.info.peers_zid())) + len(list(s.info.routers_zid()))

    def _seal(self, body: Outgoing) -> bytes:
        frame = encode_frame(self.our_key, self.me, "", self.counter + 1, body, self.plugin.limits)
        self.counter += 1
        return self.plugin.session + frame[LEN_BYTES:]

    # --- Zenoh's threads -------------------------------------------------------------------

    def _from_thread(self, fn: Any, *args: Any) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed: we are shutting down
                loop.call_soon_threadsafe(fn, *args)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """A peer's sample (Zenoh's thread): its size before its bytes, then the loop."""
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if name == self.me:
            return
        size = len(sample.payload)
        if size > SESSION_BYTES + self.net.max_frame_bytes:
            self._from_thread(self._refuse, "too_large", "", f"{size} bytes on {name!r}")
            return
        self._from_thread(self._enqueue, name, sample.payload.to_bytes())

    def _enqueue(self, name: str, data: bytes) -> None:
        if self._queued_bytes + len(data) > self._backlog:
            self._refuse("backlog", name, "receive queue full")
            return
        self._queued_bytes += len(data)
        self._queue.put_nowait((name, data))

    def _on_query(self, query: zenoh.Query) -> None:
        """A peer's challenge (Zenoh's thread): answer with our session and counter."""
        payload = query.payload
        if payload is None or len(payload) > HANDSHAKE_FRAME_BYTES:
            self._from_thread(self._refuse, "too_large", "", "challenge too large or empty")
            return
        try:
            env = open_frame(self.key, payload.to_bytes(), self.plugin.limits)
            if not isinstance(env.body, Challenge) or env.recipient != self.me:
                raise ProtocolError("expected a challenge to us")
            if not self.allowed(env.sender):
                raise ProtocolError(f"{env.sender!r} is not an allowed peer")
            hello = Hello(self.plugin.session, env.body.nonce)
            answer = encode_frame(
                self.key, self.me, env.sender, self.counter, hello, self.plugin.limits
            )[LEN_BYTES:]
        except WireError as exc:
            self._from_thread(self._refuse, exc.reason, "", f"challenge: {exc}")
            return
        query.reply(query.key_expr, answer)
        self._from_thread(self._answered, env.sender)

    # --- the event loop --------------------------------------------------------------------

    def _refuse(self, reason: str, name: str, detail: str) -> None:
        """Count a refusal: charged to ``name`` if it is a believed peer, else unauthenticated
        (a sample's size is refused before anyone could be told from anyone)."""
        assert self._ctx is not None
        sender = self.senders.get(name)
        peer = name if sender is not None and sender.session is not None else None
        self.plugin._reject(self._ctx, reason, peer, f"zenoh:{name}", detail)

    def _link(self, peer: str) -> LinkStats:
        """``peer``'s counters; a new one starts with what we published so far, which every
        subscriber could hear."""
        new = peer not in self.plugin.links
        stats = self.plugin.link(peer)
        if new:
            stats.bytes_out, stats.frames_out = self.bytes_out, self.frames_out
        return stats

    def _answered(self, peer: str) -> None:
        """A peer believes our session now: it gets our map and merge again."""
        self._link(peer).connects_out += 1
        self.progress.restart()

    async def _receive(self, ctx: PluginContext) -> None:
        while True:
            name, data = await self._queue.get()
            self._queued_bytes -= len(data)
            try:
                await self._take(ctx, name, data)
            except WireError as exc:
                self._refuse(exc.reason, name, str(exc))

    async def _take(self, ctx: PluginContext, name: str, data: bytes) -> None:
        if not self.allowed(name):
            raise ProtocolError(f"{name!r} is not an allowed peer")
        if len(data) <= SESSION_BYTES + TAG_BYTES:
            raise MalformedFrame("sample too short")
        session, frame = data[:SESSION_BYTES], data[SESSION_BYTES:]
        key, limits = session_key(self.key, session), self.plugin.limits
        try:
            if len(frame) > OFFLOAD_BYTES:
                env = await ctx.in_thread(open_frame, key, frame, limits)
            else:
                env = open_frame(key, frame, limits)
        except WireError as exc:  # whoever sent it, it is not the fleet's: unauthenticated
            self.plugin._reject(ctx, exc.reason, None, f"zenoh:{name}", str(exc))
            self.plugin.unauthenticated_bytes_in += len(data)
            return
        if env.sender != name or env.recipient:
            raise ProtocolError(f"frame from {env.sender!r} to {env.recipient!r} on {name!r}")
        if not isinstance(env.body, State | OccupancyGrid | MergeResult):
            raise ProtocolError(f"unexpected {env.type.name} published")
        sender = self.senders.setdefault(name, _Sender())
        if sender.session != session:
            # A new peer, a restart or a recording: the peer's answer tells (_challenge).
            self.unverified += 1
            self._ask(name, session)
            return
        if env.counter <= sender.baseline:
            self.stale += 1
            return
        if env.counter <= sender.counter:
            raise ReplayError(f"counter {env.counter} after {sender.counter}")
        sender.counter, sender.heard = env.counter, time.monotonic()
        stats = self.plugin.links[name]
        stats.bytes_in += len(data)
        stats.frames_in += 1
        self.plugin._deliver(ctx, name, env.body)

    def _ask(self, name: str, session: bytes) -> None:
        """Challenge ``name`` about ``session``, unless a challenge is out or was lately."""
        sender = self.senders[name]
        now = time.monotonic()
        if sender.asking is not None or now - sender.asked_at < self.net.handshake_timeout_s:
            return
        assert self._tg is not None
        assert self._ctx is not None
        sender.asking, sender.asked_at = session, now
        self._tg.create_task(
            self._challenge(self._ctx, name, session), name=f"peers.zenoh.challenge.{name}"
        )

    async def _challenge(self, ctx: PluginContext, name: str, session: bytes) -> None:
        sender = self.senders[name]
        try:
            answer = await self._query(name)
        finally:
            sender.asking = None
        if answer is None:
            self._refuse("unverified", name, "no answer to the challenge")
            return
        env, hello = answer
        self._link(name)
        if sender.session != hello.session:
            previous = sender.session
            sender.session, sender.baseline = hello.session, env.counter
            sender.counter = env.counter
            if previous is not None:
                self.plugin._disconnected(ctx, name, previous)
            self.plugin._claim(ctx, name, hello.session, hello.session, f"zenoh:{name}")
        sender.heard = time.monotonic()
        if hello.session != session:
            self._refuse("replay", name, "frames of a session the peer does not answer for")

    async def _query(self, name: str) -> tuple[Envelope, Hello] | None:
        """Ask ``name`` for its session with a fresh nonce; its sealed answer, or None."""
        assert self.session is not None
        nonce = os.urandom(NONCE_BYTES)
        limits = self.plugin.limits
        challenge = encode_frame(self.key, self.me, name, 0, Challenge(nonce), limits)[LEN_BYTES:]
        session = self.session
        timeout = self.net.handshake_timeout_s

        def ask() -> list[bytes]:
            out = []
            try:
                replies = session.get(
                    f"{self.prefix}/challenge/{name}", payload=challenge, timeout=timeout
                )
                for reply in replies:
                    ok = reply.ok
                    if ok is not None and len(ok.payload) <= HANDSHAKE_FRAME_BYTES:
                        out.append(ok.payload.to_bytes())
            except zenoh.ZError:
                pass  # the session closes: no answer
            return out

        for data in await asyncio.to_thread(ask):
            try:
                env = open_frame(self.key, data, limits)
                if (
                    not isinstance(env.body, Hello)
                    or env.sender != name
                    or env.recipient != self.me
                ):
                    raise ProtocolError("expected a hello from the peer, to us")
                if not hmac.compare_digest(env.body.nonce, nonce):
                    raise ReplayError("hello does not answer this challenge")
            except WireError as exc:
                self._refuse(exc.reason, name, f"answer: {exc}")
                continue
            return env, env.body
        return None

    async def _watch(self, ctx: PluginContext) -> None:
        """A believed peer silent for ``silence_timeout_s`` is disconnected and must answer
        a new challenge to be heard again."""
        while True:
            await asyncio.sleep(WATCH_S)
            now = time.monotonic()
            for name, sender in self.senders.items():
                if sender.session is not None and now - sender.heard > self.net.silence_timeout_s:
                    self.plugin._disconnected(ctx, name, sender.session)
                    sender.session = None
                    self.plugin._reject(ctx, "silent", name, f"zenoh:{name}", "no frame")
