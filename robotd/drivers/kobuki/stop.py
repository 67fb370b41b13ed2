"""``robotd base stop [--config F | --port P]``: stop the Kobuki without the daemon.

The firmware holds the last Base Control command forever (docs/protocols.md §2.9), so a
daemon that died (crash, SIGKILL, OOM, a watchdog abort) leaves its robot driving. This
command is what runs after it (systemd's ``ExecStopPost=``, the simulator's supervisor):
it opens the base's port and sends zero Base Control frames every 20 ms (the base's own
feedback period) for ``--for`` seconds, the first one at once.

It has to be quick, so it imports only the Kobuki codec, PyYAML and pyserial: no asyncio,
no numpy, no numba, and pydantic only if the port is not written in the YAML (then the
daemon's own config loader decides it, defaults and ``ROBOTD_*`` overrides included; so
it does when a ``ROBOTD_DEVICES*`` variable is set). The port is opened without the
daemon's exclusive lock, so a stop gets through even while a hung daemon holds it.

Exit status: 0 once every frame was written, 69 (EX_UNAVAILABLE) if the port cannot be
opened, 74 (EX_IOERR) if writing failed, 78 (EX_CONFIG) for a config it cannot read.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

from robotd.drivers.kobuki.protocol import BAUD, FEEDBACK_HZ, STOP_FRAME

STOP_FOR_S = 0.3


class PortUnknown(Exception):
    """The config does not say (cheaply) which port the base is on."""


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    stop = sub.add_parser("stop", help="send zero Base Control frames to the base")
    where = stop.add_mutually_exclusive_group()
    where.add_argument(
        "--config",
        default=os.environ.get("ROBOTD_CONFIG"),
        help="robot config YAML: devices.base.port (default: $ROBOTD_CONFIG)",
    )
    where.add_argument("--port", help="the base's serial device, e.g. /dev/kobuki")
    stop.add_argument(
        "--for",
        dest="duration",
        type=float,
        default=STOP_FOR_S,
        help=f"seconds to keep sending stops (default {STOP_FOR_S})",
    )


def port_from_yaml(path: str, environ: dict[str, str]) -> tuple[str, int]:
    """(port, baud) as written under devices.base; PortUnknown when the daemon's loader
    must decide (not written there, or overridden by a ROBOTD_DEVICES* variable)."""
    import yaml

    if any(key.startswith("ROBOTD_DEVICES") for key in environ):
        raise PortUnknown("a ROBOTD_DEVICES* variable overrides the file")
    try:
        with open(path, encoding="utf-8") as f:
            data: Any = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: {exc}") from None
    devices = data.get("devices") if isinstance(data, dict) else None
    base = devices.get("base") if isinstance(devices, dict) else None
    port = base.get("port") if isinstance(base, dict) else None
    baud = base.get("baud", BAUD) if isinstance(base, dict) else BAUD
    if not isinstance(port, str) or not isinstance(baud, int) or isinstance(baud, bool):
        raise PortUnknown("devices.base.port is not written in the file")
    return port, baud


def port_from_config(path: str) -> tuple[str, int]:
    """(port, baud) by the daemon's loader (slower: it imports pydantic)."""
    from robotd.config import ConfigError, load_config

    try:
        base = load_config(path).devices.base
    except ConfigError as exc:
        raise ValueError("; ".join(exc.lines)) from None
    return base.port, base.baud


def send_stops(ser: Any, duration_s: float) -> int:
    """Write stop frames to the open port for ``duration_s``; returns how many."""
    period = 1.0 / FEEDBACK_HZ
    start = time.monotonic()
    sent = 0
    while True:
        ser.write(STOP_FRAME)
        sent += 1
        if time.monotonic() - start + period > duration_s:
            break
        time.sleep(period)
    ser.flush()
    return sent


def main(args: argparse.Namespace) -> int:
    import serial

    if args.port:
        port, baud = args.port, BAUD
    elif args.config:
        try:
            try:
                port, baud = port_from_yaml(args.config, dict(os.environ))
            except PortUnknown:
                port, baud = port_from_config(args.config)
        except (OSError, ValueError) as exc:
            print(f"robotd base stop: {args.config}: {exc}", file=sys.stderr)
            return os.EX_CONFIG
    else:
        print("robotd base stop: --config FILE or --port DEVICE is required", file=sys.stderr)
        return os.EX_CONFIG
    try:
        ser = serial.Serial(port, baud, timeout=0, write_timeout=0.1)
    except (OSError, serial.SerialException) as exc:
        print(f"robotd base stop: cannot open the base's port: {exc}", file=sys.stderr)
        return os.EX_UNAVAILABLE
    try:
        sent = send_stops(ser, args.duration)
    except (OSError, serial.SerialException) as exc:
        print(f"robotd base stop: {port}: writing failed: {exc}", file=sys.stderr)
        return os.EX_IOERR
    finally:
        ser.close()
    print(f"robotd base stop: {sent} stop frames sent to {port}")
    return 0
