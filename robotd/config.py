"""The robot's configuration: the root model, YAML loading, overrides and error lines.

Each section's model lives beside the code that owns it (``robotd/slam/config.py``,
``robotd/nav/config.py``, ``robotd/net/config.py``, ``robotd/merge/config.py``,
``robotd/record/config.py``, the drivers' ``config.py``, ``LimitsConfig`` in
``robotd/limits.py``, ``LogConfig`` in ``robotd/log.py``); :class:`RobotConfig` puts them
together under their YAML keys.

Every model forbids unknown keys, so a typo is an error rather than a silently ignored
setting. ``ROBOTD_<SECTION>__<FIELD>=value`` environment variables override the file (the
value is parsed as YAML, so ``ROBOTD_NET__PEERS='[]'`` works). Errors come back as
``FILE: dotted.path: message`` lines (:class:`ConfigError`), which the CLI prints before it
exits with status 78 (EX_CONFIG) so that systemd does not restart a daemon that cannot work.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from robotd.drivers.kobuki.config import BaseConfig
from robotd.drivers.rplidar.config import LidarConfig
from robotd.limits import LimitsConfig, config_problems
from robotd.log import LogConfig
from robotd.merge.config import MergeConfig
from robotd.nav.config import NavConfig
from robotd.net.config import NetConfig
from robotd.record.config import LiveConfig, RecordConfig
from robotd.section import Section
from robotd.slam.config import SlamConfig

EX_CONFIG = 78


class DevicesConfig(Section):
    """The devices' slots: the lidar and the base, each read by its driver plugin."""

    lidar: LidarConfig = LidarConfig()
    base: BaseConfig = BaseConfig()


DEFAULT_PIPELINE = [
    "kobuki",
    "rplidar",
    "slam",
    "safety",
    "center",
    "nav",
    "planner",
    "ctl",
    "peers",
    "operator",
    "merge",
]


class RobotConfig(Section):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    state_dir: Path = Path("/var/lib/robotd")
    pipeline: list[str] = Field(default_factory=lambda: list(DEFAULT_PIPELINE))
    critical: list[str] = Field(default_factory=lambda: ["safety", "kobuki"])
    """Plugins whose failure stops the base and the daemon (systemd restarts it)."""
    devices: DevicesConfig = DevicesConfig()
    slam: SlamConfig = SlamConfig()
    nav: NavConfig = NavConfig()
    net: NetConfig = NetConfig()
    merge: MergeConfig = MergeConfig()
    record: RecordConfig = RecordConfig()
    live: LiveConfig = LiveConfig()
    log: LogConfig = LogConfig()
    limits: LimitsConfig = LimitsConfig()
    plugins: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Config sections of third-party plugins, validated by each plugin's own model."""

    @field_validator("pipeline")
    @classmethod
    def _unique(cls, names: list[str]) -> list[str]:
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"plugins listed twice: {', '.join(dupes)}")
        return names

    @model_validator(mode="after")
    def _peers_are_others(self) -> RobotConfig:
        names = [p.name for p in self.net.peers]
        if self.name in names:
            raise ValueError(f"net.peers lists the robot itself ({self.name})")
        if len(set(names)) != len(names):
            raise ValueError("net.peers lists a peer twice")
        return self

    def resolve(self, path: Path) -> Path:
        """A path of the config taken relative to ``state_dir``."""
        return path if path.is_absolute() else self.state_dir / path


class ConfigError(Exception):
    """A config that cannot be used; ``lines`` are ``FILE: dotted.path: message``."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = lines


def _set_path(tree: dict[str, Any], path: list[str], value: Any) -> None:
    node = tree
    for key in path[:-1]:
        child = node.get(key)
        if not isinstance(child, dict):
            child = {}
            node[key] = child
        node = child
    node[path[-1]] = value


NOT_FIELDS = frozenset({"ROBOTD_CONFIG", "ROBOTD_STATION_CONFIG"})
"""``ROBOTD_`` variables that name a file, not a field: the robot's config (``robotd ctl``,
``robotd base stop``) and the station's (``robotd station``)."""


def env_overrides(environ: Mapping[str, str]) -> list[tuple[list[str], Any]]:
    """``ROBOTD_A__B=v`` becomes (['a', 'b'], yaml(v)), but for :data:`NOT_FIELDS`."""
    out = []
    for key, raw in sorted(environ.items()):
        if not key.startswith("ROBOTD_") or key in NOT_FIELDS:
            continue
        path = [p.lower() for p in key[len("ROBOTD_") :].split("__") if p]
        if not path:
            continue
        try:
            value = yaml.safe_load(raw)
        except (yaml.YAMLError, RecursionError):
            value = raw
        out.append((path, value))
    return out


def _format_loc(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + item)
    return "".join(parts) or "(top level)"


def parse_config(
    data: Any, source: str = "<config>", environ: Mapping[str, str] | None = None
) -> RobotConfig:
    """Validate a parsed YAML document (plus environment overrides) into a RobotConfig."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: (top level): expected a mapping, got {type(data).__name__}"])
    for path, value in env_overrides(os.environ if environ is None else environ):
        _set_path(data, path, value)
    try:
        robot = RobotConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(validation_lines(exc, source)) from None
    problems = config_problems(robot)
    if problems:
        raise ConfigError([f"{source}: {path}: {msg}" for path, msg in problems])
    return robot


def validation_lines(exc: ValidationError, source: str) -> list[str]:
    """A pydantic error as ``FILE: dotted.path: message`` lines."""
    lines = []
    for err in exc.errors():
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        lines.append(f"{source}: {_format_loc(tuple(err['loc']))}: {msg}")
    return lines


def ensure_state_dir(robot: RobotConfig) -> None:
    """Create ``state_dir`` if needed and check that this user may write there: a state_dir
    that is a file or read-only is a config error (exit 78), not a pipeline of plugins
    crash-looping on every write."""
    path = robot.state_dir
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError([f"state_dir: {path} exists and is not a directory"]) from None
    except OSError as exc:
        raise ConfigError([f"state_dir: cannot create {path}: {exc.strerror or exc}"]) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError([f"state_dir: {path} is not writable by this user"])


def load_config(path: str | Path, environ: Mapping[str, str] | None = None) -> RobotConfig:
    """Read and validate a YAML config; every problem is reported as a ConfigError line."""
    path = Path(path)
    return parse_config(read_yaml(path), str(path), environ)


def read_yaml(path: Path) -> Any:
    """A YAML file's document; every problem (missing, unreadable, bad syntax) is a
    ConfigError line naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{path}: file not found"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{path}: is a directory, not a config file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: cannot read: {exc}"]) from None
    try:
        data = yaml.safe_load(text)
    except RecursionError:
        raise ConfigError([f"{path}: YAML nested too deeply"]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise ConfigError([f"{path}: {where}: YAML syntax error: {exc.problem}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"{path}: YAML error: {exc}"]) from None
    return data
