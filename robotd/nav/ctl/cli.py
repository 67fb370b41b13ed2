"""The operator's line to a running daemon: ``robotd ctl status | center X Y | goal D θ° | stop``.

The report's operator clicked the scene centre and goals in RViz; here ``robotd ctl`` sends
one JSON line to the daemon's unix socket (owner-only) and prints the reply; the server is
:class:`robotd.nav.ctl.plugin.ControlSocketPlugin` (the ``ctl`` plugin). This module is what
the CLI imports, so it imports only the standard library (the config when ``--config`` is
given).
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from robotd.config import RobotConfig

EX_UNAVAILABLE = 69


def socket_path(robot: RobotConfig) -> Path:
    return robot.resolve(Path(robot.nav.control_socket))


def configure_parser(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--config",
        default=os.environ.get("ROBOTD_CONFIG"),
        help="robot config YAML; the socket is its nav.control_socket (default: $ROBOTD_CONFIG)",
    )
    where.add_argument("--socket", help="path of the control socket")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="navigation state, centre, pose, last safety event")
    center = sub.add_parser("center", help="set the scene centre (map frame, metres)")
    center.add_argument("x", type=float)
    center.add_argument("y", type=float)
    goal = sub.add_parser("goal", help="go to distance D (m) from the centre at angle THETA_DEG")
    goal.add_argument("d", type=float)
    goal.add_argument("theta_deg", type=float)
    goal.add_argument("--speed", type=float, help="|v| along the circle, m/s")
    goal.add_argument(
        "--direction", type=int, choices=[-1, 0, 1], default=0, help="+1 ccw, -1 cw, 0 shorter"
    )
    sub.add_parser("stop", help="drop the goal and the plan, and stop")


def request_for(args: argparse.Namespace) -> dict[str, Any]:
    if args.command == "center":
        return {"cmd": "center", "x": args.x, "y": args.y}
    if args.command == "goal":
        req: dict[str, Any] = {"cmd": "goal", "d": args.d, "theta_deg": args.theta_deg}
        if args.speed is not None:
            req["speed"] = args.speed
        req["direction"] = args.direction
        return req
    return {"cmd": args.command}


def call(path: str | Path, request: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """Send one request and return the reply (blocking; the CLI's side)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(str(path))
        sock.sendall(json.dumps(request).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    reply = json.loads(data) if data else {"ok": False, "error": "no reply"}
    if not isinstance(reply, dict):
        return {"ok": False, "error": "garbled reply"}
    return reply


def _format(reply: dict[str, Any]) -> str:
    if not reply.get("ok"):
        return f"error: {reply.get('error', '?')}"
    if "nav" not in reply:
        rest = {k: v for k, v in reply.items() if k != "ok"}
        return "ok" + "".join(f" {k}={v}" for k, v in rest.items())
    lines = [f"robot   {reply.get('robot')}"]
    nav = reply.get("nav")
    if nav:
        d, th = nav.get("d"), nav.get("theta_deg")
        where = f"d={d:.3f} m θ={th:.1f}°" if d is not None and th is not None else "(d, θ) unknown"
        reason = f" ({nav['reason']})" if nav.get("reason") else ""
        lines.append(f"nav     {nav['state']}{reason} goal {nav['goal_id']}, {where}")
    else:
        lines.append("nav     no status yet")
    center = reply.get("center")
    lines.append(f"center  {center[0]:.3f} {center[1]:.3f}" if center else "center  not set")
    pose = reply.get("pose")
    lines.append(
        f"pose    x={pose['x']:.3f} y={pose['y']:.3f} θ={pose['theta_deg']:.1f}°"
        if pose
        else "pose    unknown"
    )
    event = reply.get("safety")
    if event:
        state = "active" if event["active"] else "cleared"
        lines.append(f"safety  {event['kind']} {state}: {event['detail']}")
    links = reply.get("operator")
    if links:
        who = ", ".join(links["stations"]) or "none attached"
        taken = sum(links["commands"].values())
        lines.append(
            f"station {who}; {taken} commands taken, {links['send_cpu_s']:.2f} s CPU sending"
        )
    for where, origins in (reply.get("rejected") or {}).items():
        for origin, reasons in sorted(origins.items()):
            counts = ", ".join(f"{n} {reason}" for reason, n in sorted(reasons.items()))
            lines.append(f"refused {where}: {counts} from {origin}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from robotd.config import EX_CONFIG, ConfigError, load_config

    if args.socket:
        path = Path(args.socket)
    elif args.config:
        try:
            path = socket_path(load_config(args.config))
        except ConfigError as err:
            for line in err.lines:
                print(line, file=sys.stderr)
            return EX_CONFIG
    else:
        print(
            "robotd ctl: give --socket PATH or --config FILE (or set ROBOTD_CONFIG)",
            file=sys.stderr,
        )
        return EX_CONFIG
    try:
        reply = call(path, request_for(args), args.timeout)
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno in (errno.ENOENT, errno.ECONNREFUSED) else exc
        print(f"robotd ctl: cannot reach the daemon at {path}: {reason}", file=sys.stderr)
        return EX_UNAVAILABLE
    except json.JSONDecodeError:
        print(f"robotd ctl: garbled reply from {path}", file=sys.stderr)
        return EX_UNAVAILABLE
    print(_format(reply))
    return 0 if reply.get("ok") else 1
