"""``robotd sim``'s command line: the arguments, and ``main`` that runs a mission, a suite
or a re-scoring (:mod:`robotd.sim.launcher`, :mod:`robotd.sim.suite`,
:mod:`robotd.sim.report`).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

from robotd.config import EX_CONFIG, ConfigError
from robotd.sim.launcher import TIMEOUT_FACTOR, MissionSpec, Progress, run_mission

DEFAULT_WORLD = "chair_and_box"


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
        help="run for this many seconds of motion and do not judge the mission "
        "(default: until every robot completed its mission)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=None,
        help=f"a mission not completed within this many seconds has failed "
        f"(default {TIMEOUT_FACTOR:g}× one circle's time plus a margin)",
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
    parser.add_argument(
        "--config-template",
        type=Path,
        default=None,
        help="the config every robot runs (default: the shipped configs/<robot>.yaml); only "
        "its name, ports, hosts, key and paths are replaced",
    )
    parser.add_argument(
        "--faults",
        type=Path,
        default=None,
        help="a fault schedule (YAML, e.g. configs/faults/standard.yaml): SIGKILL, SIGSTOP, "
        "unplugged devices, cut peer links, line noise",
    )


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
                timeout_s=args.timeout,
                template=args.config_template,
                faults=args.faults,
            )
            reports.append(asyncio.run(run_mission(spec, progress)))
            progress.line(f"report: {spec.out / 'report.md'}")
    except KeyboardInterrupt:
        progress.line("interrupted")
        return 130
    except ConfigError as err:
        for line in err.lines:
            print(f"robotd sim: {line}", file=sys.stderr)
        return EX_CONFIG
    except RuntimeError as exc:
        progress.line(f"robotd sim: {exc}")
        return 1
    if len(worlds) > 1:
        write_table(out, reports)
        progress.line(f"table: {out / 'table.md'}")
    failed = [r for r in reports if not r["supervision"]["outcome"]["ok"]]
    return 1 if failed else 0
