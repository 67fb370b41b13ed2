"""The ``record`` plugin: the robot's topics and log lines to MCAP files, rotated by size.

Each file opens with the robot's config (attachment ``robotd.yaml``) and a ``robotd``
metadata record, so a file on its own says which robot, which settings and which clock
offset produced it. Conversion and writing run on a thread of the plugin's own (the SDK
compresses chunks synchronously); the event loop only enqueues.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import datetime as dt
import itertools
import time
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import yaml
from foxglove.mcap import MCAPWriteOptions

from robotd import __version__
from robotd.config import ConfigError, RobotConfig
from robotd.messages import OccupancyGrid
from robotd.plugins import Plugin, PluginContext
from robotd.record import logs
from robotd.record.convert import epoch_offset
from robotd.record.sink import (
    KNOWN_TOPICS,
    ChannelWriter,
    Item,
    LogItem,
    SinkWorker,
    drain,
    forward,
)

CONFIG_ATTACHMENT = "robotd.yaml"
METADATA_NAME = "robotd"
MIN_CHUNK = 16 * 1024
MAX_CHUNK = 1024 * 1024
STOP_TIMEOUT_S = 30.0
REPORT_PERIOD_S = 10.0


def config_yaml(robot: RobotConfig) -> bytes:
    return yaml.safe_dump(robot.model_dump(mode="json"), sort_keys=False).encode()


def approx_size(item: Item) -> int:
    """Bytes an item adds to a file before compression, roughly: its arrays appear as
    Foxglove fields and as base64 in the exact channel (about 3.5 times their size)."""
    if isinstance(item, LogItem):
        return 256 + len(str(item.event))
    arrays = 0
    for f in dataclasses.fields(item.msg):
        value = getattr(item.msg, f.name)
        if isinstance(value, np.ndarray):
            arrays += value.nbytes
        elif isinstance(value, OccupancyGrid):
            arrays += value.data.nbytes
    return 512 + int(3.5 * arrays)


def check_topics(names: list[str]) -> None:
    unknown = [n for n in names if n not in KNOWN_TOPICS]
    if unknown:
        known = ", ".join(sorted(KNOWN_TOPICS))
        raise ConfigError([f"record.topics: unknown topics {unknown} (known: {known})"])


class Recorder:
    """The MCAP files of one run (used by the writer thread only).

    Rotation: the SDK holds a chunk in memory until it reaches ``chunk_size``, so the file
    on disk lags the data. The recorder adds an estimate of what it wrote since the file last
    grew, and of the next message, and starts a new file before the sum would pass
    ``max_bytes``: files stay under the limit unless one message alone is larger.
    """

    def __init__(self, robot: RobotConfig, offset: float, started: dt.datetime) -> None:
        self.robot = robot
        self.directory = robot.resolve(robot.record.directory)
        self.max_bytes = int(robot.record.max_file_mb * 1024 * 1024)
        self.chunk_size = max(MIN_CHUNK, min(MAX_CHUNK, self.max_bytes // 8))
        self.offset = offset
        self.started = started
        self.context = foxglove.Context()
        self.channels = ChannelWriter(self.context, offset)
        self.files: list[Path] = []
        self._writer: Any = None
        self._config = config_yaml(robot)
        self._stem = f"{robot.name}-{started.strftime('%Y%m%dT%H%M%SZ')}"
        self._size = 0
        self._unflushed = 0
        self._messages = 0

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def _next_path(self) -> Path:
        index = len(self.files)
        path = self.directory / f"{self._stem}-{index:03d}.mcap"
        n = 1
        while index == 0 and path.exists():  # two starts within one second
            n += 1
            self._stem = f"{self.robot.name}-{self.started.strftime('%Y%m%dT%H%M%SZ')}.{n}"
            path = self.directory / f"{self._stem}-{index:03d}.mcap"
        return path

    def open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self._next_path()
        # compression on this thread only: the netbook has two cores and SLAM needs them
        options = MCAPWriteOptions(chunk_size=self.chunk_size, profile="", compression_threads=0)
        self._writer = foxglove.open_mcap(path, context=self.context, writer_options=options)
        now_ns = time.time_ns()
        self._writer.attach(
            log_time=now_ns,
            create_time=now_ns,
            name=CONFIG_ATTACHMENT,
            media_type="application/yaml",
            data=self._config,
        )
        self._writer.write_metadata(
            METADATA_NAME,
            {
                "robot": self.robot.name,
                "robotd_version": __version__,
                "started": self.started.isoformat(),
                "file_index": str(len(self.files)),
                "epoch_offset": repr(self.offset),
            },
        )
        self.files.append(path)
        self.channels.new_file()
        self._size = path.stat().st_size
        self._unflushed = 0
        self._messages = 0

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def handle(self, item: Item) -> None:
        est = approx_size(item)
        if self._messages and self._size + self._unflushed + est >= self.max_bytes:
            self.close()
            self.open()
        self.channels.write(item)
        self._messages += 1
        size = self.files[-1].stat().st_size
        if size != self._size:  # a chunk went to disk
            self._size, self._unflushed = size, 0
        else:
            self._unflushed += est

    def work(self, worker: SinkWorker) -> None:
        """The writer thread: open, write until stopped, close (even on error)."""
        self.open()
        try:
            worker.run()
        finally:
            self.close()


class RecordPlugin(Plugin):
    name = "record"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.settings = robot.record
        check_topics(self.settings.topics)
        self.recorder: Recorder | None = None
        self.worker: SinkWorker | None = None
        self.subscribed = asyncio.Event()
        """Set once the plugin listens to its topics (what it records from then on)."""

    async def run(self, ctx: PluginContext) -> None:
        started = dt.datetime.now(dt.UTC)
        seq = itertools.count(1)
        recorder = self.recorder = Recorder(self.robot, epoch_offset(), started)
        worker = self.worker = SinkWorker(recorder.handle, self.settings.queue_size)
        subs = [
            ctx.bus.subscribe(
                KNOWN_TOPICS[name], "queue", maxsize=256, name="record", replay_latest=True
            )
            for name in self.settings.topics
        ]
        self.subscribed.set()

        def on_log(event: Any, method: str, epoch: float) -> None:
            worker.submit(LogItem(event, method, epoch))

        executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="record")
        job = asyncio.get_running_loop().run_in_executor(executor, recorder.work, worker)
        logs.attach(on_log)
        ctx.log.info("recording", directory=str(recorder.directory), topics=self.settings.topics)
        try:
            async with asyncio.TaskGroup() as tg:
                for sub in subs:
                    tg.create_task(forward(sub, worker, seq), name=f"record:{sub.topic.name}")
                tg.create_task(self._watch(job), name="record:writer")
                tg.create_task(self._report(ctx, recorder, worker), name="record:report")
        finally:
            logs.detach(on_log)
            drain(subs, worker, seq)
            worker.stop()
            try:
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    await asyncio.shield(job)
            finally:
                executor.shutdown(wait=False)
            ctx.log.info("recording closed", files=[str(p) for p in recorder.files])

    @staticmethod
    async def _watch(job: asyncio.Future[None]) -> None:
        await asyncio.shield(job)
        raise RuntimeError("the recorder thread ended on its own")

    @staticmethod
    async def _report(ctx: PluginContext, recorder: Recorder, worker: SinkWorker) -> None:
        """Say when the writer thread falls behind and drops messages."""
        reported = 0
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            if worker.drops > reported:
                ctx.log.warning(
                    "recorder falling behind: messages dropped",
                    dropped=worker.drops - reported,
                    pending=worker.pending(),
                    file=str(recorder.path),
                )
                reported = worker.drops
