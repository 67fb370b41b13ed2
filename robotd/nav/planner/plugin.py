"""The ``planner`` plugin: the mission of :mod:`robotd.nav.planner.core` on the bus, saved
in the state store so that a restarted daemon resumes it.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

from robotd.bus import Subscription, select
from robotd.config import RobotConfig
from robotd.frames import CENTER, MAP, FrameError
from robotd.log import Throttle
from robotd.messages import CENTER as CENTER_TOPIC
from robotd.messages import (
    FRAMES,
    GYRO,
    MISSION,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    Frames,
    MissionStatus,
    NavGoal,
    NavStop,
    SceneCenter,
)
from robotd.nav.config import NavConfig
from robotd.nav.controller import observe_tree
from robotd.nav.planner.core import OPERATOR_STOP, Planner, finite_number, plan_from_config
from robotd.plugins import Plugin, PluginContext
from robotd.state import StateError

STORE_NAME = "mission"


RESUME_CENTER_TOL = 0.3
"""A saved mission resumes only if the centre is within this of the one it was made for (m)."""


def _near(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """The same centre, within what a saved mission tolerates."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= RESUME_CENTER_TOL


GAVE_UP_LOG_S = 60.0
"""The same give-up reason is logged at most once per this period."""


class PlannerPlugin(Plugin[NavConfig]):
    """The mission: the configured or operator's goals in order, detours, resuming after a
    restart.

    Reads ``frames`` (latest), ``gyro`` (latest), ``nav_goal``, ``nav_status``, ``nav_stop``,
    ``center``. Publishes ``nav_goal``, ``mission``.

    A new mission departs only once the base's gyro is calibrated (``gyro``), if the
    pipeline drives a base whose heading is the gyro's: a robot that sets off with its
    bias unmeasured turns its map by it all the way round.
    """

    name = "planner"
    section = "nav"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        nav = self.config
        self.planner = Planner(
            nav.circumvent_offset,
            nav.circumvent_pass,
            2.0 * nav.guards.robot_radius,
            math.radians(nav.controller.passed_tol_deg),
            3.0 * nav.controller.d_tol,
        )
        self.started = False
        """A mission began (configured, resumed, the operator's) or was stopped."""
        self._saved: dict[str, Any] | None = None
        self._published: MissionStatus | None = None
        self._saved_key: tuple[Any, ...] | None = None
        self._center: tuple[float, float] | None = None
        self._new_center: tuple[float, float] | None = None
        """The operator's centre a new mission waits for, until the frames show it."""
        self._gave_up_log = Throttle(GAVE_UP_LOG_S)
        base = robot.devices.base
        self._gyro_ready = not (
            "kobuki" in robot.pipeline and base.use_gyro_heading and base.gyro_calibration_s > 0
        )
        """The gyro's bias is measured, or nothing waits for it."""
        self._told_waiting = False

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        if not self.started:
            self._saved = self._load(ctx)
        status = bus.subscribe(NAV_STATUS, "queue", maxsize=64, name="planner.status")
        goals = bus.subscribe(NAV_GOAL, "queue", maxsize=16, name="planner.goal")
        stops = bus.subscribe(NAV_STOP, "queue", maxsize=16, name="planner.stop")
        centers = bus.subscribe(CENTER_TOPIC, "queue", maxsize=8, name="planner.center")
        frames = bus.subscribe(FRAMES, "latest", name="planner.frames", replay_latest=True)
        gyro = bus.subscribe(GYRO, "latest", name="planner.gyro", replay_latest=True)
        subs: tuple[Subscription[Any], ...] = (frames, gyro, goals, stops, centers, status)
        try:
            async for sub, msg in select(*subs):
                if sub is frames:
                    self._on_frames(ctx, msg)
                elif sub is gyro:
                    self._gyro_ready = self._gyro_ready or msg.calibrated
                elif sub is goals:
                    self._on_goal(ctx, msg)
                elif sub is stops:
                    self._on_stop(ctx, msg)
                elif sub is centers:
                    self._on_center(ctx, msg)
                else:
                    self._send(ctx, self.planner.on_status(msg))
        finally:
            for sub in subs:
                sub.close()

    def _load(self, ctx: PluginContext) -> dict[str, Any] | None:
        try:
            saved = ctx.store.load_json(STORE_NAME)
        except StateError as exc:
            ctx.log.warning("saved mission unusable: starting afresh", error=str(exc))
            return None
        return saved

    def _on_frames(self, ctx: PluginContext, msg: Frames) -> None:
        """Follow the robot; start (or resume) the mission once the centre is known."""
        obs = observe_tree(msg.tree)
        if obs is None:
            return
        self.planner.locate(obs.d, obs.phi, obs.depart_bearing)
        try:
            center = msg.tree.lookup(MAP, CENTER)
        except FrameError:  # pragma: no cover - observe_tree found it
            return
        here = (center.x, center.y)
        self._center = here
        if self.started:
            return
        if self._new_center is not None:
            if not _near(here, self._new_center):
                return  # the centre broadcaster has not moved the centre yet
            self._new_center = None
        if not self._gyro_ready:
            if not self._told_waiting:
                self._told_waiting = True
                ctx.log.info("mission waits for the gyro's calibration (the robot stands)")
            return
        self.started = True
        now = time.monotonic()
        if self._saved is not None and self._resume(ctx, self._saved, now):
            return
        nav = self.robot.nav
        if nav.goals or nav.circle_steps:
            plan = plan_from_config(self.robot, obs.d, obs.phi, obs.depart_bearing)
            ctx.log.info("mission", goals=len(plan))
            self._send(ctx, self.planner.set_plan(plan, now))

    def _resume(self, ctx: PluginContext, saved: dict[str, Any], now: float) -> bool:
        """Resume the saved mission if it was made for this centre."""
        center = saved.get("center")
        here = self._center
        if not (isinstance(center, list) and len(center) == 2 and here is not None):
            ctx.log.warning("saved mission has no centre: starting afresh")
            return False
        try:
            cx, cy = (finite_number(v, "center") for v in center)
            if not _near((cx, cy), here):
                ctx.log.info("saved mission is for another centre: starting afresh")
                return False
            self.planner.load_state(saved, now, time.time())
        except ValueError as exc:
            ctx.log.warning("saved mission unusable: starting afresh", error=str(exc))
            return False
        p = self.planner
        ctx.log.info(
            "mission resumed",
            reached=p.index,
            total=len(p.plan),
            detours=p.detours,
            completed=p.completed,
            gave_up=p.gave_up or None,
        )
        self._send(ctx, p.resume(now))
        return True

    def _on_center(self, ctx: PluginContext, center: SceneCenter) -> None:
        """The operator clicked a centre: a new circle about it if the mission is over
        (completed, stopped, given up) or was made for another centre; the same centre
        clicked again while circling changes nothing."""
        if not self.started:
            return  # the first mission starts from the frames
        here = (center.x, center.y)
        p = self.planner
        over = not p.plan or p.completed or bool(p.gave_up)
        if not over and self._center is not None and _near(here, self._center):
            return
        ctx.log.info("new centre: a new mission", x=round(center.x, 3), y=round(center.y, 3))
        self.started, self._saved, self._new_center = False, None, here

    def _on_goal(self, ctx: PluginContext, goal: NavGoal) -> None:
        if goal.goal_id in self.planner.issued:
            return
        ctx.log.info("operator goal replaces the mission", goal_id=goal.goal_id)
        self.started = True
        self.planner.adopt(goal, time.monotonic())
        self._send(ctx, None)

    def _on_stop(self, ctx: PluginContext, _stop: NavStop) -> None:
        self.started = True
        self.planner.stop(time.monotonic())
        self._send(ctx, None)

    def _send(self, ctx: PluginContext, goal: NavGoal | None) -> None:
        """Publish the next goal, and the mission if it changed (saved, and logged)."""
        planner = self.planner
        if goal is not None:
            ctx.log.debug(
                "next goal",
                goal_id=goal.goal_id,
                d=round(goal.d, 3),
                theta_deg=round(math.degrees(goal.theta), 1),
                detour=planner.side,
            )
            ctx.bus.publish(NAV_GOAL, goal)
        now = time.monotonic()
        mission = planner.mission(now)
        before = self._published
        if before is None or replace(before, stamp=now) != mission:
            self._published = mission
            ctx.bus.publish(MISSION, mission)
            self._log_change(ctx, before, mission, now)
        key = planner.progress_key()
        if key == self._saved_key:
            return
        self._saved_key = key
        state = planner.to_state(now, time.time())
        state["center"] = list(self._center) if self._center is not None else None
        try:
            ctx.store.save_json(STORE_NAME, state)
        except OSError as exc:
            ctx.log.warning("cannot save the mission", error=str(exc))

    def _log_change(
        self, ctx: PluginContext, before: MissionStatus | None, now_: MissionStatus, now: float
    ) -> None:
        """One line per change that matters: a goal reached, a detour, the end."""
        if before is None:
            return
        if now_.goals_reached > before.goals_reached and before.goals_total == now_.goals_total:
            ctx.log.info("goal reached", reached=now_.goals_reached, total=now_.goals_total)
        if now_.detours > before.detours:
            ctx.log.info("detour", side=self.planner.side, detours=now_.detours)
        if now_.completed and not before.completed:
            time_s = now_.time_s(now)
            ctx.log.info("mission completed", time_s=None if time_s is None else round(time_s, 1))
        if before.gave_up and not now_.gave_up and now_.goals_total == before.goals_total:
            ctx.log.info("trying again", after=before.gave_up, retry=self.planner.retries)
        if now_.gave_up and now_.gave_up != before.gave_up:
            if now_.gave_up == OPERATOR_STOP:
                ctx.log.info("mission stopped", reached=now_.goals_reached)
            else:
                held = self._gave_up_log.allow(now_.gave_up)
                if held is not None:
                    ctx.log.warning(
                        "cannot get around the obstacle", reason=now_.gave_up, suppressed=held
                    )
