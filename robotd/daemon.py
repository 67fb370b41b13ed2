"""The daemon: builds the pipeline from the config, supervises plugins, handles signals.

* A crashed plugin is logged with its traceback and restarted with exponential backoff
  (the count resets once it has run for ``healthy_after_s``).
* A critical plugin (``RobotConfig.critical``: the safety layer, the base driver) that fails
  makes the daemon command the base to stop and exit with EX_SOFTWARE, so that systemd
  restarts the whole daemon rather than running a robot without its safety.
* SIGTERM/SIGINT stop the pipeline in stages (controllers first, then drivers, then the
  executors), each with a timeout; tasks that would not stop are named in the log.
* sd_notify: READY=1 once every device reported up; WATCHDOG=1 only while the loops the
  robot's motion depends on tick (:meth:`Daemon.health`); STATUS= says what is degraded.
* Process-pool workers die with the daemon, however it dies (PR_SET_PDEATHSIG), and a job
  still running at shutdown is killed, not waited for.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import multiprocessing
import os
import random
import signal
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from robotd.backoff import backoff_s
from robotd.bus import Bus
from robotd.config import ConfigError, RobotConfig
from robotd.log import Throttle
from robotd.messages import BASE_CMD, CMD_VEL, DEVICE, VelocityCommand, VelocitySource
from robotd.plugins import Plugin, PluginContext, UnknownPlugin, get_logger, load_plugin
from robotd.systemd import Notifier, die_with_parent, watchdog_interval

EX_OK = 0
EX_SOFTWARE = 70


@dataclass
class Supervised:
    """One plugin under supervision."""

    name: str
    plugin: Plugin[Any]
    ctx: PluginContext
    critical: bool
    stage: int
    task: asyncio.Task[None] | None = None
    state: str = "starting"
    restarts: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class Timings:
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 30.0
    healthy_after_s: float = 30.0
    stage_timeout_s: float = 3.0
    emergency_timeout_s: float = 1.0
    pool_grace_s: float = 0.5
    """At shutdown, how long an idle process pool has to exit before its workers are
    killed: a job still running then (a merge cycle) has no one left to take its result."""
    status_period_s: float = 1.0
    """How often health is checked for STATUS= when systemd asked for no watchdog."""


@dataclass(frozen=True)
class Health:
    """The daemon's health, as systemd hears it.

    ``motion_safe`` feeds the watchdog: every loop the robot's motion depends on (the
    plugins with ``heartbeat_s``) ticks. When it is false systemd kills the daemon, runs
    ``robotd base stop`` and restarts it. A plugin the motion does not depend on (merge,
    peers, recording) crashing or in backoff only degrades ``status``: killing the whole
    robot for it would stop a robot that can drive safely (issue 14).
    """

    motion_safe: bool
    status: str


@dataclass
class Daemon:
    robot: RobotConfig
    plugin_classes: Mapping[str, type[Plugin[Any]]]
    timings: Timings = field(default_factory=Timings)
    notifier: Notifier = field(default_factory=Notifier)
    bus: Bus = field(default_factory=Bus)

    def __post_init__(self) -> None:
        self.log = get_logger("daemon").bind(robot=self.robot.name)
        self.exit_code = EX_OK
        self.stop_reason = ""
        self.not_stopped: list[str] = []
        self._stop = asyncio.Event()
        self._threads = concurrent.futures.ThreadPoolExecutor(
            max_workers=4, thread_name_prefix=f"robotd-{self.robot.name}"
        )
        self._processes: concurrent.futures.ProcessPoolExecutor | None = None
        self.ready_at: float | None = None
        """When READY=1 went out (every device up); heartbeats are due from then on."""
        self._background: set[asyncio.Task[Any]] = set()
        self.supervised: list[Supervised] = []
        for name, cls in self.plugin_classes.items():
            plugin = cls(self.robot)
            ctx = PluginContext(
                name=name,
                bus=self.bus,
                robot=self.robot,
                log=get_logger(name).bind(robot=self.robot.name),
                threads=self._threads,
                processes=self._process_pool,
            )
            self.supervised.append(
                Supervised(name, plugin, ctx, name in self.robot.critical, cls.shutdown_stage)
            )

    @classmethod
    def from_config(cls, robot: RobotConfig, **kwargs: Any) -> Daemon:
        """Resolve the config's pipeline into plugin classes; unknown names are config errors."""
        classes: dict[str, type[Plugin[Any]]] = {}
        errors: list[str] = []
        for i, name in enumerate(robot.pipeline):
            try:
                classes[name] = load_plugin(name)
            except (UnknownPlugin, ImportError, TypeError) as exc:
                errors.append(f"pipeline[{i}]: {exc}")
        if errors:
            raise ConfigError(errors)
        return cls(robot, classes, **kwargs)

    def _process_pool(self) -> concurrent.futures.Executor:
        if self._processes is None:
            # spawn: never fork a process that holds the loop's and numba's threads. The
            # worker is our own child (no forkserver in between), so PR_SET_PDEATHSIG kills
            # it with us; it is created on the loop (main) thread, which lives as long as we
            # do (die_with_parent).
            self._processes = concurrent.futures.ProcessPoolExecutor(
                1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=die_with_parent,
                initargs=(os.getpid(),),
            )
        return self._processes

    # -- lifecycle -----------------------------------------------------------------------

    def request_stop(self, reason: str, exit_code: int = EX_OK) -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
            self.exit_code = exit_code
            self._stop.set()

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        task = asyncio.create_task(coro, name=name)
        self._background.add(task)
        task.add_done_callback(self._background.discard)
        return task

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop, f"signal {sig.name}")
        try:
            self.robot.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.log.warning(
                "state directory unavailable", path=str(self.robot.state_dir), error=str(exc)
            )
        self.log.info(
            "starting",
            pipeline=[s.name for s in self.supervised],
            critical=[s.name for s in self.supervised if s.critical],
        )
        self._spawn(self._ready_watch(), "daemon:ready")
        self._spawn(self._health_watch(), "daemon:health")
        for sup in self.supervised:
            sup.task = asyncio.create_task(self._supervise(sup), name=f"plugin:{sup.name}")
        try:
            await self._stop.wait()
        finally:
            self.log.info("stopping", reason=self.stop_reason)
            self.notifier.notify("STOPPING=1", f"STATUS=stopping: {self.stop_reason}")
            await self._shutdown()
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(sig)
        self.log.info("stopped", exit_code=self.exit_code, not_stopped=self.not_stopped or None)
        self.notifier.close()
        return self.exit_code

    async def _supervise(self, sup: Supervised) -> None:
        attempt = 0
        log = self.log.bind(plugin=sup.name)
        while True:
            sup.state = "running"
            sup.ctx.set_health(True)
            started = time.monotonic()
            try:
                await sup.plugin.run(sup.ctx)
            except asyncio.CancelledError:
                sup.state = "stopped"
                raise
            except Exception as exc:
                sup.last_error = f"{type(exc).__name__}: {exc}"
                log.error("plugin crashed", error=sup.last_error, exc_info=True)
                failure = sup.last_error
            else:
                if not sup.critical:
                    sup.state = "done"
                    log.info("plugin finished")
                    return
                failure = "a critical plugin returned"
            if sup.critical:
                sup.state = "failed"
                await self._critical_failure(sup.name, failure)
                return
            if time.monotonic() - started >= self.timings.healthy_after_s:
                attempt = 0
            delay = backoff_s(attempt, self.timings.backoff_initial_s, self.timings.backoff_max_s)
            delay *= random.uniform(0.8, 1.2)
            attempt += 1
            sup.state = "backoff"
            sup.ctx.set_health(False, f"restarting after: {sup.last_error}")
            log.warning("restarting plugin", in_s=round(delay, 2), attempt=attempt)
            await asyncio.sleep(delay)
            sup.restarts += 1

    async def _critical_failure(self, name: str, why: str) -> None:
        self.log.critical("critical plugin failed: stopping the base", plugin=name, error=why)
        self.command_stop()
        loop = asyncio.get_running_loop()
        for sup in self.supervised:
            try:
                async with asyncio.timeout(self.timings.emergency_timeout_s):
                    await loop.run_in_executor(self._threads, sup.plugin.emergency_stop)
            except TimeoutError:
                self.log.error("emergency stop timed out", plugin=sup.name)
            except Exception:
                self.log.exception("emergency stop failed", plugin=sup.name)
        self.request_stop(f"critical plugin {name} failed: {why}", EX_SOFTWARE)

    def command_stop(self) -> None:
        """Put a stop on the velocity paths, for whichever driver still listens."""
        now = time.monotonic()
        self.bus.publish(CMD_VEL, VelocityCommand.stop(now, VelocitySource.SAFETY))
        self.bus.publish(BASE_CMD, VelocityCommand.stop(now, VelocitySource.SAFETY))

    async def _shutdown(self) -> None:
        stages = sorted({s.stage for s in self.supervised})
        self.command_stop()  # at once: the base must not keep driving while we wind down
        for stage in stages:
            if stage == stages[-1]:
                # Whatever the stopped controllers sent last, the drivers' last command is a
                # stop; one loop turn lets them take it before they are cancelled.
                self.command_stop()
                await asyncio.sleep(0)
            tasks = {
                s.task: s.name
                for s in self.supervised
                if s.stage == stage and s.task is not None and not s.task.done()
            }
            await self._cancel(tasks, f"stage {stage}")
        await self._cancel({t: t.get_name() for t in self._background if not t.done()}, "daemon")
        await self._stop_executors()

    async def _cancel(self, tasks: Mapping[asyncio.Task[Any], str], label: str) -> None:
        if not tasks:
            return
        for task in tasks:
            task.cancel()
        done, pending = await asyncio.wait(tasks, timeout=self.timings.stage_timeout_s)
        for task in done:
            if not task.cancelled() and task.exception() is not None:
                self.log.error(
                    "task failed while stopping", task=tasks[task], error=repr(task.exception())
                )
        if pending:
            names = sorted(tasks[t] for t in pending)
            self.not_stopped.extend(names)
            self.log.error("tasks did not stop in time", stage=label, tasks=names)

    async def _stop_executors(self) -> None:
        pools: list[concurrent.futures.Executor] = [self._threads]
        if self._processes is not None:
            pools.append(self._processes)
        for pool in pools:
            if not await self._stop_pool(pool):
                self.not_stopped.append(type(pool).__name__)
                self.log.error("executor did not stop in time", executor=type(pool).__name__)

    async def _stop_pool(self, pool: concurrent.futures.Executor) -> bool:
        """Shut a pool down within the stage timeout; a process pool's workers still busy
        after ``pool_grace_s`` are killed (threads cannot be: a running kernel finishes)."""
        loop = asyncio.get_running_loop()
        workers = (
            list(pool._processes.values())
            if isinstance(pool, concurrent.futures.ProcessPoolExecutor)
            else []
        )
        shutdown = functools.partial(pool.shutdown, wait=True, cancel_futures=True)
        waiter = asyncio.ensure_future(loop.run_in_executor(None, shutdown))
        if workers:
            done, _ = await asyncio.wait({waiter}, timeout=self.timings.pool_grace_s)
            if not done:
                self.log.info("killing busy pool workers", workers=[w.pid for w in workers])
                for worker in workers:
                    worker.kill()
        try:
            async with asyncio.timeout(self.timings.stage_timeout_s):
                await waiter
        except TimeoutError:
            return False
        return True

    # -- health --------------------------------------------------------------------------

    def health(self, now: float | None = None) -> Health:
        """What the watchdog and STATUS= say now (see :class:`Health`).

        A heartbeat plugin's loop is silent when its last ``ctx.beat()`` is older than its
        ``heartbeat_s``, whatever its state (running, in backoff, finished). Before its
        first beat it is due only once the daemon is READY: a robot waiting for its devices
        or compiling its kernels is not frozen.
        """
        now = time.monotonic() if now is None else now
        silent: list[str] = []
        degraded: list[str] = []
        for sup in self.supervised:
            limit = type(sup.plugin).heartbeat_s
            beat = sup.ctx.last_beat
            due = beat if beat is not None else self.ready_at
            if limit is not None and due is not None and now - due > limit:
                silent.append(f"{sup.name}: loop silent for over {limit:g} s")
            if sup.state == "backoff":
                degraded.append(f"{sup.name} restarting ({sup.last_error})")
            elif sup.state == "running" and not sup.ctx.healthy:
                degraded.append(f"{sup.name}: {sup.ctx.health_reason}")
        if silent:
            return Health(False, "unsafe: " + "; ".join(silent + degraded))
        if degraded:
            return Health(True, "degraded: " + "; ".join(degraded))
        return Health(True, "running" if self.ready_at is not None else "starting")

    async def _ready_watch(self) -> None:
        expected = {d for s in self.supervised for d in type(s.plugin).devices}
        up: set[str] = set()
        with self.bus.subscribe(
            DEVICE, "queue", 64, name="daemon:ready", replay_latest=True
        ) as sub:
            while expected - up:
                status = await sub.get()
                if status.up:
                    up.add(status.device)
                else:
                    up.discard(status.device)
                    self.notifier.notify(f"STATUS=waiting for {status.device}: {status.detail}")
        self.log.info("devices up", devices=sorted(expected))
        self.ready_at = time.monotonic()
        self.notifier.notify("READY=1", "STATUS=running")

    async def _health_watch(self) -> None:
        """Feed systemd's watchdog while motion is safe; tell STATUS= whenever health changes.

        A frozen process (SIGSTOP, a blocked loop) sends nothing, so systemd kills it
        within WatchdogSec= and runs ``robotd base stop`` (deploy/robotd.service)."""
        interval = watchdog_interval()
        if interval is None and not self.notifier.enabled:
            return
        throttle = Throttle(60.0)
        reported = ""
        while True:
            health = self.health()
            fields = ["WATCHDOG=1"] if interval is not None and health.motion_safe else []
            if health.status != reported:
                fields.append(f"STATUS={health.status}")
            if fields:
                self.notifier.notify(*fields)
            if health.status != reported:
                held = throttle.allow(health.status)
                if held is not None and health.status != "starting":
                    log = self.log.info if health.status == "running" else self.log.warning
                    log("health", status=health.status, suppressed=held or None)
                reported = health.status
            await asyncio.sleep(interval or self.timings.status_period_s)


async def run_daemon(robot: RobotConfig) -> int:
    daemon = Daemon.from_config(robot)
    return await daemon.run()
