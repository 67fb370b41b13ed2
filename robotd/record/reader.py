"""Reading a recording back: the robot's config and the exact bus messages, in bus order.

Only the ``/robotd/<topic>`` JSON channels are decoded (the Foxglove channels are for
viewing). A run rotated into several files is read as one: files are ordered by their first
message, messages by ``seq``, the order the recorder received them in.

Every file is read by streaming, front to back, never by seeking to its summary: a daemon
killed with SIGKILL (or a power cut) leaves a file without summary and footer, often with
a chunk cut off in the middle, and such a file must still give back everything before the
cut. The recorder writes its chunks out at least every ``record.flush_s``, so that is all
a kill loses. How each file ended is kept in :attr:`MessageStream.files`; the callers say
what was recovered (:func:`describe_damage`).
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import yaml
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message
from mcap.stream_reader import StreamReader

from robotd.config import RobotConfig, parse_config
from robotd.record.codec import CodecError, decode
from robotd.record.recorder import CONFIG_ATTACHMENT
from robotd.record.sink import EXACT_PREFIX, KNOWN_TOPICS

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    """A file that is not a robotd recording, or one damaged where no recovery helps."""


@dataclass(frozen=True, slots=True)
class Recorded:
    seq: int
    topic: str
    recv: float
    msg: Any


@dataclass
class FileRead:
    """How reading one file went: whole, or cut off and how much of it came back."""

    path: Path
    size: int
    """Bytes in the file."""
    read_bytes: int = 0
    """Bytes up to the end of the last record read whole."""
    messages: int = 0
    """Exact messages read (of the topics asked for)."""
    first_recv: float | None = None
    last_recv: float | None = None
    """Delivery times (robot monotonic seconds) of the first and last message read."""
    complete: bool = False
    """Read up to its footer: the recorder closed it."""
    problem: str = ""
    """Why reading stopped before the footer: ``not closed (cut off ...)`` for a file whose
    writer was killed, ``damaged after byte N (...)`` for bytes that do not parse."""

    def describe(self) -> str:
        """One line saying what was recovered from a file not read to its end."""
        if self.complete:
            return f"{self.path.name}: complete, {self.messages} messages"
        span = (
            ""
            if self.first_recv is None or self.last_recv is None
            else f" covering {self.last_recv - self.first_recv:.1f} s"
        )
        lost = self.size - self.read_bytes
        return (
            f"{self.path.name}: {self.problem}; recovered {self.messages} "
            f"messages{span} from {self.read_bytes} of {self.size} bytes "
            f"({lost} unreadable at the end)"
        )


def describe_damage(files: Sequence[FileRead]) -> list[str]:
    """One line per file that was not read to its end (none for a clean recording)."""
    return [f.describe() for f in files if not f.complete]


class _WholeReads:
    """A file whose reads return all the bytes asked for or raise ``EndOfFile``.

    The mcap parser takes a short read at the end of a cut-off file for data and fails
    later in all sorts of ways; failing on the short read itself names the cut exactly.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.offset = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.offset += len(data)
        if n >= 0 and len(data) < n:
            raise EndOfFile(f"cut off at byte {self.offset}: {n - len(data)} bytes missing")
        return data


def _records(path: Path, status: FileRead) -> Iterator[Any]:
    """The file's records in file order, up to its footer or up to where it is cut off or
    damaged; ``status`` says which, and how far the last whole record reached."""
    try:
        f = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    with f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if MAGIC.startswith(head):  # empty, or cut off inside the magic
                status.problem = "not closed (cut off before its first record)"
                return
            raise RecordingError(f"{path}: cannot read: not an MCAP file")
        f.seek(0)
        source = _WholeReads(f)
        # no record can be longer than the file: a damaged length fails here, not in malloc
        records = StreamReader(
            source,  # type: ignore[arg-type]
            validate_crcs=True,
            record_size_limit=max(status.size, 1),
        ).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            # A third-party parser on damaged bytes: anything it raises ends the file here.
            except Exception as exc:  # noqa: BLE001
                status.problem = _problem(exc, status.read_bytes)
                return
            status.read_bytes = source.offset
            if isinstance(record, Footer):
                status.complete = True
            yield record


def _problem(exc: BaseException, offset: int) -> str:
    # The writer starts a chunk with a placeholder length it fills in when the chunk is
    # done: an unfinished chunk claims more bytes than the file has.
    if isinstance(exc, EndOfFile | RecordLengthLimitExceeded):
        return f"not closed (cut off in the record after byte {offset})"
    return f"damaged after byte {offset} ({type(exc).__name__}: {str(exc)[:120]})"


def read_config(path: Path) -> RobotConfig:
    """The config the robot ran with, from the file's ``robotd.yaml`` attachment."""
    status = FileRead(path, _size(path))
    for record in _records(path, status):
        if isinstance(record, Attachment) and record.name == CONFIG_ATTACHMENT:
            data = yaml.safe_load(record.data)
            return parse_config(data, f"{path}:{CONFIG_ATTACHMENT}", environ={})
    where = f" ({status.problem})" if status.problem else ""
    raise RecordingError(
        f"{path}: no {CONFIG_ATTACHMENT} attachment{where} (not a robotd recording?)"
    )


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None


def _summary_count(path: Path, topic: str) -> int | None:
    """The count from a closed file's statistics; None when it has none to read."""
    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, OSError, EOFError, ValueError):
        return None
    if summary is None or summary.statistics is None:
        return None
    ids = [c.id for c in summary.channels.values() if c.topic == EXACT_PREFIX + topic]
    return sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)


def count_messages(paths: Sequence[Path], topic: str) -> int:
    """How many exact messages of ``topic`` the files hold: from a closed file's summary,
    by streaming through one that was not closed."""
    total = 0
    wanted = EXACT_PREFIX + topic
    for path in paths:
        count = _summary_count(path, topic)
        if count is None:
            count, ids = 0, set()
            for record in _records(path, FileRead(path, _size(path))):
                if isinstance(record, Channel) and record.topic == wanted:
                    ids.add(record.id)
                elif isinstance(record, Message) and record.channel_id in ids:
                    count += 1
        total += count
    return total


def _iter_file(path: Path, topics: Collection[str] | None, status: FileRead) -> Iterator[Recorded]:
    wanted = None if topics is None else {EXACT_PREFIX + t for t in topics}
    channels: dict[int, str] = {}
    last_map: dict[str, Any] = {}
    for record in _records(path, status):
        if isinstance(record, Channel):
            topic = record.topic
            if topic.startswith(EXACT_PREFIX) and (wanted is None or topic in wanted):
                bus_topic = topic[len(EXACT_PREFIX) :]
                if bus_topic in KNOWN_TOPICS:
                    channels[record.id] = bus_topic
            continue
        if not isinstance(record, Message):
            continue
        name = channels.get(record.channel_id)
        if name is None:
            continue
        try:
            doc = json.loads(record.data)
            msg = decode(KNOWN_TOPICS[name].type, doc["msg"])
            seq, recv = int(doc["seq"]), float(doc["recv"])
        except (ValueError, KeyError, TypeError, CodecError) as exc:
            raise RecordingError(
                f"{path}: {EXACT_PREFIX}{name} at log time {record.log_time}: {exc}"
            ) from None
        if name == "peer_state":
            if doc.get("map_unchanged"):
                msg = replace(msg, map=last_map.get(msg.name))
            elif msg.map is not None:
                last_map[msg.name] = msg.map
        status.messages += 1
        if status.first_recv is None:
            status.first_recv = recv
        status.last_recv = recv
        yield Recorded(seq, name, recv, msg)


def session_of(path: Path) -> str:
    """The daemon run a file belongs to: its name without the rotation index. The recorder
    names files ``<robot>-<start, UTC>[.n]-<index>.mcap``, so sessions sort as they started
    and each has its own bus sequence (a restart starts again at 1)."""
    head, sep, index = path.stem.rpartition("-")
    return head if sep and index.isdigit() else path.stem


def _first_seq(path: Path) -> int:
    for rec in _iter_file(path, None, FileRead(path, _size(path))):
        return rec.seq
    return -1


@dataclass
class MessageStream(Iterator[Recorded]):
    """The messages of one run, in bus order; :attr:`files` fills in as files are read."""

    paths: Sequence[Path]
    topics: Collection[str] | None = None
    files: list[FileRead] = field(default_factory=list)
    """How each file read so far ended (complete, or cut off and where)."""
    _messages: Iterator[Recorded] | None = field(default=None, init=False, repr=False)

    def __iter__(self) -> MessageStream:
        return self

    def __next__(self) -> Recorded:
        if self._messages is None:
            self._messages = self._generate()
        return next(self._messages)

    def _generate(self) -> Iterator[Recorded]:
        ordered = sorted(self.paths, key=lambda p: (session_of(p), _first_seq(p)))
        session, last = None, 0
        for path in ordered:
            if session_of(path) != session:  # a restarted daemon counts from 1 again
                session, last = session_of(path), 0
            status = FileRead(path, _size(path))
            self.files.append(status)
            for rec in _iter_file(path, self.topics, status):
                if rec.seq <= last:
                    raise RecordingError(f"{path}: message {rec.seq} out of order (after {last})")
                last = rec.seq
                yield rec

    def damage(self) -> list[str]:
        """What was recovered from files that were not closed (see :func:`describe_damage`)."""
        return describe_damage(self.files)


def read_messages(paths: Sequence[Path], topics: Collection[str] | None = None) -> MessageStream:
    """The recorded messages of ``topics`` (all if None) over files of one run, in bus order.

    File order is log time order, which is delivery order (the writer makes log times
    strictly increasing), so this streams without holding a run in memory. A file cut off
    by a crash gives what it holds up to the cut; ``.files`` / ``.damage()`` of the result
    say how much that was, once it has been read.
    """
    return MessageStream(paths, topics)
