"""The record plugin: a scripted run read back with the ``mcap`` reader."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
import structlog.testing
from mcap.reader import make_reader

from robotd.config import DEFAULT_PIPELINE, ConfigError, RobotConfig, load_config
from robotd.plugins import PluginContext, load_plugin
from robotd.record.codec import to_jsonable
from robotd.record.logs import forward_to_recorders
from robotd.record.plugin import RecordPlugin
from robotd.record.reader import read_config, read_messages
from robotd.record.recorder import (
    CONFIG_ATTACHMENT,
    MB,
    METADATA_NAME,
    Recorder,
    oldest_to_remove,
    stored_recordings,
)
from robotd.record.sink import KNOWN_TOPICS, BusItem, SinkWorker
from tests.record.support import ROOT, drive, scan

Ctx = Callable[..., PluginContext]


@pytest.fixture
def recorded_logs() -> Iterator[None]:
    """structlog set up as the daemon does, with the recorder's tap before the renderer."""
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            forward_to_recorders,
            structlog.dev.ConsoleRenderer(colors=False),
        ]
    )
    yield
    structlog.reset_defaults()


async def record(
    robot: RobotConfig, make_ctx: Ctx, scans: int = 60
) -> tuple[RecordPlugin, Counter[str]]:
    plugin = RecordPlugin(robot)
    ctx = make_ctx(robot, "record")
    task = asyncio.create_task(plugin.run(ctx), name="record")
    await plugin.subscribed.wait()
    sent = await drive(ctx.bus, scans)
    ctx.log.info("hello from the test", answer=42)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    return plugin, sent


def summary(path: Path) -> tuple[dict[str, tuple[str, str, str]], dict[str, int]]:
    with path.open("rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None
    assert s.statistics is not None
    channels = {
        c.topic: (c.message_encoding, s.schemas[c.schema_id].name, s.schemas[c.schema_id].encoding)
        for c in s.channels.values()
    }
    counts = {s.channels[i].topic: n for i, n in s.statistics.channel_message_counts.items()}
    return channels, counts


async def test_scripted_run_channels_schemas_and_counts(
    robot_config: Callable[..., RobotConfig], make_ctx: Ctx, tmp_path: Path, recorded_logs: None
) -> None:
    robot = robot_config(record={"directory": str(tmp_path / "rec")})
    plugin, sent = await record(robot, make_ctx)
    assert sum(sent.values()) > 300
    assert plugin.recorder is not None
    assert plugin.worker is not None
    assert plugin.worker.drops == 0
    [path] = plugin.recorder.files
    assert path.parent == tmp_path / "rec"
    assert path.name.startswith("lyon-")
    assert path.suffix == ".mcap"
    channels, counts = summary(path)

    proto = {
        "/scan": "foxglove.LaserScan",
        "/odom": "foxglove.Odometry",
        "/pose": "foxglove.PoseInFrame",
        "/tf": "foxglove.FrameTransforms",
        "/map": "foxglove.Grid",
        "/peers/nevers/pose": "foxglove.PoseInFrame",
        "/peers/nevers/map": "foxglove.Grid",
        "/log": "foxglove.Log",
    }
    for topic, schema in proto.items():
        assert channels[topic] == ("protobuf", schema, "protobuf"), topic
    exact = {
        "scan": "Scan",
        "odom": "Odometry",
        "pose": "PoseStamped",
        "map": "OccupancyGrid",
        "frames": "Frames",
        "center": "SceneCenter",
        "peer_state": "PeerState",
        "merge": "MergeResult",
        "nav_status": "NavStatus",
        "safety": "SafetyEvent",
    }
    for name, cls in exact.items():
        assert channels[f"/robotd/{name}"] == ("json", f"robotd.{cls}", "jsonschema")
        assert counts[f"/robotd/{name}"] == sent[name], name
    assert channels["/peers"][0] == "json"

    assert counts["/scan"] == sent["scan"] == 60
    assert counts["/odom"] == sent["odom"] == 240
    assert counts["/pose"] == sent["pose"]
    assert counts["/tf"] == sent["pose"] + sent["frames"]  # no base_link in FRAMES here
    assert counts["/map"] == sent["map"] == 3
    assert counts["/peers/nevers/map"] == counts["/peers"] == sent["peer_state"] == 4
    assert counts["/log"] >= 2


async def test_recording_reads_back_exactly(
    robot_config: Callable[..., RobotConfig], make_ctx: Ctx, tmp_path: Path, recorded_logs: None
) -> None:
    robot = robot_config(record={"directory": str(tmp_path / "rec")})
    plugin = RecordPlugin(robot)
    ctx = make_ctx(robot, "record")
    names = ("scan", "odom", "peer_state", "map")
    subs = {n: ctx.bus.subscribe(KNOWN_TOPICS[n], "queue", maxsize=10_000) for n in names}
    task = asyncio.create_task(plugin.run(ctx))
    await plugin.subscribed.wait()
    await drive(ctx.bus, 30)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert plugin.recorder is not None
    back = list(read_messages(plugin.recorder.files))
    assert [r.seq for r in back] == sorted(r.seq for r in back)
    for name, sub in subs.items():
        published = []
        while (msg := sub.get_nowait()) is not None:
            published.append(msg)
        got = [r.msg for r in back if r.topic == name]
        assert len(got) == len(published) > 0
        for a, b in zip(got, published, strict=True):
            assert json.dumps(to_jsonable(a)) == json.dumps(to_jsonable(b))  # bit-exact

    # log lines are in the file as foxglove.Log, with their key-value fields
    with plugin.recorder.files[0].open("rb") as f:
        logs = [msg.data for _, _, msg in make_reader(f).iter_messages(topics=["/log"])]
    assert any(b"recording" in data for data in logs)


async def test_rotation_by_size_and_config_in_every_file(
    robot_config: Callable[..., RobotConfig], make_ctx: Ctx, tmp_path: Path, recorded_logs: None
) -> None:
    robot = robot_config(record={"directory": str(tmp_path / "rec"), "max_file_mb": 0.1})
    plugin, sent = await record(robot, make_ctx)
    assert plugin.recorder is not None
    files = plugin.recorder.files
    # Reading the files back is test-side I/O: off the loop, like the recorder's own.
    await asyncio.to_thread(check_rotated_files, files, tmp_path, robot, sent)


def check_rotated_files(
    files: list[Path], tmp_path: Path, robot: RobotConfig, sent: dict[str, int]
) -> None:
    assert len(files) >= 3
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == [p.name for p in files]
    limit = 0.1 * 1024 * 1024
    for index, path in enumerate(files):
        # the data stays under the limit; the summary written on close comes on top
        assert path.stat().st_size <= limit + 16 * 1024, path
        with path.open("rb") as f:
            reader = make_reader(f)
            [att] = [a for a in reader.iter_attachments() if a.name == CONFIG_ATTACHMENT]
            assert att.media_type == "application/yaml"
            [meta] = [mt for mt in reader.iter_metadata() if mt.name == METADATA_NAME]
        assert meta.metadata["robot"] == "lyon"
        assert meta.metadata["file_index"] == str(index)
        assert read_config(path) == robot
    # files handed over in any order read back as one run, in bus order
    shuffled = list(files)
    random.Random(1).shuffle(shuffled)
    back = list(read_messages(shuffled, ["scan", "odom"]))
    assert Counter(r.topic for r in back) == {"scan": sent["scan"], "odom": sent["odom"]}
    seqs = [r.seq for r in back]
    assert seqs == sorted(seqs)
    stamps = [r.msg.stamp for r in back if r.topic == "scan"]
    assert stamps == sorted(stamps)


def test_unknown_topic_is_a_config_error(robot_config: Callable[..., RobotConfig]) -> None:
    with pytest.raises(ConfigError, match="scna"):
        RecordPlugin(robot_config(record={"topics": ["scan", "scna"]}))


def test_builtin_names_load() -> None:
    assert load_plugin("record") is RecordPlugin
    assert load_plugin("live").name == "live"


def stored(tmp_path: Path, name: str, size: int, age_s: float) -> Path:
    path = tmp_path / name
    path.write_bytes(b"\0" * size)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_oldest_recordings_are_removed_first_until_the_rest_fit(tmp_path: Path) -> None:
    files = [
        stored(tmp_path, "lyon-20240101T000000Z-000.mcap", 300, age_s=500),
        stored(tmp_path, "lyon-20240101T000000Z-001.mcap", 300, age_s=400),
        stored(tmp_path, "lyon-20240102T000000Z.2-000.mcap", 300, age_s=300),
        stored(tmp_path, "nevers-20240103T000000Z-000.mcap", 300, age_s=300),  # same mtime
        stored(tmp_path, "lyon-20240104T000000Z-000.mcap", 300, age_s=100),
    ]
    stored(tmp_path, "best-run-ever.mcap", 10_000, age_s=10_000)  # not the recorder's
    stored(tmp_path, "lyon-20240101T000000Z-000.txt", 10_000, age_s=10_000)
    found = stored_recordings(tmp_path)
    assert sorted(f.path for f in found) == sorted(files)
    remove = oldest_to_remove(found, 700)
    assert [f.path for f in remove] == files[:3]
    assert oldest_to_remove(found, 1500) == []
    assert [f.path for f in oldest_to_remove(found, 0)] == files


async def test_recording_keeps_under_the_total_cap_removing_the_oldest(
    robot_config: Callable[..., RobotConfig], make_ctx: Ctx, tmp_path: Path, recorded_logs: None
) -> None:
    directory = tmp_path / "rec"
    directory.mkdir()
    earlier = [
        stored(directory, f"lyon-20240101T00000{i}Z-000.mcap", 60_000, age_s=1000 - i)
        for i in range(4)
    ]
    foreign = stored(directory, "keep-me.mcap", 500_000, age_s=5000)
    cap_mb, file_mb = 0.35, 0.1
    robot = robot_config(
        record={"directory": str(directory), "max_file_mb": file_mb, "max_total_mb": cap_mb}
    )
    with structlog.testing.capture_logs() as logged:
        plugin, _ = await record(robot, make_ctx, scans=120)
    assert plugin.recorder is not None
    recorder = plugin.recorder
    assert len(recorder.files) >= 5
    left = {f.path for f in stored_recordings(directory)}
    assert not left & set(earlier)  # the earlier runs went first
    assert foreign.exists()
    assert recorder.files[-1] in left
    assert recorder.files[-2] in left
    gone = set(earlier) | (set(recorder.files) - left)
    assert recorder.removed_files == len(gone)
    total = sum(f.size for f in stored_recordings(directory))
    assert total <= cap_mb * MB + 16 * 1024  # the last file's summary, written on close
    removals = [e for e in logged if e["event"] == "recording removed to stay under the cap"]
    assert sorted(e["file"] for e in removals) == sorted(p.name for p in gone)
    assert [e["removed"] for e in removals] == list(range(1, len(gone) + 1))


def test_a_chunk_goes_to_disk_once_its_oldest_message_is_flush_s_old(
    robot_config: Callable[..., RobotConfig], tmp_path: Path
) -> None:
    robot = robot_config(record={"directory": str(tmp_path / "rec"), "flush_s": 5.0})
    recorder = Recorder(robot, 0.0, dt.datetime.now(dt.UTC), structlog.get_logger())
    recorder.open()
    try:
        rng = np.random.default_rng(0)
        for i in range(5):
            recorder.handle(BusItem(i + 1, "scan", scan(i, rng), float(i)))
        assert recorder.flush_if_due() is False  # the first is not 5 s old yet
        stream = read_messages(recorder.files)
        assert list(stream) == []
        assert "cut off" in stream.damage()[0]
        assert recorder.flush_if_due(time.monotonic() + 5.0) is True
        assert recorder.flush_if_due(time.monotonic() + 10.0) is False  # nothing new
        assert [r.seq for r in read_messages(recorder.files)] == [1, 2, 3, 4, 5]
    finally:
        recorder.close()
    stream = read_messages(recorder.files)
    assert len(list(stream)) == 5
    assert stream.damage() == []
    assert stream.files[0].complete


def test_the_idle_writer_thread_flushes() -> None:
    calls = threading.Semaphore(0)
    worker = SinkWorker(lambda item: None, idle=calls.release, idle_s=0.01)
    thread = threading.Thread(target=worker.run)
    thread.start()
    try:
        assert calls.acquire(timeout=30)
        assert calls.acquire(timeout=30)
    finally:
        worker.stop()
        thread.join()


@pytest.mark.parametrize(
    ("record", "message"),
    [
        ({"max_file_mb": 256, "max_total_mb": 400}, "must hold at least two files"),
        ({"flush_s": 0}, "greater than 0"),
        ({"flush_s": 60}, "less than or equal to 10"),
        ({"max_total_mb": float("inf")}, "finite number"),
        ({"max_file_mb": float("nan")}, "finite number"),
    ],
)
def test_record_settings_that_cannot_work_are_config_errors(
    robot_config: Callable[..., RobotConfig], record: dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        robot_config(record=record)


@pytest.mark.parametrize("name", ["lyon", "nevers", "auckland"])
def test_shipped_robots_record_under_a_cap(name: str) -> None:
    robot = load_config(ROOT / "configs" / f"{name}.yaml")
    # the default pipeline and the recorder: a plugin added to the default needs adding here
    assert robot.pipeline == [*DEFAULT_PIPELINE, "record"]
    record = robot.record
    assert record.max_total_mb >= 2 * record.max_file_mb
    assert record.flush_s <= 1.0  # a SIGKILL loses at most about this much


def test_a_restarted_daemons_recordings_read_as_one_run(
    robot_config: Callable[..., RobotConfig], tmp_path: Path
) -> None:
    """A daemon restarted by systemd (or the simulator's unit) records a new session whose
    bus sequence starts again at 1: the reader read the sessions by first sequence number,
    raised "out of order" and lost everything after the restart (the sim report of a fault
    run). Sessions are read in the order they started, each in its own sequence."""
    robot = robot_config(record={"directory": str(tmp_path / "rec")})
    rng = np.random.default_rng(0)
    files = []
    starts = [dt.datetime(2026, 12, 16, 21, 35, s, tzinfo=dt.UTC) for s in (24, 59)]
    for session, start in enumerate(starts):
        recorder = Recorder(robot, 0.0, start, structlog.get_logger())
        recorder.open()
        try:
            for i in range(4):
                stamp = 10.0 * session + i
                recorder.handle(BusItem(i + 1, "scan", scan(4 * session + i, rng), stamp))
        finally:
            recorder.close()
        files += recorder.files
    stream = read_messages(list(reversed(files)))
    back = list(stream)
    assert [r.seq for r in back] == [1, 2, 3, 4, 1, 2, 3, 4]
    assert [r.msg.stamp for r in back] == sorted(r.msg.stamp for r in back)
    assert stream.damage() == []
