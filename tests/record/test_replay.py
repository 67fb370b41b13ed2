"""Replay: recorded scans and odometry back through a SLAM plugin, lock-step and seeded.

The real SLAM (``robotd.slam.plugin:SlamPlugin``) is on another branch; these tests use a
small plugin with the same contract (consumes ``scan`` and ``odom``, publishes one ``pose``
per scan stamped with the scan's stamp, and a ``map`` now and then), which draws seeded
noise and works in a thread, so that both order and seed matter to its output.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from robotd import messages as m
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.plugins import Plugin, PluginContext, load_plugin
from robotd.record import replay as replay_mod
from robotd.record.plugin import RecordPlugin
from robotd.record.reader import read_config, read_messages
from robotd.record.replay import ReplayError, compare, replay, with_seed
from robotd.slam.plugin import SlamPlugin
from tests.record.support import SeededSlam, grid, odom, scan
from tests.slam.support_world import cast, loop_path, noisy_odometry, scan_angles


class ChattySlam(SeededSlam):
    """Also publishes a dead-reckoned status on every odometry message: answers that do not
    belong to the scan just fed must be skipped."""

    async def run(self, ctx: PluginContext) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(super().run(ctx))
            async for o in ctx.bus.subscribe(m.ODOM, "queue", maxsize=1000):
                ctx.bus.publish(m.SLAM_STATUS, m.SlamStatus(o.stamp, o.pose, False, 0, 0))


class BrokenSlam(Plugin):
    name = "slam"

    async def run(self, ctx: PluginContext) -> None:
        sub = ctx.bus.subscribe(m.SCAN)
        await sub.get()
        raise RuntimeError("scan matcher exploded")


class CountingMerge(Plugin):
    """Stands in for MergePlugin: one result per peer state, once a map of ours exists."""

    name = "merge"

    async def run(self, ctx: PluginContext) -> None:
        peers = ctx.bus.subscribe(m.PEER_STATE, "queue", maxsize=100)
        async for state in peers:
            ours = ctx.bus.latest(m.MAP)
            assert state.map is not None
            ctx.bus.publish(
                m.MERGE,
                m.MergeResult(
                    state.received,
                    ours is not None,
                    {state.name: 0.0},
                    {state.name: float(state.map.version)},
                    "similarity",
                    "test",
                    0.0,
                ),
            )


class ProcessMerge(Plugin):
    """Stands in for MergePlugin's use of ``ctx.in_process``: says which process is the
    parent of the worker it ran in."""

    name = "merge"

    async def run(self, ctx: PluginContext) -> None:
        peers = ctx.bus.subscribe(m.PEER_STATE, "queue", maxsize=100)
        async for state in peers:
            parent = await ctx.in_process(os.getppid)
            ctx.bus.publish(
                m.MERGE,
                m.MergeResult(state.received, False, {}, {}, "similarity", str(parent), 0.0),
            )


async def live_run(robot: RobotConfig, make_ctx: Callable[..., PluginContext]) -> list[Path]:
    """A 'field run': sensors, the seeded SLAM and the recorder on one bus."""
    recorder = RecordPlugin(robot)
    rctx = make_ctx(robot, "record")
    bus = rctx.bus
    poses = bus.subscribe(m.POSE, "queue", maxsize=1000)
    tasks = [
        asyncio.create_task(recorder.run(rctx), name="record"),
        asyncio.create_task(SeededSlam(robot).run(make_ctx(robot, "slam")), name="slam"),
    ]
    await recorder.subscribed.wait()
    rng = np.random.default_rng(5)
    for i in range(40):
        for k in range(9):  # odometry at 50 Hz, scans at 5.5 Hz, on clocks of their own
            bus.publish(m.ODOM, odom(9 * i + k, 0.18 * i - 0.0013 - 0.02 * (8 - k)))
            await asyncio.sleep(0)
        bus.publish(m.SCAN, scan(i, rng))
        await poses.get()
        if i % 10 == 5:
            state = m.PeerState(
                "nevers", 0.18 * i, i, (0.0, 0.0), Pose2D(), None, grid(0.18 * i, i, rng)
            )
            bus.publish(m.PEER_STATE, state)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    assert recorder.recorder is not None
    return recorder.recorder.files


@pytest.fixture
async def recording(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    tmp_path: Path,
) -> list[Path]:
    robot = robot_config(record={"directory": str(tmp_path / "rec")}, slam={"seed": 11})
    return await live_run(robot, make_ctx)


async def test_replay_reproduces_the_recorded_trajectory(recording: list[Path]) -> None:
    robot = read_config(recording[0])
    assert robot.slam.seed == 11
    result = await replay(read_messages(recording), robot, SeededSlam, None)
    assert result.scans == 40
    diff = compare(result.trajectory, result.recorded)
    assert diff.matched == 40
    # Lock-step feeding gives the plugin exactly the inputs it had live: the stated
    # tolerance is zero (bit-identical floats) for a plugin that is a function of its inputs.
    assert diff.max_translation == 0.0
    assert diff.max_rotation == 0.0
    assert result.final_map is not None
    assert result.final_map.version == 40


async def test_poses_answering_older_inputs_are_skipped(recording: list[Path]) -> None:
    robot = read_config(recording[0])
    plain = await replay(read_messages(recording), robot, SeededSlam, None)
    chatty = await replay(read_messages(recording), robot, ChattySlam, None)
    assert chatty.trajectory == plain.trajectory


async def test_replay_is_deterministic_for_a_seed(recording: list[Path], tmp_path: Path) -> None:
    robot = read_config(recording[0])

    async def run(seed: int) -> list[tuple[float, Pose2D]]:
        r = replay_mod.with_seed(robot, seed, tmp_path / "state")
        return (await replay(read_messages(recording), r, SeededSlam, None)).trajectory

    a, b, c = await run(3), await run(3), await run(4)
    assert a == b
    assert a != c
    assert [s for s, _ in a] == [s for s, _ in c]


async def test_replay_with_merge_only_feeds_recorded_maps_and_peers(
    recording: list[Path],
) -> None:
    robot = read_config(recording[0])
    result = await replay(read_messages(recording), robot, None, CountingMerge)
    assert result.scans == 0
    assert len(result.merges) == 4
    # peer states came at scans 5, 15, 25, 35; our first map at scan 10: fed in bus order
    assert [r.accepted for r in result.merges] == [False, True, True, True]
    assert result.unanswered == 0


async def test_replay_never_forks_itself_for_process_work(recording: list[Path]) -> None:
    """Merging runs in a process pool; a fork of the replay (which holds SLAM's and the
    loop's threads) can deadlock, so the pool's workers come from a fork server."""
    robot = read_config(recording[0])
    result = await replay(read_messages(recording), robot, SeededSlam, ProcessMerge)
    assert len(result.merges) == 4
    parents = {r.order for r in result.merges}
    assert all(p.isdigit() for p in parents)
    assert str(os.getpid()) not in parents


async def test_a_plugin_that_dies_stops_the_replay(recording: list[Path]) -> None:
    robot = read_config(recording[0])
    with pytest.raises(ReplayError, match="exploded"):
        await replay(read_messages(recording), robot, BrokenSlam, None)


def test_cli_writes_trajectory_map_and_summary(
    recording: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plugins = {"slam": SeededSlam, "merge": CountingMerge}
    monkeypatch.setattr(replay_mod, "load_plugin", plugins.__getitem__)
    parser = argparse.ArgumentParser()
    replay_mod.configure_parser(parser)
    out = tmp_path / "out"
    args = parser.parse_args([*map(str, recording), "--slam", "--merge", "--out", str(out)])
    assert replay_mod.main(args) == 0
    text = (out / "trajectory.txt").read_text()
    rows = [tuple(map(float, line.split())) for line in text.splitlines()]
    live = [r.msg for r in read_messages(recording, ["pose"])]
    assert rows == [(p.stamp, p.pose.x, p.pose.y, p.pose.theta) for p in live]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["matched_poses"] == 40
    assert summary["max_translation_m"] == 0.0
    assert summary["merges"] == 4
    pgm = (out / "map.pgm").read_bytes()
    assert pgm.startswith(b"P5\n80 60\n255\n")
    assert len(pgm) == len(b"P5\n80 60\n255\n") + 80 * 60
    assert "resolution: 0.05" in (out / "map.yaml").read_text()
    assert len((out / "merges.jsonl").read_text().splitlines()) == 4


def test_cli_needs_a_mode(recording: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    replay_mod.configure_parser(parser)
    assert replay_mod.main(parser.parse_args([str(recording[0])])) == 2
    assert "--slam" in capsys.readouterr().err


def test_cli_rejects_a_file_that_is_not_a_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 10)
    parser = argparse.ArgumentParser()
    replay_mod.configure_parser(parser)
    assert replay_mod.main(parser.parse_args([str(bogus), "--slam"])) == 1
    assert "x.mcap" in capsys.readouterr().err


@pytest.mark.timeout(300)
async def test_replay_through_the_real_slam_reproduces_the_live_run(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    tmp_path: Path,
) -> None:
    """The SLAM plugin itself, live then replayed: with every scan processed live (we wait
    for each answer), the replay reproduces the live trajectory exactly (tolerance 0)."""
    robot = robot_config(
        record={"directory": str(tmp_path / "rec")},
        slam={
            "particles": 4,
            "linearUpdate": 0.0,
            "angularUpdate": 0.0,
            "maxUrange": 10.0,
            "map_update_interval": 0.2,
            "seed": 3,
        },
    )
    recorder = RecordPlugin(robot)
    rctx = make_ctx(robot, "record")
    bus = rctx.bus
    statuses = bus.subscribe(m.SLAM_STATUS, "queue", maxsize=1000)
    tasks = [
        asyncio.create_task(recorder.run(rctx), name="record"),
        asyncio.create_task(SlamPlugin(robot).run(make_ctx(robot, "slam")), name="slam"),
    ]
    truth = loop_path(40)[:16]
    odometry = noisy_odometry(truth, seed=2)
    angles = scan_angles(180)
    try:
        await recorder.subscribed.wait()
        for k, (true_pose, odo) in enumerate(zip(truth, odometry, strict=True)):
            stamp = 100.0 + 0.2 * k
            bus.publish(m.ODOM, m.Odometry(stamp, Pose2D(*odo.tolist()), 0.0, 0.0))
            await asyncio.sleep(0)  # the devices publish from callbacks of their own
            ranges = cast(true_pose, angles)
            bus.publish(
                m.SCAN,
                m.Scan(stamp, angles, ranges, ranges > 0, np.full(180, 47, np.uint8), 0.1, 12, 0.2),
            )
            async with asyncio.timeout(240 if k == 0 else 20):
                while (await statuses.get()).stamp < stamp:
                    pass
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    assert recorder.recorder is not None
    files = recorder.recorder.files
    # Its own state, as the CLI gives it: the live run's saved map would be restored.
    replayed = with_seed(read_config(files[0]), None, tmp_path / "replay-state")
    result = await replay(read_messages(files), replayed, load_plugin("slam"), None)
    assert result.scans == len(truth)
    diff = compare(result.trajectory, result.recorded)
    assert diff.matched == len(truth)
    assert diff.max_translation == 0.0
    assert diff.max_rotation == 0.0
