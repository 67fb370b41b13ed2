"""The ``live`` plugin: a Foxglove WebSocket server showing the robot as it runs.

Open Foxglove or Lichtblick, connect to ``ws://HOST:PORT`` (``live.host``/``live.port``,
loopback by default) and add a 3D panel: the map (``/map``, colour by ``shade``), scans,
the frame tree (``/tf``), the pose and the peers' maps and poses appear as recorded ones
do. Not in the default pipeline: add ``live`` to ``pipeline`` to serve.

The conversions are the recorder's (:class:`~robotd.record.sink.ChannelWriter`); exact JSON
is sent only for topics without a Foxglove schema. A client that connects late sees each
topic from its next message on (the map within ``slam.map_update_interval``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import itertools
from typing import Any

import foxglove

from robotd.config import RobotConfig
from robotd.plugins import Plugin, PluginContext
from robotd.record import logs
from robotd.record.config import LiveConfig
from robotd.record.convert import epoch_offset
from robotd.record.plugin import check_topics
from robotd.record.sink import KNOWN_TOPICS, ChannelWriter, LogItem, SinkWorker, drain, forward

STOP_TIMEOUT_S = 10.0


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
                async with asyncio.timeout(STOP_TIMEOUT_S):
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
