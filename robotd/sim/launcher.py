"""``robotd sim``: the simulated multi-robot mission, the project's main job.

This process owns the world (:class:`~robotd.sim.world.World`) and, for each robot, a pair
of pty-backed device emulators speaking the RPLidar and Kobuki bytes. Each robot's daemon
is a separate ``robotd --config <generated>`` process that opens the ptys' symlinks as it
would ``/dev/rplidar`` and ``/dev/kobuki``, talks to its peers over loopback TCP with a
fleet key, and records its topics to MCAP. The launcher plays the operator: once a daemon
says READY (sd_notify, over a socket of ours), it clicks the scene centre through
``robotd ctl`` with the world's click error; each robot's planner then drives one circle.

With ``--station`` a ``robotd station`` joins too, with its own operator key that every
robot's ``net.operators`` names; its ``ws://`` address is printed for Foxglove.

At the end (duration, all circles done, or Ctrl-C) the daemons get SIGTERM, and
:mod:`robotd.sim.report` scores the recordings against the world's ground truth.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import secrets
import shutil
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robotd.config import DEFAULT_PIPELINE, RecordConfig
from robotd.sim.report import read_proc_usage

DEFAULT_WORLD = "chair_and_box"
CIRCLE_STEPS = 8
READY_TIMEOUT_S = 120.0
"""First start compiles numba kernels; allow for it on a loaded 2-core machine."""
STOP_TIMEOUT_S = 20.0
OPERATOR = "operator"
"""The station's name in the robots' ``net.operators`` (``--station``)."""


@dataclass
class RobotRun:
    """One simulated robot: its files, its emulators and its daemon process."""

    index: int
    name: str
    directory: Path
    port: int
    notify: socket.socket
    config_path: Path = field(init=False)
    log_path: Path = field(init=False)
    process: asyncio.subprocess.Process | None = None
    ready_at: float | None = None
    center_sent_at: float | None = None
    status: dict[str, Any] = field(default_factory=dict)
    devices: dict[str, float] = field(default_factory=dict)
    """What the emulators delivered: lidar revolutions and base packets per second."""
    cpu_s: float = 0.0
    peak_rss_mb: float = 0.0
    exit_code: int | None = None

    def __post_init__(self) -> None:
        self.config_path = self.directory / "robotd.yaml"
        self.log_path = self.directory / "daemon.log"

    @property
    def state_dir(self) -> Path:
        return self.directory / "state"

    @property
    def ctl_socket(self) -> Path:
        return self.state_dir / "robotd.sock"


def free_tcp_ports(n: int) -> list[int]:
    """Loopback ports free right now (bound once, released, then handed to the daemons)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def robot_config(
    run: RobotRun, fleet: list[RobotRun], key_file: Path, record: bool
) -> dict[str, Any]:
    """The YAML a simulated robot runs with: a real config, only ports and paths differ."""
    pipeline = [*DEFAULT_PIPELINE, "record"] if record else list(DEFAULT_PIPELINE)
    return {
        "name": run.name,
        "state_dir": str(run.state_dir),
        "pipeline": pipeline,
        "devices": {
            "lidar": {"port": str(run.directory / "rplidar"), "model": "A1"},
            "base": {"port": str(run.directory / "kobuki")},
        },
        "slam": {
            "particles": 30,
            "maxUrange": 5.5,
            "maxRange": 12.0,
            "linearUpdate": 0.15,
            "angularUpdate": 0.15,
            "map_update_interval": 2.0,
            "xmin": -6.0,
            "ymin": -6.0,
            "xmax": 6.0,
            "ymax": 6.0,
        },
        "nav": {"circle_steps": CIRCLE_STEPS},
        "record": {"topics": [*RecordConfig().topics, "plan"]},  # the report's mission state
        "net": {
            "listen_host": "127.0.0.1",
            "listen_port": run.port,
            "key_file": str(key_file),
            "peers": [
                {"name": p.name, "host": "127.0.0.1", "port": p.port} for p in fleet if p is not run
            ],
        },
        "log": {"level": "info", "format": "json"},
    }


def admit_station(cfg: dict[str, Any], key_file: Path, port: int) -> None:
    """Let the ``--station`` operator in: its key in ``net.operators``, a loopback port."""
    cfg["net"]["operators"] = [{"name": OPERATOR, "key_file": str(key_file)}]
    cfg["net"]["operator"] = {"listen_host": "127.0.0.1", "listen_port": port}


def station_config(runs: list[RobotRun], operator_ports: list[int]) -> dict[str, Any]:
    """``station.yaml`` for ``--station``: every robot's operator port, Foxglove on a free
    loopback port."""
    return {
        "name": OPERATOR,
        "key_file": "operator.key",
        "robots": [
            {"name": r.name, "host": "127.0.0.1", "port": port}
            for r, port in zip(runs, operator_ports, strict=True)
        ],
        "foxglove": {"host": "127.0.0.1", "port": 0},
        "log": {"level": "info", "format": "json"},
    }


async def start_station(out: Path) -> tuple[asyncio.subprocess.Process, str]:
    """``robotd station`` on ``out/station.yaml`` and the ``ws://`` address it printed."""
    log = (out / "station.log").open("wb")
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "robotd",
            "station",
            "--config",
            str(out / "station.yaml"),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=log,
            start_new_session=True,
        )
    finally:
        log.close()
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(READY_TIMEOUT_S):
            line = (await proc.stdout.readline()).decode().strip()
    except TimeoutError:
        line = ""
    if not line.startswith("ws://"):
        proc.kill()
        await proc.wait()
        raise RuntimeError(f"the station did not start; see {out / 'station.log'}")
    return proc, line


async def stop_station(proc: asyncio.subprocess.Process, progress: Progress) -> None:
    if proc.returncode is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    try:
        async with asyncio.timeout(STOP_TIMEOUT_S):
            await proc.wait()
    except TimeoutError:
        progress.line(f"the station did not stop within {STOP_TIMEOUT_S:.0f} s: killing it")
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


def write_fleet_key(path: Path) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")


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
    if run.exit_code is not None:
        return f"{run.name:<9} exited with {run.exit_code}"
    if not st:
        return f"{run.name:<9} {'starting' if run.ready_at is None else 'ready'}"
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


async def ctl_call(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    """One JSON-lines request to a daemon's control socket."""
    reader, writer = await asyncio.open_unix_connection(str(path))
    try:
        writer.write(json.dumps(request).encode() + b"\n")
        await writer.drain()
        line = await reader.readline()
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
    reply = json.loads(line) if line else {"ok": False, "error": "no reply"}
    return reply if isinstance(reply, dict) else {"ok": False, "error": "garbled reply"}


@dataclass
class MissionSpec:
    world: str
    robots: int
    duration_s: float | None
    out: Path
    seed: int
    click_sigma_m: float
    record: bool = True
    station: bool = False


def default_duration(circle_radius_m: float, speed: float) -> float:
    """Time for one full circle at the controller's speed, plus turns and a margin."""
    return 2.0 * math.pi * circle_radius_m / speed * 1.25 + 30.0


async def run_mission(spec: MissionSpec, progress: Progress) -> dict[str, Any]:
    """Run one scene with N robots; returns the report (also written to spec.out)."""
    from robotd.config import ControllerConfig
    from robotd.sim.emulators import start_emulators
    from robotd.sim.report import own_cpu_s, write_report
    from robotd.sim.scene import load_scene
    from robotd.sim.world import World, WorldParams

    spec.out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(spec.world)
    params = WorldParams(click_sigma_m=spec.click_sigma_m)
    t0 = time.monotonic()
    world = World(
        scene,
        spec.robots,
        params=params,
        seed=spec.seed,
        t0=t0,
        truth_path=spec.out / "truth.jsonl",
    )
    progress.line(f"robotd sim: scene {scene.name!r}, {spec.robots} robots, out {spec.out}")
    # Compile the world's kernels before any clock matters.
    await asyncio.to_thread(world.revolution, 0, t0)
    duration = spec.duration_s or default_duration(scene.circle_radius_m, ControllerConfig().speed)
    key_file = spec.out / "fleet.key"
    write_fleet_key(key_file)
    ports = free_tcp_ports(spec.robots)
    runs: list[RobotRun] = []
    for i, name in enumerate(world.names):
        directory = spec.out / name
        directory.mkdir(exist_ok=True)
        # A previous run in the same folder must not leak into this one's scoring.
        shutil.rmtree(directory / "state" / "recordings", ignore_errors=True)
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK)
        notify_path = directory / "notify.sock"
        notify_path.unlink(missing_ok=True)
        notify.bind(str(notify_path))
        runs.append(RobotRun(i, name, directory, ports[i], notify))
    import yaml

    operator_ports = free_tcp_ports(spec.robots) if spec.station else []
    if spec.station:
        write_fleet_key(spec.out / "operator.key")
        doc = yaml.safe_dump(station_config(runs, operator_ports), sort_keys=False)
        (spec.out / "station.yaml").write_text(doc)
    for run in runs:
        cfg = robot_config(run, runs, key_file, spec.record)
        if spec.station:
            admit_station(cfg, spec.out / "operator.key", operator_ports[run.index])
        run.config_path.write_text(yaml.safe_dump(cfg, sort_keys=False))

    emulators = await start_emulators(world, [r.directory for r in runs])
    stop_requested = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop_requested.set)
    started = time.monotonic()
    cpu_at_start = own_cpu_s()
    station: asyncio.subprocess.Process | None = None
    try:
        for run in runs:
            await start_daemon(run)
        if spec.station:
            station, station_url = await start_station(spec.out)
            progress.line(
                f"station: {station_url} (Foxglove: open connection; a layout: robotd station "
                f"layout --config {spec.out / 'station.yaml'})"
            )
        await wait_ready_and_click(runs, world, progress, stop_requested)
        moving_since = time.monotonic()
        await monitor(runs, duration, moving_since, progress, stop_requested)
        motion_s = time.monotonic() - moving_since
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        if station is not None:
            await stop_station(station, progress)
        await stop_daemons(runs, progress)
        elapsed = time.monotonic() - started
        for run in runs:
            run.devices = {
                "lidar_hz": emulators.lidars[run.index].revolutions_sent / elapsed,
                "base_hz": emulators.bases[run.index].packets_sent / elapsed,
            }
        await emulators.stop()
        world.close()
        for run in runs:
            run.notify.close()
    wall_s = time.monotonic() - started
    world_cpu_s = own_cpu_s() - cpu_at_start
    progress.line("scoring the run against ground truth...")
    return await asyncio.to_thread(
        write_report, spec.out, world, runs, wall_s, moving_since, motion_s, world_cpu_s
    )


async def start_daemon(run: RobotRun) -> None:
    env = dict(os.environ)
    env["NOTIFY_SOCKET"] = str(run.directory / "notify.sock")
    env.pop("WATCHDOG_USEC", None)
    log = run.log_path.open("wb")
    try:
        run.process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "robotd",
            "--config",
            str(run.config_path),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            env=env,
            start_new_session=True,
        )
    finally:
        log.close()


async def wait_ready_and_click(
    runs: list[RobotRun], world: Any, progress: Progress, stop: asyncio.Event
) -> None:
    """Wait for READY=1 from every daemon, then give each its clicked centre."""
    loop = asyncio.get_running_loop()

    async def one(run: RobotRun) -> None:
        while run.ready_at is None:
            data = await loop.sock_recv(run.notify, 4096)
            if b"READY=1" in data.split(b"\n"):
                run.ready_at = time.monotonic()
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
                for run in runs:
                    if run.process is not None and run.process.returncode is not None:
                        raise RuntimeError(
                            f"{run.name} exited with {run.process.returncode} before READY; "
                            f"see {run.log_path}"
                        )
                waiting = [r.name for r in runs if r.ready_at is None]
                if waiting and waiting != reported:
                    progress.line("waiting for READY: " + ", ".join(waiting))
                reported = waiting
    except TimeoutError:
        raise RuntimeError(
            "daemons not READY after "
            f"{READY_TIMEOUT_S:.0f} s: " + ", ".join(r.name for r in runs if r.ready_at is None)
        ) from None
    finally:
        stopper.cancel()
        for w in waiters:
            w.cancel()
    progress.line("all robots READY; centre clicked; circling")


async def monitor(
    runs: list[RobotRun],
    duration: float,
    since: float,
    progress: Progress,
    stop: asyncio.Event,
) -> None:
    """Poll every daemon's status once a second until the end of the mission."""
    while not stop.is_set():
        elapsed = time.monotonic() - since
        if elapsed >= duration:
            break
        for run in runs:
            if run.process is not None and run.process.returncode is not None:
                run.exit_code = run.process.returncode
                continue
            with contextlib.suppress(OSError, ValueError, TimeoutError):
                async with asyncio.timeout(1.0):
                    reply = await ctl_call(run.ctl_socket, {"cmd": "status"})
                if reply.get("ok"):
                    run.status = reply
            if run.process is not None:
                usage = read_proc_usage(run.process.pid)
                if usage is not None:
                    run.cpu_s, run.peak_rss_mb = usage
        progress.robots(elapsed, duration, runs)
        if all(circle_done(r) for r in runs):
            progress.line("every robot completed its circle")
            break
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await stop.wait()


def circle_done(run: RobotRun) -> bool:
    planner = run.status.get("planner") or {}
    return bool(planner.get("done"))


async def stop_daemons(runs: list[RobotRun], progress: Progress) -> None:
    for run in runs:
        proc = run.process
        if proc is not None and proc.returncode is None:
            usage = read_proc_usage(proc.pid)
            if usage is not None:
                run.cpu_s, run.peak_rss_mb = usage
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
    for run in runs:
        proc = run.process
        if proc is None:
            continue
        try:
            async with asyncio.timeout(STOP_TIMEOUT_S):
                run.exit_code = await proc.wait()
        except TimeoutError:
            progress.line(f"{run.name} did not stop within {STOP_TIMEOUT_S:.0f} s: killing it")
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            run.exit_code = await proc.wait()


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--world",
        default=DEFAULT_WORLD,
        help=f"scene name in configs/worlds, or 'all' (default {DEFAULT_WORLD})",
    )
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="seconds of motion (default: one full circle plus a margin)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default runs/<time>-<world>)"
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--center-error",
        type=float,
        default=0.03,
        help="σ per axis of the operator's centre click, metres",
    )
    parser.add_argument("--no-record", action="store_true", help="do not record MCAP files")
    parser.add_argument(
        "--station",
        action="store_true",
        help="start a robotd station beside the fleet and print its ws:// address",
    )
    parser.add_argument(
        "--suite",
        nargs="?",
        const="smoke",
        metavar="NAME",
        help="run the scene library's cases (all, tune, holdout, smoke, a scene; NAME:K/N a "
        "part) into --out (default runs/suite-NAME), resuming; prints one table",
    )
    parser.add_argument("--rescore", type=Path, metavar="DIR", help="score a run folder again")


def main(args: argparse.Namespace) -> int:
    from robotd.sim.report import write_table
    from robotd.sim.scene import load_scene, scene_names

    if args.robots < 1:
        print("robotd sim: --robots must be at least 1", file=sys.stderr)
        return 2
    if args.rescore is not None or args.suite is not None:
        from robotd.sim import suite

        if args.rescore is not None:
            return suite.rescore(args.rescore, Progress())
        out = (args.out or Path("runs") / f"suite-{args.suite}").resolve()
        try:
            return suite.run_suite(args.suite, out, args.duration, args.center_error, Progress())
        except ValueError as exc:
            print(f"robotd sim: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 130
    stamp = time.strftime("%Y%m%d-%H%M%S")
    if args.world == "all":
        worlds = [n for n in scene_names() if load_scene(n).table_scene is not None]
    else:
        worlds = [args.world]
    # Absolute: the generated configs name files that each daemon resolves on its own.
    out = (args.out or Path("runs") / f"{stamp}-{args.world}").resolve()
    progress = Progress()
    reports = []
    try:
        for world in worlds:
            spec = MissionSpec(
                world=world,
                robots=args.robots,
                duration_s=args.duration,
                out=out / world if len(worlds) > 1 else out,
                seed=args.seed,
                click_sigma_m=args.center_error,
                record=not args.no_record,
                station=args.station,
            )
            reports.append(asyncio.run(run_mission(spec, progress)))
            progress.line(f"report: {spec.out / 'report.md'}")
    except KeyboardInterrupt:
        progress.line("interrupted")
        return 130
    except RuntimeError as exc:
        progress.line(f"robotd sim: {exc}")
        return 1
    if len(worlds) > 1:
        write_table(out, reports)
        progress.line(f"table: {out / 'table.md'}")
    return 0
