"""The files of a simulated fleet, made before anything runs: each robot's config (the
shipped one with its name, ports, hosts, key, paths and recorder replaced), the station's,
the fleet key, free loopback ports. Pure but for the files and sockets it names, so that the
tests check a generated config without starting a mission.
"""

from __future__ import annotations

import copy
import math
import os
import secrets
import socket
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robotd.config import DEFAULT_PIPELINE, ConfigError, parse_config

if TYPE_CHECKING:
    from robotd.sim.units import RobotRun


SHIPPED_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


OPERATOR = "operator"
"""The station's name in the robots' ``net.operators`` (``--station``)."""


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


def template_paths(names: Sequence[str], template: Path | None) -> dict[str, Path]:
    """The config each simulated robot derives from: ``template`` for all, else the
    shipped ``configs/<robot>.yaml``, and for a robot with no shipped config the first
    robot's (robot4 runs what lyon runs, under its own name)."""
    if template is not None:
        return dict.fromkeys(names, template)
    fallback = SHIPPED_CONFIGS / f"{names[0]}.yaml"
    return {
        n: SHIPPED_CONFIGS / f"{n}.yaml" if (SHIPPED_CONFIGS / f"{n}.yaml").exists() else fallback
        for n in names
    }


def load_template(path: Path) -> dict[str, Any]:
    """A config file as a mapping, validated as it stands (a broken template is named)."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError([f"{path}: cannot read: {exc}"]) from None
    parse_config(copy.deepcopy(data), str(path), environ={})
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: (top level): expected a mapping"])
    return data


def robot_config(
    template: Mapping[str, Any],
    run: RobotRun,
    peers: Sequence[tuple[str, int]],
    key_file: Path,
    record: bool,
) -> dict[str, Any]:
    """What a simulated robot runs: ``template`` (a shipped config) with only its name,
    ports, hosts, key and paths replaced, and the recorder on (or off). ``peers`` are
    (name, port) on loopback, as this robot dials them."""
    cfg = copy.deepcopy(dict(template))
    cfg["name"] = run.name
    cfg["state_dir"] = str(run.state_dir)
    devices = cfg.setdefault("devices", {})
    devices.setdefault("lidar", {})["port"] = str(run.directory / "rplidar")
    devices.setdefault("base", {})["port"] = str(run.directory / "kobuki")
    net = cfg.setdefault("net", {})
    net.update(
        listen_host="127.0.0.1",
        listen_port=run.port,
        key_file=str(key_file),
        peers=[{"name": n, "host": "127.0.0.1", "port": port} for n, port in peers],
        operators=[],  # the shipped stations are not here; --station admits its own
    )
    nav = cfg.setdefault("nav", {})
    if Path(nav.get("control_socket", "robotd.sock")).is_absolute():
        nav["control_socket"] = "robotd.sock"  # in this robot's own state_dir
    rec = cfg.get("record")
    if isinstance(rec, dict) and Path(rec.get("directory", "recordings")).is_absolute():
        rec["directory"] = "recordings"
    pipeline = list(cfg.get("pipeline", DEFAULT_PIPELINE))
    if record and "record" not in pipeline:
        pipeline.append("record")
    elif not record and "record" in pipeline:
        pipeline.remove("record")
    cfg["pipeline"] = pipeline
    if "live" in pipeline:
        cfg.setdefault("live", {})["port"] = free_tcp_ports(1)[0]
    return cfg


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


def write_fleet_key(path: Path) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")


def default_duration(circle_radius_m: float, speed: float) -> float:
    """Time for one full circle at the controller's speed, plus turns and a margin."""
    return 2.0 * math.pi * circle_radius_m / speed * 1.25 + 30.0


def write_fleet_files(
    out: Path,
    runs: Sequence[RobotRun],
    templates: Mapping[str, Mapping[str, Any]],
    record: bool,
    station: bool,
    dial: Callable[[RobotRun, RobotRun], int] | None = None,
) -> None:
    """Every file a fleet starts from, in ``out``: the fleet key, each robot's config
    (checked as its daemon will read it: a broken one is a :class:`ConfigError` before
    anything runs) and, with ``station``, the station's key and ``station.yaml``, each robot
    admitting it on a port of its own. ``dial(run, peer)`` is the port ``run`` dials
    ``peer`` on (default: the peer's own; the fault runner's proxies put theirs between)."""
    import yaml

    key_file = out / "fleet.key"
    write_fleet_key(key_file)
    operator_ports = free_tcp_ports(len(runs)) if station else []
    if station:
        write_fleet_key(out / "operator.key")
        doc = yaml.safe_dump(station_config(list(runs), operator_ports), sort_keys=False)
        (out / "station.yaml").write_text(doc)
    for run in runs:
        peers = [(p.name, p.port if dial is None else dial(run, p)) for p in runs if p is not run]
        cfg = robot_config(templates[run.name], run, peers, key_file, record)
        if station:
            admit_station(cfg, out / "operator.key", operator_ports[run.index])
        parse_config(copy.deepcopy(cfg), str(run.config_path), environ={})
        run.config_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
