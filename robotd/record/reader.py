"""Reading a recording back: the robot's config and the exact bus messages, in bus order.

Only the ``/robotd/<topic>`` JSON channels are decoded (the Foxglove channels are for
viewing). A run rotated into several files is read as one: files are ordered by their first
message, messages by ``seq``, the order the recorder received them in.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader

from robotd.config import RobotConfig, parse_config
from robotd.record.codec import CodecError, decode
from robotd.record.plugin import CONFIG_ATTACHMENT
from robotd.record.sink import EXACT_PREFIX, KNOWN_TOPICS


class RecordingError(Exception):
    """A file that is not a robotd recording, or a damaged one."""


@dataclass(frozen=True, slots=True)
class Recorded:
    seq: int
    topic: str
    recv: float
    msg: Any


def read_config(path: Path) -> RobotConfig:
    """The config the robot ran with, from the file's ``robotd.yaml`` attachment."""
    try:
        with path.open("rb") as f:
            for att in make_reader(f).iter_attachments():
                if att.name == CONFIG_ATTACHMENT:
                    data = yaml.safe_load(att.data)
                    return parse_config(data, f"{path}:{CONFIG_ATTACHMENT}", environ={})
    except (McapError, OSError, EOFError) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    raise RecordingError(f"{path}: no {CONFIG_ATTACHMENT} attachment (not a robotd recording?)")


def count_messages(paths: Sequence[Path], topic: str) -> int:
    """How many exact messages of ``topic`` the files hold (from their summaries)."""
    total = 0
    for path in paths:
        try:
            with path.open("rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, OSError, EOFError) as exc:
            raise RecordingError(f"{path}: cannot read: {exc}") from None
        if summary is None or summary.statistics is None:
            continue
        ids = [c.id for c in summary.channels.values() if c.topic == EXACT_PREFIX + topic]
        total += sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
    return total


def _first_seq(path: Path) -> int:
    for rec in _iter_file(path, None):
        return rec.seq
    return -1


def _iter_file(path: Path, topics: Collection[str] | None) -> Iterator[Recorded]:
    wanted = None if topics is None else [EXACT_PREFIX + t for t in topics]
    last_map: dict[str, Any] = {}
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(
                topics=wanted, log_time_order=True
            ):
                if not channel.topic.startswith(EXACT_PREFIX):
                    continue
                name = channel.topic[len(EXACT_PREFIX) :]
                topic = KNOWN_TOPICS.get(name)
                if topic is None:
                    continue
                try:
                    doc = json.loads(message.data)
                    msg = decode(topic.type, doc["msg"])
                    seq, recv = int(doc["seq"]), float(doc["recv"])
                except (ValueError, KeyError, TypeError, CodecError) as exc:
                    raise RecordingError(
                        f"{path}: {channel.topic} at log time {message.log_time}: {exc}"
                    ) from None
                if name == "peer_state":
                    if doc.get("map_unchanged"):
                        msg = replace(msg, map=last_map.get(msg.name))
                    elif msg.map is not None:
                        last_map[msg.name] = msg.map
                yield Recorded(seq, name, recv, msg)
    except (McapError, OSError, EOFError) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None


def read_messages(
    paths: Sequence[Path], topics: Collection[str] | None = None
) -> Iterator[Recorded]:
    """The recorded messages of ``topics`` (all if None) over files of one run, in bus order.

    Log time order within a file is delivery order (the writer makes log times strictly
    increasing), so this streams without holding a run in memory.
    """
    ordered = sorted(paths, key=_first_seq)
    last = 0
    for path in ordered:
        for rec in _iter_file(path, topics):
            if rec.seq <= last:
                raise RecordingError(f"{path}: message {rec.seq} out of order (after {last})")
            last = rec.seq
            yield rec
