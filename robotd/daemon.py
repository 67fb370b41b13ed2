"""The daemon: builds the pipeline from the config, supervises plugins, handles signals.

* A crashed plugin is logged with its traceback and restarted with exponential backoff
  (the count resets once it has run for ``healthy_after_s``).
* A critical plugin (``RobotConfig.critical``: the safety layer, the base driver) that fails
  makes the daemon command the base to stop and exit with EX_SOFTWARE, so that systemd
  restarts the whole daemon rather than running a robot without its safety.
* SIGTERM/SIGINT stop the pipeline in stages (controllers first, then drivers, then the
  executors), each with a timeout; tasks that would not stop are named in the log.
* sd_notify: READY=1 once every device reported up, WATCHDOG=1 only while healthy.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import multiprocessing
import random
import signal
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from robotd.bus import Bus
from robotd.config import ConfigError, RobotConfig
from robotd.messages import BASE_CMD, CMD_VEL, DEVICE, VelocityCommand, VelocitySource
from robotd.plugins import Plugin, PluginContext, UnknownPlugin, get_logger, load_plugin
from robotd.systemd import Notifier, watchdog_interval

EX_OK = 0
EX_SOFTWARE = 70


@dataclass
class Supervised:
    """One plugin under supervision."""

    name: str
    plugin: Plugin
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


@dataclass
class Daemon:
    robot: RobotConfig
    plugin_classes: Mapping[str, type[Plugin]]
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
        classes: dict[str, type[Plugin]] = {}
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
            # forkserver: never fork a process that holds the loop's and numba's threads.
            context = multiprocessing.get_context("forkserver")
            self._processes = concurrent.futures.ProcessPoolExecutor(1, mp_context=context)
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
        self._spawn(self._watchdog(), "daemon:watchdog")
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
            delay = min(self.timings.backoff_max_s, self.timings.backoff_initial_s * 2**attempt)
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
        loop = asyncio.get_running_loop()
        pools: list[concurrent.futures.Executor] = [self._threads]
        if self._processes is not None:
            pools.append(self._processes)
        for pool in pools:
            shutdown = functools.partial(pool.shutdown, wait=True, cancel_futures=True)
            waiter = loop.run_in_executor(None, shutdown)
            try:
                async with asyncio.timeout(self.timings.stage_timeout_s):
                    await waiter
            except TimeoutError:
                self.not_stopped.append(type(pool).__name__)
                self.log.error("executor did not stop in time", executor=type(pool).__name__)

    # -- health --------------------------------------------------------------------------

    def healthy(self, now: float | None = None) -> tuple[bool, str]:
        now = time.monotonic() if now is None else now
        for sup in self.supervised:
            if sup.state == "backoff":
                return False, f"{sup.name} restarting ({sup.last_error})"
            if sup.state == "running" and not sup.ctx.healthy:
                return False, f"{sup.name}: {sup.ctx.health_reason}"
            limit = type(sup.plugin).heartbeat_s
            if limit is not None and sup.state == "running":
                beat = sup.ctx.last_beat
                since = now - (sup.ctx.started if beat is None else beat)
                if since > limit:
                    return False, f"{sup.name}: loop silent for {since:.1f} s"
        return True, "running"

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
        self.notifier.notify(
            "READY=1", f"STATUS=running: {', '.join(s.name for s in self.supervised)}"
        )

    async def _watchdog(self) -> None:
        interval = watchdog_interval()
        if interval is None:
            return
        reported = ""
        while True:
            ok, why = self.healthy()
            if ok:
                self.notifier.notify("WATCHDOG=1")
            if why != reported:
                self.notifier.notify(f"STATUS={why}")
                (self.log.info if ok else self.log.warning)("health", status=why)
                reported = why
            await asyncio.sleep(interval)


async def run_daemon(robot: RobotConfig) -> int:
    daemon = Daemon.from_config(robot)
    return await daemon.run()
