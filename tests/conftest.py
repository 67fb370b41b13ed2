"""Shared fixtures: a plugin context on a fresh bus, and a guard against a blocked loop."""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.bus import Bus
from robotd.config import RobotConfig, parse_config
from robotd.plugins import PluginContext, get_logger

SLOW_CALLBACK_S = 0.5
"""Long enough that a worker thread holding the GIL on a cold start (first imports, first
compression) does not count; far shorter than any CPU job that belongs off the loop."""


class _SlowCallbacks(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if "took" in msg and "Executing" in msg:
            self.records.append(msg)


@pytest.fixture(autouse=True)
async def no_blocking_loop() -> AsyncIterator[None]:
    """Fail a test whose coroutines block the event loop for more than SLOW_CALLBACK_S.

    CPU work belongs in a thread or a process; asyncio's debug mode reports any callback
    that holds the loop longer than ``slow_callback_duration``, and this turns that into a
    failure.
    """
    loop = asyncio.get_running_loop()
    loop.set_debug(True)
    loop.slow_callback_duration = SLOW_CALLBACK_S
    handler = _SlowCallbacks()
    logger = logging.getLogger("asyncio")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
    if handler.records:
        pytest.fail("event loop blocked:\n" + "\n".join(handler.records))


@pytest.fixture
def robot_config(tmp_path: Path) -> Callable[..., RobotConfig]:
    """Build a RobotConfig from keyword sections, with state_dir in a temp folder."""

    def make(**sections: Any) -> RobotConfig:
        data: dict[str, Any] = {"name": "lyon", "state_dir": str(tmp_path / "state")}
        data.update(sections)
        return parse_config(data, "<test>", environ={})

    return make


@pytest.fixture
def make_ctx() -> Iterator[Callable[..., PluginContext]]:
    """Create PluginContexts sharing one bus and one thread pool, as the daemon would."""
    threads = concurrent.futures.ThreadPoolExecutor(max_workers=2)
    processes: list[concurrent.futures.ProcessPoolExecutor] = []

    def process_pool() -> concurrent.futures.Executor:
        if not processes:
            processes.append(concurrent.futures.ProcessPoolExecutor(max_workers=1))
        return processes[0]

    bus = Bus()

    def make(
        robot: RobotConfig, name: str = "test", shared_bus: Bus | None = None
    ) -> PluginContext:
        return PluginContext(
            name=name,
            bus=shared_bus or bus,
            robot=robot,
            log=get_logger(name),
            threads=threads,
            processes=process_pool,
        )

    yield make
    threads.shutdown(wait=True, cancel_futures=True)
    for pool in processes:
        pool.shutdown(wait=True, cancel_futures=True)
