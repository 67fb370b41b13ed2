"""The ``center`` plugin: :class:`~robotd.center.core.CenterState` on the bus, its centre and
depart point kept in the state store (``center``) across restarts.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from robotd.bus import Subscription, select
from robotd.center.core import CenterState
from robotd.messages import (
    CENTER as CENTER_TOPIC,
)
from robotd.messages import (
    FRAMES,
    MERGE,
    PEER_STATE,
    POSE,
    Frames,
    SceneCenter,
)
from robotd.nav.config import NavConfig
from robotd.plugins import Plugin, PluginContext
from robotd.state import StateError, StateStore

STATE_NAME = "center"
"""The state store's piece: the centre, our own depart point, and the config's centre
when they were saved (a config whose centre has changed since wins over them)."""


class CenterPlugin(Plugin[NavConfig]):
    """The robot's frame tree: the scene centre, the merge's rotations, the depart point.

    Reads ``center``, ``pose`` (latest), ``peer_state``, ``merge``. Publishes ``frames``,
    ``center`` (the configured or saved centre at start).
    """

    name = "center"
    section = "nav"

    async def run(self, ctx: PluginContext) -> None:
        state = CenterState(self.robot.name)
        bus = ctx.bus
        centers = bus.subscribe(CENTER_TOPIC, "queue", 8, name="center", replay_latest=True)
        poses = bus.subscribe(POSE, "latest", name="center", replay_latest=True)
        peers = bus.subscribe(PEER_STATE, "queue", 32, name="center")
        merges = bus.subscribe(MERGE, "queue", 8, name="center")
        handlers: dict[Subscription[Any], Callable[[Any], bool]] = {
            centers: state.on_center,
            poses: state.on_pose,
            peers: state.on_peer,
            merges: state.on_merge,
        }
        store = ctx.store
        configured = None if self.config.center is None else list(self.config.center)
        saved = self._restore(ctx, store, state, configured)
        if bus.latest(CENTER_TOPIC) is None:
            if state.center is not None:
                bus.publish(CENTER_TOPIC, SceneCenter(time.monotonic(), *state.center))
            elif configured is not None:
                bus.publish(CENTER_TOPIC, SceneCenter(time.monotonic(), *configured))
        try:
            async for sub, msg in select(*handlers):
                if handlers[sub](msg):
                    bus.publish(FRAMES, Frames(time.monotonic(), state.tree()))
                    now = state.persisted()
                    if now is not None and now != saved:
                        self._save(ctx, store, {**now, "configured": configured})
                        saved = now
        finally:
            for sub in handlers:
                sub.close()

    @staticmethod
    def _restore(
        ctx: PluginContext, store: StateStore, state: CenterState, configured: list[float] | None
    ) -> dict[str, Any] | None:
        """The saved centre and depart point, back in ``state``; None if there are none,
        they cannot be read, or the config's centre has changed since they were saved."""
        try:
            saved = store.load_json(STATE_NAME)
            if saved is None:
                return None
            if configured is not None and saved.get("configured") != configured:
                ctx.log.info("the config's centre changed: the saved one is dropped")
                return None
            state.restore(saved)
        except (StateError, ValueError) as exc:
            ctx.log.warning("saved centre unusable: starting without it", error=str(exc))
            return None
        ctx.log.info("centre restored", center=list(state.center or ()))
        return state.persisted()

    @staticmethod
    def _save(ctx: PluginContext, store: StateStore, value: dict[str, Any]) -> None:
        try:
            store.save_json(STATE_NAME, value)
        except OSError as exc:
            ctx.log.warning("cannot save the centre", error=str(exc))
