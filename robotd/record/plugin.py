"""The recording package's plugins: ``record`` (MCAP files, :mod:`robotd.record.recorder`)
and ``live`` (a Foxglove WebSocket server showing the robot as it runs).

Open Foxglove or Lichtblick, connect to ``ws://HOST:PORT`` (``live.host``/``live.port``,
loopback by default) and add a 3D panel: the map (``/map``, colour by ``shade``), scans,
the frame tree (``/tf``), the pose and the peers' maps and poses appear as recorded ones
do. ``live`` is not in the default pipeline: add it to ``pipeline`` to serve. Its
conversions are the recorder's (:class:`~robotd.record.sink.ChannelWriter`); exact JSON
is sent only for topics without a Foxglove schema. A client that connects late sees each
topic from its next message on (the map within ``slam.map_update_interval``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as dt
import itertools
from typing import Any

import foxglove

from robotd.config import RobotConfig
from robotd.log import Throttle
from robotd.plugins import Plugin, PluginContext
from robotd.record import logs
from robotd.record.config import LiveConfig, RecordConfig
from robotd.record.convert import epoch_offset
from robotd.record.recorder import Recorder, check_topics
from robotd.record.sink import (
    KNOWN_TOPICS,
    ChannelWriter,
    LogItem,
    SinkWorker,
    drain,
    forward,
)

STOP_TIMEOUT_S = 30.0


LIVE_STOP_TIMEOUT_S = 10.0
REPORT_PERIOD_S = 10.0


DROPS_LOG_PERIOD_S = 60.0


class RecordPlugin(Plugin[RecordConfig]):
    """MCAP recording of the topics ``record.topics`` names, written in a thread.

    Reads every topic it records. Publishes nothing.
    """

    name = "record"
    section = "record"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        check_topics(self.config.topics)
        self.recorder: Recorder | None = None
        self.worker: SinkWorker | None = None
        self.subscribed = asyncio.Event()
        """Set once the plugin listens to its topics (what it records from then on)."""

    async def run(self, ctx: PluginContext) -> None:
        started = dt.datetime.now(dt.UTC)
        seq = itertools.count(1)
        recorder = self.recorder = Recorder(self.robot, epoch_offset(), started, ctx.log)
        worker = self.worker = SinkWorker(
            recorder.handle,
            self.config.queue_size,
            idle=recorder.flush_if_due,
            idle_s=self.config.flush_s / 4,
        )
        subs = [
            ctx.bus.subscribe(
                KNOWN_TOPICS[name], "queue", maxsize=256, name="record", replay_latest=True
            )
            for name in self.config.topics
        ]
        self.subscribed.set()

        def on_log(event: Any, method: str, epoch: float) -> None:
            worker.submit(LogItem(event, method, epoch))

        executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="record")
        job = asyncio.get_running_loop().run_in_executor(executor, recorder.work, worker)
        logs.attach(on_log)
        ctx.log.info("recording", directory=str(recorder.directory), topics=self.config.topics)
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
        """Say when the writer thread falls behind and drops messages: the first drops within
        ``REPORT_PERIOD_S``, then one line a minute while it goes on."""
        reported = 0
        throttle = Throttle(DROPS_LOG_PERIOD_S)
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            if worker.drops > reported and throttle.allow() is not None:
                ctx.log.warning(
                    "recorder falling behind: messages dropped",
                    dropped=worker.drops - reported,
                    pending=worker.pending(),
                    file=str(recorder.path),
                )
                reported = worker.drops


class LivePlugin(Plugin[LiveConfig]):
    """The Foxglove WebSocket server, run in a thread of its own.

    Reads every topic ``live.topics`` names. Publishes nothing.
    """

    name = "live"
    section = "live"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        check_topics(self.config.topics)
        self.server: Any = None
        self.listening = asyncio.Event()

    @property
    def port(self) -> int:
        """The port the server listens on (once ``listening`` is set: serving and subscribed)."""
        if self.server is None:
            raise RuntimeError("the live server is not running")
        return int(self.server.port)

    async def run(self, ctx: PluginContext) -> None:
        context = foxglove.Context()
        writer = ChannelWriter(context, epoch_offset(), exact=frozenset())
        worker = SinkWorker(writer.write, self.config.queue_size)
        seq = itertools.count(1)
        executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="live")
        loop = asyncio.get_running_loop()
        self.server = await loop.run_in_executor(executor, self._start, context)
        ctx.log.info("live view", url=f"ws://{self.config.host}:{self.port}")
        subs = [
            ctx.bus.subscribe(KNOWN_TOPICS[n], "queue", maxsize=64, name="live", replay_latest=True)
            for n in self.config.topics
        ]
        self.listening.set()

        def on_log(event: Any, method: str, epoch: float) -> None:
            worker.submit(LogItem(event, method, epoch))

        job = loop.run_in_executor(executor, worker.run)
        logs.attach(on_log)
        try:
            async with asyncio.TaskGroup() as tg:
                for sub in subs:
                    tg.create_task(forward(sub, worker, seq), name=f"live:{sub.topic.name}")
                tg.create_task(self._watch(job), name="live:writer")
        finally:
            logs.detach(on_log)
            drain(subs, worker, seq)
            worker.stop()
            try:
                async with asyncio.timeout(LIVE_STOP_TIMEOUT_S):
                    await asyncio.shield(job)
                    await asyncio.shield(loop.run_in_executor(executor, self.server.stop))
            finally:
                executor.shutdown(wait=False)
                self.listening.clear()

    def _start(self, context: foxglove.Context) -> Any:
        return foxglove.start_server(
            name=f"robotd {self.robot.name}",
            host=self.config.host,
            port=self.config.port,
            context=context,
        )

    @staticmethod
    async def _watch(job: asyncio.Future[None]) -> None:
        await asyncio.shield(job)
        raise RuntimeError("the live server's writer thread ended on its own")
