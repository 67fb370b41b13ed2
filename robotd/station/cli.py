"""``robotd station``: the operator's station, and its commands from a terminal.

    robotd station [--config station.yaml]                 serve Foxglove (prints ws://...)
    robotd station status                                  one table, every robot
    robotd station center ROBOT X Y                        the scene centre, ROBOT's map frame
    robotd station goal ROBOT D THETA_DEG [--speed V] [--direction -1|0|1]
    robotd station stop --all | ROBOT...                   every robot acknowledges
    robotd station save-maps DIR [ROBOT...]                map_server YAML + PGM with centres
    robotd station layout [--out FILE]                     the Foxglove/Lichtblick layout

The commands dial the robots themselves over the operator link (no station needs to be
running) and import neither numba nor the Foxglove server.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from robotd.config import EX_CONFIG, ConfigError
from robotd.net.wire.base import KeyFileError, load_key
from robotd.net.wire.operator_bodies import Ack
from robotd.station.config import StationConfig, load_station_config
from robotd.station.fleet import format_table, status_row
from robotd.station.link import LinkDown, RobotLink

EX_UNAVAILABLE = 69
T = TypeVar("T")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        default=os.environ.get("ROBOTD_STATION_CONFIG", "station.yaml"),
        help="station config YAML (default: $ROBOTD_STATION_CONFIG or ./station.yaml)",
    )
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds to wait per robot")
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("status", help="each robot's state, θ and d, SLAM, merge, link age, faults")
    center = sub.add_parser("center", help="set ROBOT's scene centre (its map frame, metres)")
    center.add_argument("robot")
    center.add_argument("x", type=float)
    center.add_argument("y", type=float)
    goal = sub.add_parser("goal", help="send ROBOT to distance D (m) at angle THETA_DEG")
    goal.add_argument("robot")
    goal.add_argument("d", type=float)
    goal.add_argument("theta_deg", type=float)
    goal.add_argument("--speed", type=float, help="|v| along the circle, m/s")
    goal.add_argument("--direction", type=int, choices=[-1, 0, 1], default=0)
    stop = sub.add_parser("stop", help="stop robots (each acknowledges)")
    stop.add_argument("robots", nargs="*")
    stop.add_argument("--all", action="store_true", help="every robot of the station")
    save = sub.add_parser("save-maps", help="each robot's map as map_server YAML + PGM")
    save.add_argument("dir", type=Path)
    save.add_argument("robots", nargs="*")
    lay = sub.add_parser("layout", help="write the Foxglove/Lichtblick layout for this fleet")
    lay.add_argument("--out", type=Path, help="file to write (default: stdout)")


def _load(args: argparse.Namespace) -> tuple[StationConfig, bytes]:
    cfg = load_station_config(args.config)
    try:
        key = load_key(cfg.resolve(cfg.key_file))
    except KeyFileError as exc:
        raise ConfigError([f"{args.config}: key_file: {exc}"]) from None
    return cfg, key


def main(args: argparse.Namespace) -> int:
    if args.command == "layout" and not Path(args.config).exists():
        print(f"robotd station layout: no config {args.config}", file=sys.stderr)
        return EX_CONFIG
    try:
        cfg, key = _load(args)
    except ConfigError as err:
        for line in err.lines:
            print(line, file=sys.stderr)
        return EX_CONFIG
    if args.command is None:
        return serve(cfg, key)
    if args.command == "layout":
        from robotd.station.layout import layout_json

        text = layout_json([r.name for r in cfg.robots])
        if args.out is None:
            sys.stdout.write(text)
        else:
            args.out.write_text(text)
            print(f"layout for {len(cfg.robots)} robots: {args.out}")
        return 0
    names = [r.name for r in cfg.robots]
    wanted = getattr(args, "robots", None) or ([args.robot] if hasattr(args, "robot") else names)
    unknown = [n for n in wanted if n not in names]
    if unknown:
        print(f"robotd station: no robot {', '.join(unknown)} in {args.config}", file=sys.stderr)
        return 2
    if args.command == "stop" and not (args.all or args.robots):
        print("robotd station stop: name robots or give --all", file=sys.stderr)
        return 2
    commands: dict[str, Callable[[StationConfig, bytes, argparse.Namespace, list[str]], Any]] = {
        "status": status,
        "center": center,
        "goal": goal,
        "stop": stop,
        "save-maps": save_maps,
    }
    result: int = asyncio.run(commands[args.command](cfg, key, args, wanted))
    return result


async def with_links(
    cfg: StationConfig,
    key: bytes,
    names: Sequence[str],
    job: Callable[[RobotLink], Awaitable[T]],
    maps: bool = False,
) -> dict[str, T | BaseException]:
    """Dial each robot, run ``job`` on its link (all at once), hang up; each robot's result
    or the exception it ended with."""
    links = [RobotLink(cfg, cfg.robot(n), key, maps=maps) for n in names]
    tasks = [asyncio.create_task(link.run(), name=f"station.link.{link.name}") for link in links]
    try:
        results = await asyncio.gather(*(job(link) for link in links), return_exceptions=True)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return {link.name: r for link, r in zip(links, results, strict=True)}


def _why(link: RobotLink, exc: BaseException) -> str:
    if isinstance(exc, TimeoutError):
        end = link.last_end
        if end == "refused":
            return "refused (does the robot's net.operators name us with this key?)"
        return f"unreachable ({end or 'no answer'})"
    return str(exc) or type(exc).__name__


async def status(cfg: StationConfig, key: bytes, args: argparse.Namespace, names: list[str]) -> int:
    links: dict[str, RobotLink] = {}

    async def one(link: RobotLink) -> None:
        links[link.name] = link
        async with asyncio.timeout(args.timeout):
            await link.wait_report()

    results = await with_links(cfg, key, names, one)
    now = time.monotonic()
    rows = []
    for name in names:
        link, result = links[name], results[name]
        state = "up" if result is None else f"down: {_why(link, result)}"
        rows.append(status_row(name, link.report, link.age(now), state, cfg.stale_s))
    print(format_table(rows))
    return 0 if all(r is None for r in results.values()) else EX_UNAVAILABLE


def _print_ack(name: str, link: RobotLink, result: Ack | BaseException, what: str) -> bool:
    if isinstance(result, Ack):
        if result.ok:
            print(f"{name}: {what} acknowledged")
            return True
        print(f"{name}: {what} refused: {result.error}")
        return False
    reason = "no link" if isinstance(result, LinkDown) else _why(link, result)
    print(f"{name}: {what} not delivered: {reason}")
    return False


async def _one_command(
    cfg: StationConfig,
    key: bytes,
    name: str,
    send: Callable[[RobotLink], Awaitable[Ack]],
    what: str,
    wait_s: float,
) -> int:
    holder: dict[str, RobotLink] = {}

    async def job(link: RobotLink) -> Ack:
        holder["link"] = link
        async with asyncio.timeout(wait_s):
            await link.ready.wait()
        return await send(link)

    result = (await with_links(cfg, key, [name], job))[name]
    return 0 if _print_ack(name, holder["link"], result, what) else 1


async def center(cfg: StationConfig, key: bytes, args: argparse.Namespace, _: list[str]) -> int:
    return await _one_command(
        cfg, key, args.robot, lambda link: link.center(args.x, args.y),
        f"centre ({args.x:g}, {args.y:g})", args.timeout,
    )  # fmt: skip


async def goal(cfg: StationConfig, key: bytes, args: argparse.Namespace, _: list[str]) -> int:
    theta = math.radians(args.theta_deg)
    return await _one_command(
        cfg, key, args.robot, lambda link: link.goal(args.d, theta, args.speed, args.direction),
        f"goal d {args.d:g} m θ {args.theta_deg:g}°", args.timeout,
    )  # fmt: skip


async def stop(cfg: StationConfig, key: bytes, args: argparse.Namespace, names: list[str]) -> int:
    """Stop every named robot at once; each acknowledgement's round trip is printed."""
    started = time.perf_counter()
    links: dict[str, RobotLink] = {}
    sent: dict[str, float] = {}

    async def one(link: RobotLink) -> tuple[Ack, float]:
        links[link.name] = link
        async with asyncio.timeout(args.timeout):
            await link.ready.wait()
        sent[link.name] = time.perf_counter()
        ack = await link.stop()
        return ack, time.perf_counter() - sent[link.name]

    results = await with_links(cfg, key, names, one)
    ok = True
    for name in names:
        result = results[name]
        if isinstance(result, tuple):
            ack, rtt = result
            what = f"stop ({rtt * 1e3:.1f} ms)"
            ok &= _print_ack(name, links[name], ack, what)
        else:
            ok &= _print_ack(name, links[name], result, "stop")
    total = time.perf_counter() - started
    print(f"{sum(isinstance(r, tuple) and r[0].ok for r in results.values())}/{len(names)} "
          f"robots acknowledged the stop, {total * 1e3:.0f} ms with connecting")  # fmt: skip
    return 0 if ok else 1


async def save_maps(
    cfg: StationConfig, key: bytes, args: argparse.Namespace, names: list[str]
) -> int:
    """Each robot's current map and centre as ``DIR/<robot>.yaml`` + ``.pgm`` (map_server
    trinary), ready for ``robotd merge DIR/*.yaml`` (the report's offline protocol,
    Fig. 3.13)."""
    from robotd.messages import OccupancyGrid
    from robotd.slam.mapio import MapServerMap, write_map

    got: dict[str, OccupancyGrid] = {}
    links: dict[str, RobotLink] = {}

    async def one(link: RobotLink) -> Path | None:
        links[link.name] = link
        arrived = asyncio.Event()

        def take(robot: str, body: Any, received: float) -> None:
            if isinstance(body, OccupancyGrid):
                got[robot] = body
                arrived.set()

        link.on_message = take
        async with asyncio.timeout(args.timeout):
            report = await link.wait_report()
            await arrived.wait()
        if report.center is None:
            return None
        grid = got[link.name]
        o = grid.origin
        _, yml = await asyncio.to_thread(
            write_map,
            MapServerMap(grid.data, grid.resolution, (o.x, o.y, o.theta)),
            args.dir / link.name,
            report.center,
        )
        return yml

    args.dir.mkdir(parents=True, exist_ok=True)
    results = await with_links(cfg, key, names, one, maps=True)
    ok = True
    for name in names:
        result = results[name]
        if isinstance(result, Path):
            print(f"{name}: {result}")
        elif result is None:
            print(f"{name}: no centre set yet: its map is not saved (robotd merge needs it)")
            ok = False
        else:
            print(f"{name}: not saved: {_why(links[name], result)}")
            ok = False
    return 0 if ok else 1


def serve(cfg: StationConfig, key: bytes) -> int:
    """Run the station until SIGINT or SIGTERM; its ``ws://`` address goes to stdout."""
    from robotd.log import configure_logging
    from robotd.plugins import get_logger
    from robotd.station.server import Station

    configure_logging(cfg.log.level, cfg.log.format)
    station = Station(cfg, key, get_logger("station"))

    async def run() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        runner = asyncio.create_task(station.run(), name="station")
        listening = asyncio.create_task(station.listening.wait(), name="station.listening")
        try:
            async with asyncio.timeout(30.0):
                await asyncio.wait([runner, listening], return_when=asyncio.FIRST_COMPLETED)
        finally:
            listening.cancel()
        if runner.done():
            runner.result()
        print(station.url, flush=True)
        try:
            await runner
        finally:
            runner.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await runner

    with contextlib.suppress(asyncio.CancelledError, KeyboardInterrupt):
        asyncio.run(run())
    return 0
