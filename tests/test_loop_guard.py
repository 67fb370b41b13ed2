"""The suite's guard against a blocked event loop (tests/conftest.py), run on tests of its
own: computing on the loop fails; being preempted, waiting or the garbage collector's pass
does not."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

INNER = """
import asyncio
import gc
import threading
import time


def spin(seconds):
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


async def test_computes_on_the_loop():
    spin(0.7)


async def test_blocks_the_loop_by_the_clock():
    time.sleep(2.2)


async def test_waits_and_lets_a_thread_compute():
    worker = threading.Thread(target=spin, args=(0.6,))
    worker.start()
    await asyncio.sleep(0.7)
    await asyncio.to_thread(worker.join)


async def test_the_collector_takes_long_on_the_loop():
    # a callback of the collector's that spins stands in for a full pass over a large heap
    def slow_pass(phase, info):
        if phase == "start":
            spin(0.7)

    gc.callbacks.append(slow_pass)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(slow_pass)


async def test_short_computations_between_awaits():
    for _ in range(5):
        spin(0.1)
        await asyncio.sleep(0)
"""


def test_the_guard_fails_a_loop_that_computes_or_blocks(pytester: pytest.Pytester) -> None:
    pytester.makeconftest((Path(__file__).parent / "conftest.py").read_text())
    pytester.makeini(
        "[pytest]\nasyncio_mode = auto\nasyncio_default_fixture_loop_scope = function\n"
    )
    pytester.makepyfile(test_inner=INNER)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=5, errors=2)  # the calls pass; the guard fails two at teardown
    result.stdout.fnmatch_lines(
        [
            "*ERROR at teardown of test_computes_on_the_loop*",
            "*ERROR at teardown of test_blocks_the_loop_by_the_clock*",
        ]
    )
    assert result.stdout.str().count("event loop blocked") >= 2
