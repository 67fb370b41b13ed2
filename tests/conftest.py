"""Shared fixtures: a plugin context on a fresh bus, and a guard against a blocked loop."""

from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.bus import Bus
from robotd.config import RobotConfig, parse_config
from robotd.plugins import PluginContext, get_logger

SLOW_CALLBACK_CPU_S = 0.5
"""A callback that computes this long on the loop's thread holds up the 10 Hz controller
for five periods: CPU work belongs in a thread or a process. (Never stricter than the
clock's half second this guard used before; a numba kernel compiled on a cold cache in a
fresh checkout costs some tenths of a second.)"""
BLOCKED_S = 2.0
"""A callback that holds the loop this long by the clock, computing or not (a blocking
call). Shorter waits are not counted by the clock alone: on a loaded machine (CI runs two
suites on two cores) a callback is preempted for half a second now and then, which says
nothing about the code."""


@pytest.fixture(autouse=True)
async def no_blocking_loop(monkeypatch: pytest.MonkeyPatch) -> AsyncIterator[None]:
    """Fail a test whose callbacks compute on the event loop's thread for more than
    SLOW_CALLBACK_CPU_S, or hold the loop for more than BLOCKED_S by the clock.

    Every callback (task steps included) runs through ``Handle._run``; timing it with the
    thread's CPU clock tells a loop that computes from one that was merely preempted, or
    waited for the GIL behind a worker thread (neither costs this thread CPU time). The
    garbage collector's passes on the loop's thread are not the callback's work either: late
    in the suite the heap holds what a thousand tests left, and one full pass over it took
    0.55 s of CPU inside a callback that computes nothing (CI, Python 3.12 and 3.13).
    """
    loop = asyncio.get_running_loop()
    loop.set_debug(True)  # asyncio's other checks (e.g. calls from the wrong thread)
    loop.slow_callback_duration = BLOCKED_S
    blocked: list[str] = []
    run = asyncio.events.Handle._run
    collecting = CollectorClock(threading.get_ident())

    def timed(handle: asyncio.Handle) -> None:
        wall, cpu, collected = time.monotonic(), time.thread_time(), collecting.cpu_s
        run(handle)
        wall, cpu = time.monotonic() - wall, time.thread_time() - cpu
        collected = collecting.cpu_s - collected
        if cpu - collected > SLOW_CALLBACK_CPU_S or wall > BLOCKED_S:
            blocked.append(
                f"{handle!r} took {wall:.3f} s ({cpu:.3f} s of CPU, "
                f"{collected:.3f} s of it collecting garbage)"
            )

    monkeypatch.setattr(asyncio.events.Handle, "_run", timed)
    gc.callbacks.append(collecting.on_gc)
    try:
        yield
    finally:
        gc.callbacks.remove(collecting.on_gc)
    if blocked:
        pytest.fail("event loop blocked:\n" + "\n".join(blocked))


class CollectorClock:
    """The CPU time the garbage collector spends on one thread (``gc.callbacks`` run on the
    thread that collects)."""

    def __init__(self, thread: int) -> None:
        self.thread = thread
        self.cpu_s = 0.0
        self._started = 0.0

    def on_gc(self, phase: str, info: dict[str, int]) -> None:
        if threading.get_ident() != self.thread:
            return
        if phase == "start":
            self._started = time.thread_time()
        else:
            self.cpu_s += time.thread_time() - self._started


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
