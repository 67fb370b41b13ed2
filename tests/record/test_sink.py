"""The channel writer shared by record and live, the worker queue and the log tap."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import structlog
from mcap.reader import make_reader

from robotd import messages as m
from robotd.frames import FrameTree, Pose2D
from robotd.record import logs
from robotd.record.sink import BusItem, ChannelWriter, Item, LogItem, SinkWorker


def write_all(path: Path, items: list[Item], exact: frozenset[str] | None = None) -> dict[str, int]:
    ctx = foxglove.Context()
    writer = ChannelWriter(ctx, 1e9, exact)
    with foxglove.open_mcap(path, context=ctx):
        for item in items:
            writer.write(item)
    with path.open("rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None
    assert s.statistics is not None
    return {s.channels[i].topic: n for i, n in s.statistics.channel_message_counts.items()}


def test_frame_tree_with_base_link_takes_over_the_pose_transform(tmp_path: Path) -> None:
    pose = m.PoseStamped(1.0, Pose2D(1.0, 0.0, 0.0))
    tree = (
        FrameTree().with_edge("map", "center", Pose2D()).with_edge("center", "base_link", Pose2D())
    )
    items: list[Item] = [
        BusItem(1, "pose", pose, 1.0),
        BusItem(2, "pose", pose, 1.1),
        BusItem(3, "frames", m.Frames(1.2, tree), 1.2),
        BusItem(4, "pose", pose, 1.3),  # base_link now comes from the tree alone
    ]
    counts = write_all(tmp_path / "a.mcap", items)
    assert counts["/tf"] == 3
    assert counts["/pose"] == 3


def test_live_writer_sends_exact_json_only_where_no_schema_exists(tmp_path: Path) -> None:
    scan = m.Scan(1.0, np.zeros(3), np.ones(3), np.ones(3, bool), np.zeros(3, np.uint8), 0, 9, 0.1)
    items: list[Item] = [
        BusItem(1, "scan", scan, 1.0),
        BusItem(2, "nav_status", m.NavStatus(1.0, m.NavState.IDLE), 1.0),
        LogItem({"event": "hi", "level": "info"}, "info", 1e9),
    ]
    counts = write_all(tmp_path / "a.mcap", items, exact=frozenset())
    assert counts == {"/scan": 1, "/robotd/nav_status": 1, "/log": 1}


def test_worker_drops_the_oldest_when_full_and_counts() -> None:
    seen: list[int] = []

    def handle(item: Item) -> None:
        assert isinstance(item, BusItem)
        seen.append(item.seq)

    worker = SinkWorker(handle, maxsize=4)
    for seq in range(10):
        worker.submit(BusItem(seq, "odom", None, 0.0))
    worker.stop()  # the stop marker pushes one more out
    worker.run()
    assert worker.drops == 7
    assert seen == [7, 8, 9]


def test_log_tap_forwards_from_any_thread_until_detached() -> None:
    got: list[tuple[dict[str, Any], str]] = []

    def target(event: Any, method: str, epoch: float) -> None:
        got.append((dict(event), method))

    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            logs.forward_to_recorders,
            structlog.processors.KeyValueRenderer(),
        ],
        logger_factory=structlog.ReturnLoggerFactory(),
    )
    try:
        log = structlog.get_logger().bind(plugin="nav")
        log.info("before")
        logs.attach(target)
        log.warning("blocked", reason="bumper")
        t = threading.Thread(target=lambda: log.error("from a thread"))
        t.start()
        t.join()
        logs.detach(target)
        log.info("after")
    finally:
        structlog.reset_defaults()
    assert [(e["event"], m) for e, m in got] == [("blocked", "warning"), ("from a thread", "error")]
    assert got[0][0]["plugin"] == "nav"
    assert got[0][0]["reason"] == "bumper"
