"""``robotd sim``: the simulated multi-robot mission, the project's main job.

This process owns the world (:class:`~robotd.sim.world.World`) and, for each robot, a pair
of pty-backed device emulators speaking the RPLidar and Kobuki bytes. Each robot's daemon
is a separate ``robotd --config <generated>`` process that opens the ptys' symlinks as it
would ``/dev/rplidar`` and ``/dev/kobuki``, talks to its peers over loopback TCP with a
fleet key, and records its topics to MCAP. The simulator runs what ships: each robot's
config is the shipped ``configs/<robot>.yaml`` (or ``--config-template``) with only its
name, ports, hosts, key, paths and the recorder replaced.

It plays systemd's part too (:mod:`robotd.sim.supervisor`): each daemon runs as
``deploy/robotd.service`` would run it, watchdog, ``robotd base stop`` after every death
and restart included, and ``--faults FILE.yaml`` injects faults on a schedule
(:mod:`robotd.sim.faults`). It plays the operator: once a daemon first says READY, it clicks
the scene centre through ``robotd ctl`` with the world's click error, once; a restarted
daemon carries on from its state directory.

With ``--station`` a ``robotd station`` joins too, with its own operator key that every
robot's ``net.operators`` names; its ``ws://`` address is printed for Foxglove.

The run lasts until every robot has completed its mission (a timeout, or a robot that gave
up, is a failure: exit status 1), or for ``--duration`` seconds; then the daemons get
SIGTERM, and :mod:`robotd.sim.report` scores the recordings against the world's ground truth.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robotd.config import parse_config
from robotd.sim.fleet_files import (
    default_duration,
    free_tcp_ports,
    load_template,
    template_paths,
    write_fleet_files,
)
from robotd.sim.supervisor import EventLog, leftover_processes
from robotd.sim.units import (
    READY_TIMEOUT_S,
    RobotRun,
    ctl_call,
    first_ready,
    fleet_runs,
    start_station,
    start_units,
    stop_station,
    stop_units,
)

TIMEOUT_FACTOR = 2.0
"""A mission not completed within this many times its nominal duration has failed."""


FAULT_RECOVERY_S = 10.0
"""After a fault schedule that outlasts the missions: how long its last robots get to come
back before the run ends (a restart takes about 7 s here)."""


class Progress:
    """Live per-robot lines: θ on the circle, SLAM updates, merge status."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._drawn = 0
        self._last_plain = 0.0

    def line(self, text: str) -> None:
        self._clear()
        print(text, file=self.stream, flush=True)

    def _clear(self) -> None:
        if self.tty and self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def robots(self, elapsed: float, duration: float, robots: list[RobotRun]) -> None:
        rows = [f"[{elapsed:6.1f}/{duration:.0f} s]"]
        for r in robots:
            rows.append("  " + describe_status(r))
        if self.tty:
            self._clear()
            self.stream.write("\n".join(rows) + "\n")
            self.stream.flush()
            self._drawn = len(rows)
        elif time.monotonic() - self._last_plain >= 10.0:
            self._last_plain = time.monotonic()
            print("\n".join(rows), file=self.stream, flush=True)


def describe_status(run: RobotRun) -> str:
    st = run.status
    unit = run.unit
    if unit is not None and unit.failed:
        return f"{run.name:<9} lost: {unit.failed}"
    if unit is not None and not unit.ready.is_set():
        return f"{run.name:<9} {'starting' if unit.starts <= 1 else f'restarting ({unit.starts})'}"
    if not st:
        return f"{run.name:<9} ready"
    nav = st.get("nav") or {}
    slam = st.get("slam") or {}
    merge = st.get("merge") or {}
    theta = nav.get("theta_deg")
    d = nav.get("d")
    where = (
        f"θ {theta:+7.1f}°  d {d:4.2f} m"
        if isinstance(theta, (int, float)) and isinstance(d, (int, float))
        else "θ    --      d  --    "
    )
    merged = merge.get("current")
    merge_text = (
        "merged " + " ".join(f"{k} {v:+.1f}°" for k, v in sorted(merged.items()))
        if merged
        else f"no merge yet ({merge.get('hypotheses', 0)} tried)"
    )
    return (
        f"{run.name:<9} {where}  {nav.get('state', '?'):<8} "
        f"slam {slam.get('updates', 0):>4} updates  {merge_text}"
    )


@dataclass
class MissionSpec:
    world: str
    robots: int
    duration_s: float | None
    """A fixed window: run this long and do not judge the mission."""
    out: Path
    seed: int
    click_sigma_m: float
    record: bool = True
    station: bool = False
    timeout_s: float | None = None
    """Without ``duration_s``: the mission has failed if not completed within this long
    (default: TIMEOUT_FACTOR × its nominal duration)."""
    template: Path | None = None
    faults: Path | None = None


@dataclass
class Outcome:
    """How a run ended: ``ok`` unless a mission was not completed or a daemon was lost."""

    ok: bool = True
    why: str = ""

    def fail(self, why: str) -> None:
        if self.ok:
            self.ok, self.why = False, why


async def run_mission(spec: MissionSpec, progress: Progress) -> dict[str, Any]:
    """Run one scene with N robots; returns the report (also written to spec.out), whose
    ``supervision.outcome`` says whether the mission succeeded."""
    from robotd.sim.emulators import start_emulators
    from robotd.sim.faults import (
        FaultRunner,
        FaultTargets,
        PeerLinks,
        load_faults,
    )
    from robotd.sim.report import own_cpu_s, write_report
    from robotd.sim.scene import load_scene, robot_names
    from robotd.sim.world import World, WorldParams

    spec.out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(spec.world)
    names = robot_names(spec.robots)
    # Everything is checked before anything starts: the configs and the fault schedule.
    templates = {n: load_template(p) for n, p in template_paths(names, spec.template).items()}
    faults = [] if spec.faults is None else load_faults(spec.faults, names)
    speeds = [
        parse_config(copy.deepcopy(t), environ={}).nav.controller.speed for t in templates.values()
    ]
    nominal = default_duration(scene.circle_radius_m, min(speeds))
    if spec.duration_s is None:
        nominal = max(nominal, max((f.end for f in faults), default=0.0))
    timeout = spec.timeout_s or TIMEOUT_FACTOR * nominal
    params = WorldParams(click_sigma_m=spec.click_sigma_m)
    t0 = time.monotonic()
    world = World(
        scene,
        spec.robots,
        names=names,
        params=params,
        seed=spec.seed,
        t0=t0,
        truth_path=spec.out / "truth.jsonl",
    )
    progress.line(f"robotd sim: scene {scene.name!r}, {spec.robots} robots, out {spec.out}")
    # Compile the world's kernels before any clock matters.
    await asyncio.to_thread(world.compile_kernels)
    ports = free_tcp_ports(spec.robots)
    runs = fleet_runs(spec.out, names, ports)
    links = (
        PeerLinks({r.name: r.port for r in runs})
        if any(f.kind == "peers_cut" for f in faults)
        else None
    )
    if links is not None:
        await links.start()
    write_fleet_files(
        spec.out,
        runs,
        templates,
        record=spec.record,
        station=spec.station,
        dial=None if links is None else (lambda run, peer: links.port(run.name, peer.name)),
    )
    emulators = await start_emulators(world, [r.directory for r in runs])
    events = EventLog(spec.out / "events.jsonl")
    stop_requested = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop_requested.set)
    started = time.monotonic()
    cpu_at_start = own_cpu_s()
    outcome = Outcome()
    unit_tasks = start_units(runs, events)
    fault_task: asyncio.Task[None] | None = None
    moving_since = time.monotonic()
    station: asyncio.subprocess.Process | None = None
    try:
        if spec.station:
            station, station_url = await start_station(spec.out)
            progress.line(
                f"station: {station_url} (Foxglove: open connection; a layout: robotd station "
                f"layout --config {spec.out / 'station.yaml'})"
            )
        await wait_ready_and_click(runs, world, progress, stop_requested)
        moving_since = time.monotonic()
        if faults:
            targets = FaultTargets(
                names=names,
                units={r.name: r.unit for r in runs if r.unit is not None},
                devices=emulators,
                links=links,
                seed=spec.seed,
            )
            runner = FaultRunner(faults, targets, events)
            fault_task = asyncio.create_task(runner.run(moving_since), name="faults")
            progress.line(f"{len(faults)} faults scheduled from {spec.faults}")
        await monitor(
            runs, spec.duration_s, timeout, moving_since, progress, stop_requested, outcome,
            fault_task,
        )  # fmt: skip
        motion_s = time.monotonic() - moving_since
    except RuntimeError as exc:
        outcome.fail(str(exc))
        motion_s = time.monotonic() - moving_since
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        if fault_task is not None:
            fault_task.cancel()
            await asyncio.gather(fault_task, return_exceptions=True)
        if station is not None:
            await stop_station(station, progress.line)
        await stop_units(runs, unit_tasks, progress.line)
        left = leftover_processes(str(spec.out))
        events.write("*", "leftover_processes", pids=left)
        for pid in left:  # a bug to report; still, nothing of the run may stay
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for run in runs:
            events.write(run.name, "mission", mission=run.mission, exit_code=run.exit_code)
        events.write("*", "outcome", outcome={"ok": outcome.ok, "why": outcome.why})
        events.close()
        elapsed = time.monotonic() - started
        for run in runs:
            run.devices = {
                "lidar_hz": emulators.lidars[run.index].revolutions_sent / elapsed,
                "base_hz": emulators.bases[run.index].packets_sent / elapsed,
            }
        await emulators.stop()
        if links is not None:
            await links.close()
        world.close()
    wall_s = time.monotonic() - started
    world_cpu_s = own_cpu_s() - cpu_at_start
    if not outcome.ok:
        progress.line(f"robotd sim: mission failed: {outcome.why}")
    progress.line("scoring the run against ground truth...")
    return await asyncio.to_thread(
        write_report, spec.out, world, runs, wall_s, moving_since, motion_s, world_cpu_s
    )


async def wait_ready_and_click(
    runs: list[RobotRun], world: Any, progress: Progress, stop: asyncio.Event
) -> None:
    """Wait for the first READY=1 of every daemon, then give each its clicked centre, once
    (a daemon restarted later finds it in its state directory)."""

    async def one(run: RobotRun) -> None:
        await first_ready(run)
        x, y = world.center_in_map(run.index)
        for _ in range(50):
            with contextlib.suppress(OSError):
                reply = await ctl_call(run.ctl_socket, {"cmd": "center", "x": x, "y": y})
                if reply.get("ok"):
                    run.center_sent_at = time.monotonic()
                    return
            await asyncio.sleep(0.1)
        raise RuntimeError(f"{run.name}: the control socket never took the centre")

    waiters = [asyncio.create_task(one(r), name=f"ready:{r.name}") for r in runs]
    stopper = asyncio.create_task(stop.wait(), name="ready:stop")
    reported: list[str] = []
    try:
        async with asyncio.timeout(READY_TIMEOUT_S):
            while not all(w.done() for w in waiters):
                done, _ = await asyncio.wait(
                    [*waiters, stopper], timeout=1.0, return_when=asyncio.FIRST_COMPLETED
                )
                if stopper in done:
                    raise KeyboardInterrupt
                for w in done:
                    if w is not stopper:
                        w.result()
                waiting = [r.name for r in runs if r.unit is not None and r.unit.ready_count == 0]
                if waiting and waiting != reported:
                    progress.line("waiting for READY: " + ", ".join(waiting))
                reported = waiting
    except TimeoutError:
        raise RuntimeError(
            "daemons not READY after "
            f"{READY_TIMEOUT_S:.0f} s: "
            + ", ".join(r.name for r in runs if r.unit is not None and r.unit.ready_count == 0)
        ) from None
    finally:
        stopper.cancel()
        for w in waiters:
            w.cancel()
    progress.line("all robots READY; centre clicked; circling")


async def monitor(
    runs: list[RobotRun],
    duration: float | None,
    mission_timeout: float,
    since: float,
    progress: Progress,
    stop: asyncio.Event,
    outcome: Outcome,
    faults: asyncio.Task[None] | None = None,
) -> None:
    """Poll every daemon's status once a second until the run is over: the window has
    passed, every robot has completed (or given up on) its mission, the timeout, a daemon
    that is not restarted, or Ctrl-C. A fault schedule that outlasts the missions is played
    to its end (every fault injected and scored), then FAULT_RECOVERY_S more."""
    limit = duration if duration is not None else mission_timeout
    missions_over_at: float | None = None
    faults_done_at: float | None = None
    while not stop.is_set():
        elapsed = time.monotonic() - since
        if elapsed >= limit:
            if duration is None:
                outcome.fail(f"timeout after {mission_timeout:.0f} s: {unfinished(runs)}")
            break
        for run in runs:
            unit = run.unit
            if unit is None or not unit.alive:
                continue
            with contextlib.suppress(OSError, ValueError, TimeoutError):
                async with asyncio.timeout(1.0):
                    reply = await ctl_call(run.ctl_socket, {"cmd": "status"})
                if reply.get("ok"):
                    run.status = reply
            run.sample_usage()
        lost = [f"{r.name}: {r.unit.failed}" for r in runs if r.unit is not None and r.unit.failed]
        if lost:
            outcome.fail("daemon not restarted: " + "; ".join(lost))
            break
        progress.robots(elapsed, limit, runs)
        missions = [r.mission for r in runs]
        over = duration is None and all(
            m and (m.get("completed") or m.get("gave_up")) for m in missions
        )
        now = time.monotonic()
        if faults is not None and faults.done() and faults_done_at is None:
            faults_done_at = now
        if over and missions_over_at is None:
            missions_over_at = now
            if faults is not None and faults_done_at is None:
                progress.line("every mission is over; the fault schedule goes on to its end")
        over = over and run_over(now, missions_over_at, faults is not None, faults_done_at)
        if over:
            gave_up = [
                f"{r.name} ({r.mission.get('gave_up')})"
                for r in runs
                if r.mission and not r.mission.get("completed")
            ]
            if gave_up:
                outcome.fail("gave up: " + ", ".join(gave_up))
            else:
                progress.line("every robot completed its mission")
            break
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await stop.wait()
    if stop.is_set():
        outcome.fail("interrupted")


def run_over(
    now: float, missions_over_at: float | None, faults_scheduled: bool, faults_done_at: float | None
) -> bool:
    """Whether a mission run (no ``--duration``) is over: every mission has been over since
    ``missions_over_at`` and, with a fault schedule, its last fault has ended; if that was
    after the missions, FAULT_RECOVERY_S ago (the robots it hit come back and are scored)."""
    if missions_over_at is None:
        return False
    if not faults_scheduled:
        return True
    if faults_done_at is None:
        return False
    return faults_done_at <= missions_over_at or now - faults_done_at >= FAULT_RECOVERY_S


def unfinished(runs: Sequence[RobotRun]) -> str:
    parts = []
    for run in runs:
        m = run.mission or {}
        if not m.get("completed"):
            parts.append(
                f"{run.name} {m.get('goals_reached', '?')}/{m.get('goals_total', '?')} goals"
            )
    return ", ".join(parts) or "none"
