"""Writing bus messages to Foxglove channels, shared by the recorder and the live server.

A :class:`ChannelWriter` owns the channels of one ``foxglove.Context`` and turns each bus
message into its Foxglove messages (see :mod:`robotd.record.convert`) and, for the topics it
is told to, into the exact ``/robotd/<topic>`` JSON record replay reads back. It is
confined to one thread (the recorder's or the live server's), never the event loop:
converting a map and compressing chunks take milliseconds.

Exact records are ``{"seq", "recv", "msg"}``: ``seq`` numbers messages in the order the bus
delivered them (across topics and rotated files), ``recv`` is the monotonic time of delivery.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import queue
import re
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

import foxglove
from foxglove import channels as fxc

from robotd import messages
from robotd.bus import Subscription, Topic
from robotd.frames import BASE_LINK, MAP
from robotd.record import convert
from robotd.record.codec import to_jsonable

KNOWN_TOPICS: dict[str, Topic[Any]] = {
    t.name: t for t in vars(messages).values() if isinstance(t, Topic)
}

EXACT_PREFIX = "/robotd/"
LOG_TOPIC = "/log"


def exact_topic(name: str) -> str:
    return EXACT_PREFIX + name


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)[:64] or "_"


@dataclass(frozen=True, slots=True)
class BusItem:
    """One message as the bus delivered it. ``origin`` names the robot it is about when one
    writer shows several (the station): its topics become ``/<origin>/scan`` ..., its frames
    ``<origin>/map`` ...; "" for the robot's own recorder and live view."""

    seq: int
    topic: str
    msg: Any
    recv: float
    origin: str = ""


@dataclass(frozen=True, slots=True)
class LogItem:
    event: Mapping[str, Any]
    method: str
    epoch: float


Item = BusItem | LogItem


class ChannelWriter:
    """Converts and logs messages on the channels of ``context`` (one thread only).

    ``exact`` names the topics that also get their exact JSON channel; topics without a
    Foxglove schema always get it (it is their only form).
    """

    TYPED = frozenset({"scan", "odom", "pose", "map", "frames", "peer_state"})

    def __init__(
        self, context: foxglove.Context, offset: float, exact: Collection[str] | None = None
    ) -> None:
        self.context = context
        self.offset = offset
        self.exact = exact
        self._channels: dict[str, Any] = {}
        self._based: set[str] = set()
        """Frame prefixes whose base_link the frame tree places (then it alone does)."""
        self._peer_map_versions: dict[str, int] = {}
        self._last_log_time = 0
        self.written = 0

    def new_file(self) -> None:
        """Forget what a new file cannot refer back to (peer maps written once per version)."""
        self._peer_map_versions.clear()

    def _channel(self, topic: str, factory: Callable[[], Any]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = factory()
        return ch

    def _typed(self, cls: Any, topic: str) -> Any:
        return self._channel(topic, lambda: cls(topic, context=self.context))

    def _json(self, topic: str, title: str) -> Any:
        schema = {"type": "object", "title": title}
        return self._channel(
            topic, lambda: foxglove.Channel(topic, schema=schema, context=self.context)
        )

    def _log_time(self, epoch: float) -> int:
        """Nanoseconds, strictly increasing, so log-time order is delivery order."""
        t = max(int(epoch * 1e9), self._last_log_time + 1)
        self._last_log_time = t
        return t

    def write(self, item: Item) -> None:
        if isinstance(item, LogItem):
            msg = convert.log_message(item.event, item.method, item.epoch)
            log_time = self._log_time(item.epoch)
            self._typed(fxc.LogChannel, LOG_TOPIC).log(msg, log_time=log_time)
        else:
            self._write_bus(item)
        self.written += 1

    def _write_bus(self, item: BusItem) -> None:
        lt = self._log_time(item.recv + self.offset)
        msg, off = item.msg, self.offset
        name = item.topic
        ns = f"/{_safe(item.origin)}" if item.origin else ""
        fp = f"{item.origin}/" if item.origin else ""
        if name == "scan":
            self._typed(fxc.LaserScanChannel, ns + "/scan").log(
                convert.laser_scan(msg, off, fp + BASE_LINK), log_time=lt
            )
        elif name == "odom":
            self._typed(fxc.OdometryChannel, ns + "/odom").log(
                convert.odometry(msg, off, fp), log_time=lt
            )
        elif name == "pose":
            self._typed(fxc.PoseInFrameChannel, ns + "/pose").log(
                convert.pose_in_frame(msg, off, fp), log_time=lt
            )
            if fp not in self._based:
                self._typed(fxc.FrameTransformsChannel, "/tf").log(
                    convert.pose_transform(msg, off, fp), log_time=lt
                )
        elif name == "map":
            self._typed(fxc.GridChannel, ns + "/map").log(
                convert.grid(msg, off, fp + MAP), log_time=lt
            )
        elif name == "frames":
            # Once the tree places base_link, it alone publishes that transform: two
            # parents for one frame would make Foxglove flicker between them.
            for child in msg.tree.edges:
                if child.endswith(BASE_LINK) and child != BASE_LINK:
                    self._based.add(fp + child[: -len(BASE_LINK)])
                elif child == BASE_LINK:
                    self._based.add(fp)
            self._typed(fxc.FrameTransformsChannel, "/tf").log(
                convert.frame_transforms(msg, off, fp), log_time=lt
            )
        elif name == "peer_state":
            self._write_peer(msg, lt)
        if name not in self.TYPED or self.exact is None or name in self.exact:
            self._write_exact(item, lt)

    def _write_peer(self, state: messages.PeerState, lt: int) -> None:
        peer = _safe(state.name)
        off = self.offset
        p = convert.peer_pose(state, off)
        if p is not None:
            self._typed(fxc.PoseInFrameChannel, f"/peers/{peer}/pose").log(p, log_time=lt)
        g = convert.peer_grid(state, off)
        if g is not None:
            self._typed(fxc.GridChannel, f"/peers/{peer}/map").log(g, log_time=lt)
        self._json("/peers", "robotd.PeerSummary").log(convert.peer_summary(state), log_time=lt)

    def _write_exact(self, item: BusItem, lt: int) -> None:
        doc: dict[str, Any] = {"seq": item.seq, "recv": item.recv}
        body = to_jsonable(item.msg)
        if item.topic == "peer_state" and item.msg.map is not None:
            version = item.msg.map.version
            if self._peer_map_versions.get(item.msg.name) == version:
                body["map"] = None
                doc["map_unchanged"] = True
            else:
                self._peer_map_versions[item.msg.name] = version
        doc["msg"] = body
        ch = self._json(exact_topic(item.topic), f"robotd.{type(item.msg).__name__}")
        ch.log(json.dumps(doc, separators=(",", ":")).encode(), log_time=lt)


class SinkWorker:
    """Feeds a bounded queue of items to ``handle`` on a thread of its own.

    The event loop only enqueues (``submit`` never blocks); when the worker falls behind, the
    oldest items are dropped and counted, so a slow disk costs history, never the loop. The
    owner runs :meth:`run` in a dedicated one-thread executor and awaits it, so an error in
    the worker surfaces in the plugin's ``run``. ``idle`` is called on that thread whenever
    no item came for ``idle_s`` (the recorder writes its chunk out then).
    """

    def __init__(
        self,
        handle: Callable[[Item], None],
        maxsize: int = 4096,
        *,
        idle: Callable[[], object] | None = None,
        idle_s: float = 0.1,
    ) -> None:
        self._handle = handle
        self._idle = idle
        self._idle_s = idle_s
        self._queue: queue.Queue[Item | None] = queue.Queue(maxsize)
        self._lock = threading.Lock()
        self.drops = 0

    def _put(self, item: Item | None) -> None:
        with self._lock:
            while True:
                try:
                    self._queue.put_nowait(item)
                    return
                except queue.Full:
                    with contextlib.suppress(queue.Empty):
                        self._queue.get_nowait()
                        self.drops += 1

    def submit(self, item: Item) -> None:
        self._put(item)

    def stop(self) -> None:
        """Ask :meth:`run` to finish what is queued and return."""
        self._put(None)

    def pending(self) -> int:
        return self._queue.qsize()

    def run(self) -> None:
        """The worker loop (blocking): handle items until :meth:`stop`."""
        timeout = None if self._idle is None else self._idle_s
        while True:
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                if self._idle is not None:
                    self._idle()
                continue
            if item is None:
                return
            self._handle(item)


async def forward(sub: Subscription[Any], worker: SinkWorker, seq: itertools.count[int]) -> None:
    """Hand every message of ``sub`` to ``worker``, numbered in the order they arrive."""
    async for msg in sub:
        worker.submit(BusItem(next(seq), sub.topic.name, msg, time.monotonic()))


def drain(subs: list[Subscription[Any]], worker: SinkWorker, seq: itertools.count[int]) -> None:
    """On stop: hand over what the subscriptions still hold, then close them."""
    for sub in subs:
        while (msg := sub.get_nowait()) is not None:
            worker.submit(BusItem(next(seq), sub.topic.name, msg, time.monotonic()))
        sub.close()
