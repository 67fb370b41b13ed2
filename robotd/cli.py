"""The ``robotd`` command.

``robotd --config FILE`` runs the daemon; subcommands are the offline tools. A subcommand's
module is imported only when it is used (``robotd ctl`` must answer instantly, without
importing numba), and defines ``configure_parser(parser)`` and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from robotd import __version__

if TYPE_CHECKING:
    from robotd.config import ConfigError

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "config": ("", "check a config file: robotd config check FILE"),
    "sim": ("robotd.sim.cli", "run the simulated multi-robot mission"),
    "slam": ("robotd.slam.offline", "run SLAM on a CARMEN log"),
    "merge": ("robotd.merge.offline", "merge ROS map_server maps about their centres"),
    "ctl": ("robotd.nav.ctl.cli", "talk to a running daemon: status, center, goal, stop"),
    "station": (
        "robotd.station.cli",
        "the operator's station: Foxglove view of the fleet, status, center, goal, stop",
    ),
    "replay": ("robotd.record.replay", "feed a recorded MCAP run back through SLAM/merging"),
    "base": ("robotd.drivers.kobuki.stop", "stop the Kobuki without the daemon: robotd base stop"),
}


def _daemon_parser() -> argparse.ArgumentParser:
    commands = "\n".join(f"  {name:<8} {help_}" for name, (_, help_) in SUBCOMMANDS.items())
    parser = argparse.ArgumentParser(
        prog="robotd",
        description="The robot daemon. Without a subcommand, runs the robot described by --config.",
        epilog=f"subcommands (robotd COMMAND --help):\n{commands}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--config",
        default=os.environ.get("ROBOTD_CONFIG"),
        help="robot config YAML (default: $ROBOTD_CONFIG)",
    )
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--log-format", choices=["auto", "console", "json"])
    parser.add_argument("--version", action="version", version=f"robotd {__version__}")
    return parser


def print_config_errors(err: ConfigError, source: str | None = None) -> None:
    """One line per error; lines not yet naming the file get ``source:`` in front."""
    for line in err.lines:
        if source and not line.startswith(f"{source}:"):
            line = f"{source}: {line}"
        print(line, file=sys.stderr)


def run_daemon(args: argparse.Namespace) -> int:
    import asyncio

    from robotd.config import EX_CONFIG, ConfigError, ensure_state_dir, load_config
    from robotd.daemon import Daemon
    from robotd.log import configure_logging
    from robotd.record.logs import forward_to_recorders

    if not args.config:
        print("robotd: --config FILE is required (or set ROBOTD_CONFIG)", file=sys.stderr)
        return EX_CONFIG
    try:
        robot = load_config(args.config)
        ensure_state_dir(robot)
        configure_logging(
            args.log_level or robot.log.level,
            args.log_format or robot.log.format,
            extra_processors=(forward_to_recorders,),
        )
        daemon = Daemon.from_config(robot)
    except ConfigError as err:
        print_config_errors(err, args.config)
        return EX_CONFIG
    return asyncio.run(daemon.run())


def configure_config_parser(parser: argparse.ArgumentParser) -> None:
    """``robotd config check FILE``."""
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate a config file and exit 78 if it is broken")
    check.add_argument("file")


def config_main(args: argparse.Namespace) -> int:
    from robotd.config import EX_CONFIG, ConfigError, load_config
    from robotd.daemon import Daemon

    try:
        robot = load_config(args.file)
        Daemon.from_config(robot)  # every plugin and its own section must resolve too
    except ConfigError as err:
        print_config_errors(err, args.file)
        return EX_CONFIG
    print(f"{args.file}: ok (robot {robot.name}, pipeline: {', '.join(robot.pipeline)})")
    return 0


def run(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS:
        name = argv[0]
        module_name, help_ = SUBCOMMANDS[name]
        parser = argparse.ArgumentParser(prog=f"robotd {name}", description=help_)
        if module_name:
            module = importlib.import_module(module_name)
            module.configure_parser(parser)
            code: int = module.main(parser.parse_args(argv[1:]))
            return code
        configure_config_parser(parser)
        return config_main(parser.parse_args(argv[1:]))
    return run_daemon(_daemon_parser().parse_args(argv))


def main() -> int:
    return run()
