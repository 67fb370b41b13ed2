"""``station.yaml``: who the station is, which robots it talks to, where it serves Foxglove.

Example::

    name: operator                 # the operator name the robots' net.operators know
    key_file: operator.key         # its own key (relative to this file), not the fleet's
    robots:
      - {name: lyon, host: 192.168.1.11, port: 47200}    # each robot's net.operator port
      - {name: nevers, host: 192.168.1.12, port: 47200}
    foxglove: {host: 127.0.0.1, port: 8765}               # loopback by default
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from robotd.config import ConfigError, read_yaml, validation_lines
from robotd.log import LogConfig
from robotd.section import Section

NAME_PATTERN = r"^[A-Za-z0-9_.-]+$"


class RobotAddress(Section):
    name: str = Field(min_length=1, max_length=64, pattern=NAME_PATTERN)
    host: str
    port: int = Field(47200, gt=0, lt=65536)
    """The robot's ``net.operator.listen_port``."""


class FoxgloveConfig(Section):
    host: str = "127.0.0.1"
    """Loopback by default: the server has no authentication of its own, so whoever
    reaches it can steer the robots; bind it wider only on a network you trust."""
    port: int = Field(8765, ge=0, lt=65536)
    """0 picks a free port (printed at start)."""
    queue_size: int = Field(1024, gt=0)
    """Messages waiting for the server's writer thread; beyond this the oldest are dropped."""


class StationConfig(Section):
    name: str = Field("operator", min_length=1, max_length=64, pattern=NAME_PATTERN)
    """The operator name, as the robots' ``net.operators`` list it."""
    key_file: Path
    """The operator's key (at least 16 bytes), relative to the config file's folder."""
    robots: list[RobotAddress] = Field(min_length=1)
    foxglove: FoxgloveConfig = FoxgloveConfig()
    connect_timeout_s: float = Field(2.0, gt=0.0)
    handshake_timeout_s: float = Field(2.0, gt=0.0)
    command_timeout_s: float = Field(2.0, gt=0.0)
    """How long a command waits for its acknowledgement."""
    stale_s: float = Field(2.0, gt=0.0)
    """A link with no report for this long is shown stale (its robot may be gone)."""
    reconnect_min_s: float = Field(0.5, gt=0.0)
    reconnect_max_s: float = Field(5.0, gt=0.0)
    log: LogConfig = LogConfig()
    base_dir: Path = Field(Path("."), exclude=True)
    """Where relative paths are taken from (the config file's folder; set by the loader)."""

    @model_validator(mode="after")
    def _unique(self) -> StationConfig:
        names = [r.name for r in self.robots]
        if len(set(names)) != len(names):
            raise ValueError("robots lists a robot twice")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be at least reconnect_min_s")
        return self

    def resolve(self, path: Path) -> Path:
        return path if path.is_absolute() else self.base_dir / path

    def robot(self, name: str) -> RobotAddress:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(name)


def parse_station_config(data: Any, source: str, base_dir: Path) -> StationConfig:
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: (top level): expected a mapping"])
    try:
        return StationConfig.model_validate({**data, "base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError(validation_lines(exc, source)) from None


def load_station_config(path: str | Path) -> StationConfig:
    """Read and validate ``station.yaml``; problems are ``FILE: dotted.path: message``."""
    path = Path(path)
    return parse_station_config(read_yaml(path), str(path), path.resolve().parent)
