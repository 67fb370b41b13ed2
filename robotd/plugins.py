"""Plugins: the unit of the pipeline. A plugin has a name, a config section and ``run(ctx)``.

Every plugin is a ``Plugin[ConfigT]``: the base class hands it its own validated section
as ``self.config`` (typed ``ConfigT``), so that a plugin reads its settings in one way
whoever wrote it. A built-in's section is a model of :class:`~robotd.config.RobotConfig`
at the dotted path ``section`` (the YAML key, e.g. ``devices.base``); a third-party
plugin's is ``RobotConfig.plugins[name]``, validated by its ``ConfigT`` when the daemon is
built. A plugin still sees the whole config as ``self.robot`` for the few settings of
other sections it depends on (the base's speed limit, the guards' robot radius).

Built-in plugins are named in :data:`BUILTIN` (imported lazily, so a robot that does not
run the simulator never imports it); third-party ones register under the ``robotd.plugins``
entry-point group. Each plugin's docstring lists the topics it reads and publishes.

A plugin talks to the others only through the bus in its context.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar, Generic, TypeVar, get_args, get_origin

import structlog
from pydantic import BaseModel, ValidationError

from robotd.bus import Bus
from robotd.config import ConfigError, RobotConfig
from robotd.messages import DEVICE, DeviceStatus
from robotd.state import StateStore

R = TypeVar("R")
ConfigT = TypeVar("ConfigT", bound=BaseModel)

ENTRY_POINT_GROUP = "robotd.plugins"

BUILTIN: dict[str, str] = {
    "kobuki": "robotd.drivers.kobuki.plugin:KobukiPlugin",
    "rplidar": "robotd.drivers.rplidar.plugin:RplidarPlugin",
    "slam": "robotd.slam.plugin:SlamPlugin",
    "safety": "robotd.nav.safety.plugin:SafetyPlugin",
    "center": "robotd.center.plugin:CenterPlugin",
    "nav": "robotd.nav.plugin:NavPlugin",
    "planner": "robotd.nav.planner.plugin:PlannerPlugin",
    "ctl": "robotd.nav.ctl.plugin:ControlSocketPlugin",
    "peers": "robotd.net.peers_plugin:PeersPlugin",
    "operator": "robotd.net.operator_plugin:OperatorPlugin",
    "merge": "robotd.merge.plugin:MergePlugin",
    "record": "robotd.record.plugin:RecordPlugin",
    "live": "robotd.record.plugin:LivePlugin",
}


@dataclass
class PluginContext:
    """What the daemon hands a plugin: the bus, the config, a logger and shared executors."""

    name: str
    bus: Bus
    robot: RobotConfig
    log: Any
    threads: concurrent.futures.ThreadPoolExecutor
    processes: Callable[[], concurrent.futures.Executor]
    healthy: bool = True
    health_reason: str = ""
    started: float = field(default_factory=time.monotonic)
    last_beat: float | None = None
    """When this plugin's loop last said it is alive (:meth:`beat`); None: not yet."""

    @property
    def state_dir(self) -> Path:
        return self.robot.state_dir

    @property
    def store(self) -> StateStore:
        """Where this robot keeps what must survive a restart (see :mod:`robotd.state`)."""
        return StateStore(self.robot.state_dir / "state")

    def device(self, device: str, up: bool, detail: str = "") -> None:
        """Report a device link state (the daemon sends READY=1 once all are up)."""
        self.bus.publish(DEVICE, DeviceStatus(time.monotonic(), device, up, detail))

    def beat(self) -> None:
        """This plugin's loop is alive: called every period by the plugins whose loops must
        tick for the robot to be safe (``Plugin.heartbeat_s``); the watchdog checks it."""
        self.last_beat = time.monotonic()

    def set_health(self, ok: bool, reason: str = "") -> None:
        """Mark this plugin (un)healthy: systemd's STATUS= names it; the watchdog goes by
        the heartbeats alone."""
        self.healthy, self.health_reason = ok, reason

    async def in_thread(self, fn: Callable[..., R], *args: Any) -> R:
        """Run CPU work (a numba ``nogil`` kernel) on the daemon's thread pool."""
        return await asyncio.get_running_loop().run_in_executor(self.threads, fn, *args)

    async def in_process(self, fn: Callable[..., R], *args: Any) -> R:
        """Run CPU work in the daemon's process pool (``fn`` and args must pickle)."""
        return await asyncio.get_running_loop().run_in_executor(self.processes(), fn, *args)


class Plugin(Generic[ConfigT]):
    """Base class of every plugin: ``class MyPlugin(Plugin[MyConfig])``.

    Subclasses set ``name`` (and ``section``, for a built-in), and implement ``run``. ``run``
    should loop until cancelled; if it raises, the daemon logs the traceback and restarts
    it with backoff (or stops the robot if the plugin is critical).
    """

    name: ClassVar[str]
    section: ClassVar[str] = ""
    """Built-ins: the dotted path of the plugin's section in ``RobotConfig``; empty for a
    third-party plugin, whose section is ``plugins.<name>``."""
    config_model: ClassVar[type[BaseModel] | None] = None
    """The model of the section: ``ConfigT``, read from ``Plugin[ConfigT]`` in the class's
    bases (None: a plugin without settings, whose ``config`` is None)."""
    devices: ClassVar[tuple[str, ...]] = ()
    """Devices this plugin brings up; READY=1 waits for all of them."""
    heartbeat_s: ClassVar[float | None] = None
    """If set, the daemon feeds systemd's watchdog only while this plugin called
    ``ctx.beat()`` within this many seconds (from its first beat, or from READY if it has
    not beaten yet): the loops a moving robot depends on (the controller, the velocity mux,
    the base link) set it, and beat on every turn of their loop, moving or not. A plugin
    without it may crash and back off without the watchdog killing the robot
    (:class:`robotd.daemon.Health`)."""
    shutdown_stage: ClassVar[int] = 0
    """Stage 0 stops first (consumers, controllers), then 1 (drivers), so the base's last
    command is a stop."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for base in cls.__dict__.get("__orig_bases__", ()):
            args = get_args(base)
            if get_origin(base) is not Plugin or not args or args[0] is Any:
                continue  # Plugin[Any]: no settings (Any is a type on 3.11+)
            model = args[0]
            if isinstance(model, type):
                if not issubclass(model, BaseModel):
                    raise TypeError(f"{cls.__name__}: Plugin[{model.__name__}] is not a model")
                cls.config_model = model

    def __init__(self, robot: RobotConfig) -> None:
        self.robot = robot
        self.config: ConfigT = section_of(type(self), robot)

    async def run(self, ctx: PluginContext) -> None:
        raise NotImplementedError

    def emergency_stop(self) -> None:
        """Best-effort, synchronous stop of any actuator this plugin drives.

        Called by the daemon when a critical plugin failed and the bus can no longer be
        trusted to carry a stop command. Must not raise and must return quickly.
        """


def section_of(cls: type[Plugin[Any]], robot: RobotConfig) -> Any:
    """A plugin's validated section: the model at ``cls.section`` in ``robot`` for a
    built-in, ``robot.plugins[name]`` validated by ``cls.config_model`` otherwise (a
    :class:`ConfigError` with ``plugins.<name>.<field>`` lines when it does not validate)."""
    model = cls.config_model
    if cls.section:
        node: Any = robot
        for key in cls.section.split("."):
            node = getattr(node, key)
        if model is None or not isinstance(node, model):
            raise TypeError(f"{cls.__name__}: section {cls.section} is not a {model}")
        return node
    if model is None:
        return None
    try:
        return model.model_validate(robot.plugins.get(cls.name, {}))
    except ValidationError as exc:
        raise ConfigError(
            [
                f"plugins.{cls.name}.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
                for e in exc.errors()
            ]
        ) from None


class UnknownPlugin(LookupError):
    pass


def _import(path: str) -> type[Plugin[Any]]:
    module_name, _, attr = path.partition(":")
    module = importlib.import_module(module_name)
    cls = getattr(module, attr)
    if not (isinstance(cls, type) and issubclass(cls, Plugin)):
        raise TypeError(f"{path} is not a robotd Plugin class")
    return cls


def available_plugins() -> dict[str, str]:
    """Every plugin name the pipeline may use, and where it comes from."""
    found = dict(BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.value)
    return found


def load_plugin(name: str) -> type[Plugin[Any]]:
    """The plugin class for a pipeline name: a built-in first, then an entry point."""
    if name in BUILTIN:
        return _import(BUILTIN[name])
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == name:
            cls = ep.load()
            if not (isinstance(cls, type) and issubclass(cls, Plugin)):
                raise TypeError(f"entry point {ep.value} is not a robotd Plugin class")
            return cls
    known = ", ".join(sorted(available_plugins()))
    raise UnknownPlugin(f"no plugin named {name!r} (known: {known})")


def get_logger(name: str) -> Any:
    return structlog.get_logger("robotd").bind(plugin=name)
