"""The daemon's end of ``robotd ctl``: the control socket plugin (see :mod:`robotd.nav.ctl.cli`).

The report's operator clicked the scene centre and goals in RViz; here a local unix socket
(owner-only, mode 0600) takes one JSON object per line and answers one per line:

    {"cmd": "status"}
    {"cmd": "center", "x": 1.2, "y": -0.4}
    {"cmd": "goal", "d": 1.5, "theta_deg": 90, "speed": 0.1, "direction": 1}
    {"cmd": "stop"}

Replies are ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A garbled, hostile
or oversized line gets an error reply (an oversized one also closes the connection); it
never takes the plugin down. Numbers are checked against what is physically possible
(robotd/limits.py): a centre on the robot's own map and its margin, a goal the robot can
drive to.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import stat
import time
from pathlib import Path
from typing import Any

from robotd.aio import ConnectionTasks
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, MAP, FrameError
from robotd.limits import OutOfBounds, check_operator_center, check_operator_goal
from robotd.log import Throttle
from robotd.messages import (
    CENTER,
    FRAMES,
    GYRO,
    MERGE,
    MERGE_REJECTED,
    MISSION,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    OPERATOR_LINKS,
    PEERS_REJECTED,
    SAFETY,
    SLAM_STATUS,
    NavGoal,
    NavStop,
    SceneCenter,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav.config import NavConfig
from robotd.nav.ctl.cli import socket_path
from robotd.nav.ctl.request import RequestError, number, parse_request, required
from robotd.plugins import Plugin, PluginContext

MAX_LINE = 4096


MAX_CLIENTS = 8


IDLE_TIMEOUT_S = 60.0


ERROR_LOG_S = 60.0
"""A failure serving requests is logged once per this (with the count held back)."""


CTL_GOAL_ID_BASE = 1 << 30
"""Goal ids of operator goals, far from the planner's (which count up from 1)."""


class ControlSocketPlugin(Plugin[NavConfig]):
    """The operator's unix socket (``robotd ctl``) at ``nav.control_socket``.

    Reads the latest of many topics (for ``status``). Publishes ``center``, ``nav_goal``,
    ``nav_stop``.
    """

    name = "ctl"
    section = "nav"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.path = socket_path(robot)
        self._next_goal = CTL_GOAL_ID_BASE
        self._clients = ConnectionTasks()
        self._errors = Throttle(ERROR_LOG_S)

    async def run(self, ctx: PluginContext) -> None:
        sock = _bind_owner_only(self.path)
        server = await asyncio.start_unix_server(
            lambda r, w: self._clients.spawn(w, lambda: self._client(ctx, r, w), "ctl.client"),
            sock=sock,
            limit=MAX_LINE,
        )
        ctx.log.info("control socket", path=str(self.path))
        try:  # not serve_forever: cancelled, it waits for every client to leave (3.12+)
            await asyncio.get_running_loop().create_future()
        finally:
            await self._clients.close(server)
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    async def _client(
        self, ctx: PluginContext, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        if len(self._clients) > MAX_CLIENTS:  # this one counts
            await _reply(writer, {"ok": False, "error": "too many clients"})
            return
        try:
            while True:
                try:
                    async with asyncio.timeout(IDLE_TIMEOUT_S):
                        line = await reader.readline()
                except ValueError:  # line longer than MAX_LINE: the stream cannot resync
                    await _reply(writer, {"ok": False, "error": f"line over {MAX_LINE} bytes"})
                    return
                except TimeoutError:
                    return
                if not line:
                    return
                if not line.strip():
                    continue
                await _reply(writer, self.serve(ctx, line))
        except ConnectionError:
            return

    def serve(self, ctx: PluginContext, line: bytes) -> dict[str, Any]:
        """The reply to one request line. A bug met while serving it costs that request
        (an error reply, one log line per ERROR_LOG_S), not the connection."""
        try:
            return self.handle(ctx, parse_request(line))
        except RequestError as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:
            held = self._errors.allow(type(exc).__name__)
            if held is not None:
                ctx.log.error("request failed", error=repr(exc), suppressed=held, exc_info=True)
            return {"ok": False, "error": f"internal error: {type(exc).__name__}"}

    def handle(self, ctx: PluginContext, req: dict[str, Any]) -> dict[str, Any]:
        """Serve one parsed request."""
        cmd = req["cmd"]
        now = time.monotonic()
        bus = ctx.bus
        if cmd == "status":
            return {"ok": True, **status_snapshot(ctx, now)}
        if cmd == "center":
            x, y = required(req, "x"), required(req, "y")
            try:
                check_operator_center(self.robot, x, y, bus.latest(MAP_TOPIC))
            except OutOfBounds as exc:
                raise RequestError(str(exc)) from None
            bus.publish(CENTER, SceneCenter(now, x, y))
            ctx.log.info("operator centre", x=x, y=y)
            return {"ok": True, "center": [x, y]}
        if cmd == "goal":
            d, theta_deg = required(req, "d"), required(req, "theta_deg")
            speed = number(req, "speed", optional=True)
            direction = req.get("direction", 0)
            if isinstance(direction, bool) or not isinstance(direction, int):
                raise RequestError("'direction' must be -1, 0 or 1")
            center = bus.latest(CENTER)
            xy = None if center is None else (center.x, center.y)
            try:
                check_operator_goal(
                    self.robot, d, math.radians(theta_deg), speed, direction, xy,
                    bus.latest(MAP_TOPIC),
                )  # fmt: skip
            except OutOfBounds as exc:
                raise RequestError(str(exc)) from None
            self._next_goal += 1
            theta = math.radians(theta_deg)
            bus.publish(
                NAV_GOAL,
                NavGoal(
                    now,
                    d,
                    math.atan2(math.sin(theta), math.cos(theta)),
                    speed,
                    direction,
                    self._next_goal,
                ),
            )
            ctx.log.info("operator goal", d=d, theta_deg=theta_deg, goal_id=self._next_goal)
            return {"ok": True, "goal_id": self._next_goal}
        if cmd == "stop":
            bus.publish(NAV_STOP, NavStop(now, "operator"))
            ctx.log.info("operator stop")
            return {"ok": True}
        raise RequestError(f"unknown cmd {cmd[:40]!r} (status, center, goal, stop)")


def status_snapshot(ctx: PluginContext, now: float) -> dict[str, Any]:
    """What ``robotd ctl status`` shows: navigation state, centre, pose, last safety event,
    the mission (``time_s`` from its start to its end, or to now while it runs)."""
    bus = ctx.bus
    out: dict[str, Any] = {"robot": ctx.robot.name}
    nav = bus.latest(NAV_STATUS)
    out["nav"] = (
        None
        if nav is None
        else {
            "state": nav.state.value,
            "d": _finite(nav.d),
            "theta_deg": _finite(math.degrees(nav.theta)),
            "goal_id": nav.goal_id,
            "reason": nav.reason,
            "age_s": round(now - nav.stamp, 3),
        }
    )
    center = bus.latest(CENTER)
    out["center"] = None if center is None else [center.x, center.y]
    frames = bus.latest(FRAMES)
    pose = None
    if frames is not None:
        with contextlib.suppress(FrameError):
            p = frames.tree.lookup(MAP, BASE_LINK)
            pose = {"x": p.x, "y": p.y, "theta_deg": math.degrees(p.theta)}
    out["pose"] = pose
    event = bus.latest(SAFETY)
    out["safety"] = (
        None
        if event is None
        else {"kind": event.kind, "detail": event.detail, "active": event.active}
    )
    mission = bus.latest(MISSION)
    time_s = None if mission is None else mission.time_s(now)
    out["mission"] = (
        None
        if mission is None
        else {
            "completed": mission.completed,
            "goals_reached": mission.goals_reached,
            "goals_total": mission.goals_total,
            "detours": mission.detours,
            "gave_up": mission.gave_up,
            "time_s": None if time_s is None else round(time_s, 3),
        }
    )
    gyro = bus.latest(GYRO)
    out["gyro"] = (
        None
        if gyro is None
        else {
            "bias_deg_min": round(math.degrees(gyro.bias_rad_s) * 60.0, 4),
            "learned_s": round(gyro.learned_s, 1),
            "calibrated": gyro.calibrated,
        }
    )
    slam = bus.latest(SLAM_STATUS)
    out["slam"] = {
        "updates": 0 if slam is None else slam.updates,
        "dropped_scans": 0 if slam is None else slam.dropped,
        "maps": bus.stats[MAP_TOPIC.name].published,
    }
    merge = bus.latest(MERGE)
    out["merge"] = {
        "hypotheses": bus.stats[MERGE.name].published,
        "last_accepted": None if merge is None else merge.accepted,
        "current": None
        if merge is None or merge.current is None
        else {k: math.degrees(v) for k, v in merge.current.items()},
    }
    links = bus.latest(OPERATOR_LINKS)
    out["operator"] = (
        None
        if links is None
        else {
            "stations": list(links.stations),
            "commands": links.commands,
            "send_cpu_s": round(links.send_cpu_s, 4),
        }
    )
    peers, intake = bus.latest(PEERS_REJECTED), bus.latest(MERGE_REJECTED)
    out["rejected"] = {
        "peers": {} if peers is None else peers.counts,
        "merge": {} if intake is None else intake.counts,
    }
    return out


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


async def _reply(writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
    writer.write(json.dumps(reply).encode() + b"\n")
    await writer.drain()


def _bind_owner_only(path: Path) -> socket.socket:
    """A listening unix socket at ``path`` that only its owner may connect to.

    Bound, chmod-ed to 0600, and only then listening, so that no one can connect while it
    still has the umask's mode. A stale socket left by a dead daemon is replaced; a live
    one, or anything that is not a socket, is an error.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise RuntimeError(f"{path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink()  # nobody listening: stale
        else:
            raise RuntimeError(f"{path}: another daemon is listening")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(str(path))
        os.chmod(path, 0o600)
        sock.listen(MAX_CLIENTS)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock
