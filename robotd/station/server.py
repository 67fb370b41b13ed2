"""``robotd station --config station.yaml``: the fleet in one Foxglove WebSocket server, and
the panels' publishes turned into commands.

Channels (each robot's under its name, frames prefixed the same way, see
:mod:`robotd.station.fleet`):

=======================  ===========================  ========================================
topic                    schema                       what
=======================  ===========================  ========================================
``/<robot>/map``         foxglove.Grid                the robot's map (``shade``, ``occupancy``)
``/<robot>/scan``        foxglove.LaserScan           its latest scan (``<robot>/base_link``)
``/<robot>/pose``        foxglove.PoseInFrame         base_link in ``<robot>/map``
``/<robot>/status``      JSON robotd.RobotStatus      its report and the link's age
``/tf``                  foxglove.FrameTransforms     every robot's frames and ``fleet``
``/fleet/map``           foxglove.Grid                the merged map in the common frame
``/fleet/circles``       foxglove.SceneUpdate         each robot's circle, place and state
``/fleet/status``        JSON robotd.FleetStatus      the status table's rows
=======================  ===========================  ========================================

The conversions are the recorder's (:class:`robotd.record.sink.ChannelWriter`, its writer
thread); the server advertises client publishing in JSON, and what the panels send on
``/<robot>/{clicked_point,goal,cmd_vel,stop}`` and ``/fleet/stop`` is parsed by
:mod:`robotd.station.panels` and sent over the robot's link; the outcome comes back to the
panels as a server status message (and a log line).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import itertools
import json
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fxc
from foxglove.messages import (
    Color,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Vector3,
)
from foxglove.websocket import Capability, ChannelView, Client, ClientChannel, ServerListener

from robotd.frames import CENTER, MAP, FrameError, Pose2D
from robotd.log import Throttle
from robotd.messages import Frames, OccupancyGrid, PoseStamped, Scan
from robotd.net.wire.operator_bodies import Ack, Report, ScanReport
from robotd.record import convert
from robotd.record.codec import to_jsonable
from robotd.record.sink import BusItem, ChannelWriter, SinkWorker
from robotd.station import panels
from robotd.station.config import StationConfig
from robotd.station.fleet import (
    FLEET_FRAME,
    common_rotations,
    fleet_tree,
    frame_of,
    goal_at,
    point_in,
    status_row,
)
from robotd.station.link import LinkDown, RobotLink

PUBLISH_PERIOD_S = 0.2
"""Frames, circles and status go to Foxglove at this period."""
FLEET_MAP_PERIOD_S = 2.0
"""The merged map is rebuilt at most this often (and only when a map or merge changed)."""
MAX_PENDING_REQUESTS = 256
TELL_PERIOD_S = 10.0
"""A repeated panel problem (a teleop on a dead link...) is told once per this."""
PALETTE = [(0.1, 0.6, 1.0), (1.0, 0.35, 0.2), (0.2, 0.8, 0.3), (0.9, 0.75, 0.1), (0.7, 0.3, 0.9)]


def scan_of(report: ScanReport, stamp: float) -> Scan:
    """A robot's display scan as the recorder's Scan (angles spread evenly, as drawn)."""
    mm = np.frombuffer(report.ranges_mm, "<u2")
    n = len(mm)
    return Scan(
        stamp=stamp,
        angles=np.linspace(report.start_angle, report.end_angle, n),
        ranges=mm.astype(np.float64) / 1000.0,
        valid=mm > 0,
        quality=np.zeros(n, np.uint8),
        range_min=0.0,
        range_max=report.range_max,
        scan_time=0.0,
    )


def fleet_grid(
    entries: Sequence[tuple[str, OccupancyGrid, tuple[float, float], float]], stamp: float
) -> OccupancyGrid:
    """The merged map in the common frame: each ``(name, map, centre, rotation)`` turned
    about its centre into the common frame (§3.3), occupied where any map says so, free
    where one does and none says occupied. CPU work: run it off the event loop."""
    from robotd.merge.grid import FREE, OCC, GridMap
    from robotd.merge.verify import on_canvas

    maps = [GridMap.from_occupancy(g, c, name) for name, g, c, _ in entries]
    res = min(m.resolution for m in maps)
    half = math.ceil(max(m.extent() for m in maps) / res) + 2
    occ = np.zeros((2 * half, 2 * half), bool)
    free = np.zeros_like(occ)
    for m, (_, _, _, rotation) in zip(maps, entries, strict=True):
        codes = on_canvas(m, half, res, rotation + m.yaw, (0.0, 0.0))
        occ |= codes == OCC
        free |= codes == FREE
    data = np.full(occ.shape, -1, np.int8)
    data[free] = 0
    data[occ] = 100
    return OccupancyGrid(stamp, res, Pose2D(-half * res, -half * res, 0.0), data)


def _color(i: int, alpha: float = 1.0) -> Color:
    r, g, b = PALETTE[i % len(PALETTE)]
    return Color(r=r, g=g, b=b, a=alpha)


def circles(
    order: Sequence[str], reports: Mapping[str, Report], ts: Any, links: Mapping[str, str]
) -> SceneUpdate:
    """Each robot's circle about its centre (radius d), and a label where it is: its state,
    θ and d (Fig. 3.3), the link if it is not up."""
    entities = []
    for i, name in enumerate(order):
        r = reports.get(name)
        if r is None or r.center is None:
            continue
        lines, texts = [], []
        if r.d is not None:
            pts = [
                Point3(x=r.d * math.cos(a), y=r.d * math.sin(a), z=0.0)
                for a in np.linspace(0.0, 2.0 * math.pi, 73)[:-1]
            ]
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineLoop,
                    thickness=2.0,
                    scale_invariant=True,
                    points=pts,
                    color=_color(i, 0.8),
                )
            )
        where = Pose2D()
        if r.pose is not None:
            where = Pose2D(r.pose.x - r.center[0], r.pose.y - r.center[1], 0.0)
        label = f"{name} {r.nav_state}"
        if r.d is not None and r.theta is not None:
            label += f"  θ {math.degrees(r.theta):+.0f}°  d {r.d:.2f} m"
        if links.get(name, "up") != "up":
            label += f"  [{links[name]}]"
        texts.append(
            TextPrimitive(
                pose=Pose(
                    position=Vector3(x=where.x, y=where.y, z=0.3),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=_color(i),
                text=label,
            )
        )
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame_of(name, CENTER),
                id=f"{name}/circle",
                frame_locked=True,
                lines=lines,
                texts=texts,
            )
        )
    return SceneUpdate(entities=entities)


class _Listener(ServerListener):
    """The server's callbacks (its own threads): client channels are remembered, and each
    client message is handed to the event loop, bounded."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        deliver: Callable[[str, bytes], None],
        subscribed: Callable[[str], None],
    ) -> None:
        self._loop, self._deliver, self._subscribed = loop, deliver, subscribed
        self._lock = threading.Lock()
        self._topics: dict[tuple[int, int], str] = {}
        self.pending = 0
        self.dropped = 0
        self.not_json: collections.Counter[str] = collections.Counter()

    def on_client_advertise(self, client: Client, channel: ClientChannel) -> None:
        with self._lock:
            if channel.encoding != "json":
                self.not_json[channel.encoding] += 1
                return
            self._topics[(client.id, channel.id)] = channel.topic

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._loop.call_soon_threadsafe(self._subscribed, channel.topic)

    def on_client_unadvertise(self, client: Client, client_channel_id: int) -> None:
        with self._lock:
            self._topics.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Client, client_channel_id: int, data: bytes) -> None:
        with self._lock:
            topic = self._topics.get((client.id, client_channel_id))
            if topic is None:
                return
            if self.pending >= MAX_PENDING_REQUESTS:
                self.dropped += 1
                return
            self.pending += 1
        self._loop.call_soon_threadsafe(self._take, topic, bytes(data))

    def _take(self, topic: str, data: bytes) -> None:
        with self._lock:
            self.pending -= 1
        self._deliver(topic, data)


class Station:
    """The station process: one link per robot, one Foxglove server (see the module doc)."""

    def __init__(self, cfg: StationConfig, key: bytes, log: Any) -> None:
        self.cfg, self.log = cfg, log
        self.order = [r.name for r in cfg.robots]
        self.links = {
            r.name: RobotLink(cfg, r, key, maps=True, scans=True, on_message=self._on_message)
            for r in cfg.robots
        }
        self.context = foxglove.Context()
        self.writer = ChannelWriter(self.context, convert.epoch_offset(), exact=frozenset())
        self.worker = SinkWorker(self.writer.write, cfg.foxglove.queue_size)
        self.maps: dict[str, OccupancyGrid] = {}
        self.server: Any = None
        self.listening = asyncio.Event()
        self.requests: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue()
        self.outcomes: collections.Counter[str] = collections.Counter()
        """Panel requests by outcome: ``ok``, ``refused`` (by a robot), ``invalid``, ``down``."""
        self._seq = itertools.count(1)
        self._json: dict[str, Any] = {}
        self._scene = fxc.SceneUpdateChannel("/fleet/circles", context=self.context)
        self._fleet_map = fxc.GridChannel("/fleet/map", context=self.context)
        self._fleet_inputs: tuple[Any, ...] | None = None
        self._fleet_last: Any = None
        self._fleet_built = -math.inf
        self._tasks: set[asyncio.Task[Any]] = set()
        self._tell_throttle = Throttle(TELL_PERIOD_S)
        self._link_state: dict[str, str] = {}
        self._listener: _Listener | None = None

    @property
    def port(self) -> int:
        if self.server is None:
            raise RuntimeError("the station's server is not running")
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.foxglove.host}:{self.port}"

    # --- running ------------------------------------------------------------------------

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._listener = _Listener(loop, self._deliver, self._subscribed)
        executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="station-fox")
        self.server = await loop.run_in_executor(executor, self._start)
        job = loop.run_in_executor(executor, self.worker.run)
        self.log.info("station serving", url=self.url, robots=self.order)
        self.listening.set()
        try:
            async with asyncio.TaskGroup() as tg:
                for link in self.links.values():
                    tg.create_task(link.run(), name=f"station.link.{link.name}")
                tg.create_task(self._request_loop(), name="station.requests")
                tg.create_task(self._publish_loop(), name="station.publish")
                tg.create_task(self._watch(job), name="station.writer")
        finally:
            for task in self._tasks:
                task.cancel()
            self.worker.stop()
            try:
                async with asyncio.timeout(10.0):
                    await asyncio.shield(job)
                    await asyncio.shield(loop.run_in_executor(executor, self.server.stop))
            finally:
                executor.shutdown(wait=False)
                self.listening.clear()

    def _start(self) -> Any:
        return foxglove.start_server(
            name=f"robotd station {self.cfg.name}",
            host=self.cfg.foxglove.host,
            port=self.cfg.foxglove.port,
            capabilities=[Capability.ClientPublish],
            supported_encodings=["json"],
            server_listener=self._listener,
            context=self.context,
        )

    @staticmethod
    async def _watch(job: asyncio.Future[None]) -> None:
        await asyncio.shield(job)
        raise RuntimeError("the station's writer thread ended on its own")

    # --- from the robots ------------------------------------------------------------------

    def _submit(self, topic: str, msg: Any, now: float, origin: str) -> None:
        self.worker.submit(BusItem(next(self._seq), topic, msg, now, origin))

    def _on_message(self, robot: str, body: Any, now: float) -> None:
        if isinstance(body, Report):
            if body.pose is not None:
                self._submit("pose", PoseStamped(now, body.pose), now, robot)
        elif isinstance(body, OccupancyGrid):
            grid = dataclasses.replace(body, stamp=now)
            self.maps[robot] = grid
            self._submit("map", grid, now, robot)
        elif isinstance(body, ScanReport):
            self._submit("scan", scan_of(body, now), now, robot)

    def _subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic``: a map, which changes rarely, is sent again at
        once (others follow at their own rate)."""
        now = time.monotonic()
        if topic == "/fleet/map" and self._fleet_last is not None:
            self._fleet_map.log(self._fleet_last)
            return
        for name, grid in self.maps.items():
            if topic == f"/{name}/map":
                self._submit("map", grid, now, name)

    def link_states(self, now: float) -> dict[str, str]:
        """Each link as the status shows it: ``up``, ``stale N s``, or why it is down."""
        out = {}
        for name, link in self.links.items():
            if link.ready.is_set():
                age = link.age(now)
                stale = age is not None and age > self.cfg.stale_s
                out[name] = f"stale {age:.1f} s" if stale and age is not None else "up"
            else:
                out[name] = f"down: {link.last_end or 'connecting'}"
        return out

    async def _publish_loop(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            now = time.monotonic()
            self._publish(now)
            await self._maybe_fleet_map(now)
            deadline = max(deadline + PUBLISH_PERIOD_S, loop.time())
            await asyncio.sleep(deadline - loop.time())

    def _publish(self, now: float) -> None:
        reports = {n: link.report for n, link in self.links.items() if link.report is not None}
        states = self.link_states(now)
        for name, state in states.items():
            if self._link_state.get(name) != state and not state.startswith("stale"):
                self.log.info("robot link", robot=name, state=state)
            self._link_state[name] = state
        tree = fleet_tree(self.order, reports)
        self._submit("frames", Frames(now, tree), now, "")
        ts = convert.timestamp(now, self.writer.offset)
        self._scene.log(circles(self.order, reports, ts, states))
        rows = []
        for name in self.order:
            link = self.links[name]
            row = status_row(name, link.report, link.age(now), states[name], self.cfg.stale_s)
            rows.append(row)
            doc = {
                "robot": name,
                "link": states[name],
                "age_s": row.get("age_s"),
                "report": to_jsonable(link.report),
            }
            self._log_json(f"/{name}/status", "robotd.RobotStatus", doc)
        self._log_json("/fleet/status", "robotd.FleetStatus", {"robots": rows})

    def _log_json(self, topic: str, title: str, doc: Any) -> None:
        ch = self._json.get(topic)
        if ch is None:
            schema = {"type": "object", "title": title}
            ch = self._json[topic] = foxglove.Channel(topic, schema=schema, context=self.context)
        ch.log(json.dumps(doc, separators=(",", ":")).encode())

    async def _maybe_fleet_map(self, now: float) -> None:
        """Rebuild ``/fleet/map`` when a merged robot's map or merge changed (at most every
        FLEET_MAP_PERIOD_S), off the loop."""
        if now - self._fleet_built < FLEET_MAP_PERIOD_S:
            return
        reports = {n: link.report for n, link in self.links.items() if link.report is not None}
        centred = [n for n in self.order if n in reports and reports[n].center is not None]
        _, rotations = common_rotations(centred, {n: reports[n].merge_current for n in centred})
        entries = []
        for name, rotation in rotations.items():
            grid, center = self.maps.get(name), reports[name].center
            if grid is not None and center is not None:
                entries.append((name, grid, center, rotation))
        if len(entries) < 2:
            return
        key = tuple((n, g.version, c, round(r, 4)) for n, g, c, r in entries)
        if key == self._fleet_inputs:
            return
        self._fleet_inputs, self._fleet_built = key, now
        grid = await asyncio.to_thread(fleet_grid, entries, now)
        self._fleet_last = await asyncio.to_thread(
            convert.grid, grid, self.writer.offset, FLEET_FRAME
        )
        self._fleet_map.log(self._fleet_last)

    # --- from the panels ----------------------------------------------------------------

    def _deliver(self, topic: str, data: bytes) -> None:
        self.requests.put_nowait((topic, data))

    def _tell(self, message: str, level: str = "info", key: Any = None) -> None:
        """Say ``message`` to the panels (a server status) and in the log; a ``key``ed
        message at most once per TELL_PERIOD_S."""
        if key is not None and self._tell_throttle.allow(key) is None:
            return
        getattr(self.log, level)("panel", message=message)
        if self.server is not None:
            status = {
                "info": foxglove.StatusLevel.Info,
                "warning": foxglove.StatusLevel.Warning,
            }.get(level, foxglove.StatusLevel.Error)
            self.server.publish_status(message, status)

    async def _request_loop(self) -> None:
        while True:
            topic, data = await self.requests.get()
            try:
                robot, kind = panels.route(topic)
                request = panels.parse(kind, data)
                if robot != panels.FLEET and robot not in self.links:
                    raise panels.PanelError(f"no robot named {robot!r} in this station")
                if robot == panels.FLEET and not isinstance(request, panels.StopRequest):
                    raise panels.PanelError("/fleet takes only stop")
            except panels.PanelError as exc:
                self.outcomes["invalid"] += 1
                self._tell(f"{topic[:80]}: {exc}", "warning", ("invalid", topic[:80]))
                continue
            if isinstance(request, panels.Twist):
                try:
                    self.links[robot].teleop(request.v, request.omega)
                except LinkDown as exc:
                    self.outcomes["down"] += 1
                    self._tell(f"teleop: {exc}", "warning", ("down", robot))
                continue
            targets = self.order if robot == panels.FLEET else [robot]
            for name in targets:
                task = asyncio.create_task(
                    self._command(name, request), name=f"station.command.{name}"
                )
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)

    async def _command(self, robot: str, request: panels.PanelRequest) -> None:
        """One panel request to one robot, and its outcome told to the panels."""
        link = self.links[robot]
        what = type(request).__name__
        try:
            ack = await self._send(link, request)
        except (LinkDown, TimeoutError) as exc:
            self.outcomes["down"] += 1
            self._tell(f"{robot}: {what} not delivered: {exc or 'no acknowledgement'}", "error")
            return
        except FrameError as exc:
            self.outcomes["invalid"] += 1
            self._tell(f"{robot}: {what}: {exc}", "warning")
            return
        if ack.ok:
            self.outcomes["ok"] += 1
            self._tell(f"{robot}: {self._describe(request)} acknowledged")
        else:
            self.outcomes["refused"] += 1
            self._tell(f"{robot} refused {self._describe(request)}: {ack.error}", "warning")

    async def _send(self, link: RobotLink, request: panels.PanelRequest) -> Ack:
        robot = link.name
        if isinstance(request, panels.StopRequest):
            return await link.stop()
        if isinstance(request, panels.GoalRequest):
            return await link.goal(request.d, request.theta, request.speed, request.direction)
        tree = fleet_tree(
            self.order, {n: k.report for n, k in self.links.items() if k.report is not None}
        )
        if isinstance(request, panels.ClickedPoint):
            x, y = point_in(tree, frame_of(robot, MAP), request.frame_id, request.x, request.y)
            return await link.center(x, y)
        assert isinstance(request, panels.GoalPoint)
        if link.report is None:
            raise FrameError("no report from the robot yet")
        x, y = point_in(tree, frame_of(robot, CENTER), request.frame_id, request.x, request.y)
        d, theta = goal_at(link.report, x, y)
        return await link.goal(d, theta, None, 0)

    @staticmethod
    def _describe(request: panels.PanelRequest) -> str:
        if isinstance(request, panels.ClickedPoint):
            return f"centre click at ({request.x:.2f}, {request.y:.2f}) in {request.frame_id!r}"
        if isinstance(request, panels.GoalRequest):
            return f"goal d {request.d:.2f} m θ {math.degrees(request.theta):.1f}°"
        if isinstance(request, panels.GoalPoint):
            return f"goal at ({request.x:.2f}, {request.y:.2f}) in {request.frame_id!r}"
        return "stop"
