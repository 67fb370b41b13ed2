"""The record plugin: a scripted run read back with the ``mcap`` reader."""

from __future__ import annotations

import asyncio
import json
import random
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import structlog
from mcap.reader import make_reader

from robotd.config import ConfigError, RobotConfig
from robotd.plugins import PluginContext, load_plugin
from robotd.record.codec import to_jsonable
from robotd.record.logs import forward_to_recorders
from robotd.record.plugin import CONFIG_ATTACHMENT, METADATA_NAME, RecordPlugin
from robotd.record.reader import read_config, read_messages
from robotd.record.sink import KNOWN_TOPICS
from tests._record_data import drive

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
