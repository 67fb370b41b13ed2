"""The recorder behind the ``record`` plugin: the robot's topics and log lines to MCAP files,
rotated by size.

Each file opens with the robot's config (attachment ``robotd.yaml``) and a ``robotd``
metadata record, so a file on its own says which robot, which settings and which clock
offset produced it. Conversion and writing run on a thread of the plugin's own (the SDK
compresses chunks synchronously); the event loop only enqueues.

A robot runs for weeks and may be killed at any moment, so: the open chunk is written out
at least every ``record.flush_s`` (a SIGKILL loses about that much, and the reader
recovers the rest by streaming, :mod:`robotd.record.reader`), and before each file is
opened the oldest recordings are removed until everything fits in ``record.max_total_mb``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import yaml
from foxglove.mcap import MCAPWriteOptions

from robotd import __version__
from robotd.config import ConfigError, RobotConfig
from robotd.messages import OccupancyGrid
from robotd.record.sink import (
    KNOWN_TOPICS,
    ChannelWriter,
    Item,
    LogItem,
    SinkWorker,
)

CONFIG_ATTACHMENT = "robotd.yaml"


METADATA_NAME = "robotd"


MIN_CHUNK = 16 * 1024


MAX_CHUNK = 1024 * 1024


MB = 1024 * 1024


RECORDING_NAME = re.compile(r"^.+-\d{8}T\d{6}Z(\.\d+)?-\d{3}\.mcap$")
"""How the recorder names its files (``ROBOT-YYYYmmddTHHMMSSZ[.N]-NNN.mcap``): the only
files retention removes."""


def config_yaml(robot: RobotConfig) -> bytes:
    return yaml.safe_dump(robot.model_dump(mode="json", by_alias=True), sort_keys=False).encode()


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


@dataclass(frozen=True, slots=True)
class StoredFile:
    path: Path
    size: int
    mtime: float


def oldest_to_remove(files: Sequence[StoredFile], budget: int) -> list[StoredFile]:
    """The files to remove, oldest first (last written; then by name), so that the rest
    take at most ``budget`` bytes: the newest data is what a robot's owner wants."""
    total = sum(f.size for f in files)
    remove = []
    for f in sorted(files, key=lambda f: (f.mtime, f.path.name)):
        if total <= budget:
            break
        remove.append(f)
        total -= f.size
    return remove


def stored_recordings(directory: Path) -> list[StoredFile]:
    """The recorder's files in ``directory`` (named as it names them), with size and mtime."""
    out = []
    for path in directory.glob("*.mcap"):
        if not RECORDING_NAME.match(path.name):
            continue
        try:
            st = path.stat()
        except FileNotFoundError:  # removed meanwhile
            continue
        out.append(StoredFile(path, st.st_size, st.st_mtime))
    return out


class Recorder:
    """The MCAP files of one run (used by the writer thread only).

    Rotation: the SDK holds a chunk in memory until it reaches ``chunk_size`` or is flushed,
    so the file on disk lags the data. The recorder adds an estimate of what it wrote since
    the file last grew, and of the next message, and starts a new file before the sum would
    pass ``max_bytes``: files stay under the limit unless one message alone is larger.

    Flushing: a chunk is written out once its oldest message is ``flush_s`` old (checked
    after each message, and by the writer thread when it is idle, :meth:`flush_if_due`).
    Retention: :meth:`open` first removes the oldest recordings in the directory (this
    run's and earlier runs') until the others and one full file fit in ``max_total_bytes``.
    """

    def __init__(self, robot: RobotConfig, offset: float, started: dt.datetime, log: Any) -> None:
        self.robot = robot
        settings = robot.record
        self.directory = robot.resolve(settings.directory)
        self.max_bytes = int(settings.max_file_mb * MB)
        self.max_total_bytes = int(settings.max_total_mb * MB)
        self.flush_s = settings.flush_s
        self.chunk_size = max(MIN_CHUNK, min(MAX_CHUNK, self.max_bytes // 8))
        self.offset = offset
        self.started = started
        self.log = log
        self.context = foxglove.Context()
        self.channels = ChannelWriter(self.context, offset)
        self.files: list[Path] = []
        self.removed_files = 0
        self.removed_bytes = 0
        """Recordings removed to keep the total cap (since this recorder started)."""
        self._writer: Any = None
        self._config = config_yaml(robot)
        self._stem = f"{robot.name}-{started.strftime('%Y%m%dT%H%M%SZ')}"
        self._size = 0
        self._unflushed = 0
        self._messages = 0
        self._pending_since: float | None = None
        """When the oldest message not yet on disk was written (None: all are)."""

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

    def make_room(self) -> None:
        """Remove the oldest recordings until the rest and one full new file fit the cap;
        one log line per file removed."""
        stored = stored_recordings(self.directory)
        for f in oldest_to_remove(stored, self.max_total_bytes - self.max_bytes):
            try:
                f.path.unlink()
            except FileNotFoundError:
                continue
            except OSError as exc:  # the recording goes on; the cap is exceeded, say so
                self.log.warning("cannot remove an old recording", file=str(f.path), error=str(exc))
                continue
            self.removed_files += 1
            self.removed_bytes += f.size
            self.log.info(
                "recording removed to stay under the cap",
                file=f.path.name,
                mb=round(f.size / MB, 1),
                max_total_mb=self.robot.record.max_total_mb,
                removed=self.removed_files,
                removed_mb=round(self.removed_bytes / MB, 1),
            )

    def open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self.make_room()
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
        self._writer.flush()  # the config is on disk before the first message
        self.files.append(path)
        self.channels.new_file()
        self._size = path.stat().st_size
        self._unflushed = 0
        self._messages = 0
        self._pending_since = None

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def handle(self, item: Item) -> None:
        est = approx_size(item)
        if self._messages and self._size + self._unflushed + est >= self.max_bytes:
            self.close()
            self.open()
            self.log.info("recording rotated", file=str(self.files[-1]), index=len(self.files) - 1)
        now = time.monotonic()
        self.channels.write(item)
        self._messages += 1
        if self._pending_since is None:
            self._pending_since = now
        if not self.flush_if_due(now):
            self._grown(est)

    def flush_if_due(self, now: float | None = None) -> bool:
        """Write the open chunk out if its oldest message is ``flush_s`` old; True if so."""
        if self._pending_since is None or self._writer is None:
            return False
        if (time.monotonic() if now is None else now) - self._pending_since < self.flush_s:
            return False
        self._writer.flush()
        self._pending_since = None
        self._grown(0)
        return True

    def _grown(self, est: int) -> None:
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
