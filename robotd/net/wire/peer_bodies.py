"""What robots tell each other: the bodies of the peer protocol and their wire forms."""

from __future__ import annotations

import math
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from robotd.arrays import Int8Array
from robotd.frames import Pose2D
from robotd.limits import check_map_header, check_position
from robotd.messages import MergeResult, OccupancyGrid
from robotd.net.wire.base import (
    MAX_SCORE,
    InvalidMessage,
    Limits,
    _angles,
    _float,
    _int,
    _list,
    _name,
    _pose,
    _pose_of,
    _text,
    _within,
)


@dataclass(frozen=True, slots=True)
class Challenge:
    """First frame of the listening side: the nonce the dialler's hello must echo."""

    nonce: bytes


@dataclass(frozen=True, slots=True)
class Hello:
    """First frame of the dialler: its per-boot session id and the listener's nonce."""

    session: bytes
    nonce: bytes


@dataclass(frozen=True, slots=True)
class State:
    """The small part of a cycle (§3.2.3): centre in the sender's map frame, pose and
    depart in its centre frame, and which map version it has."""

    seq: int
    center: tuple[float, float] | None
    pose: Pose2D | None
    depart: Pose2D | None
    map_version: int | None


@dataclass(frozen=True, eq=False, slots=True)
class CompressedMap:
    """An OccupancyGrid as it travels: zlib of the row-major int8 cells.

    Built once per map version by the sender (:func:`compress_map`) and sent to every peer.
    """

    version: int
    resolution: float
    origin: Pose2D
    width: int
    height: int
    zdata: bytes


def compress_map(grid: OccupancyGrid, level: int = 6) -> CompressedMap:
    """Compress a grid for sending (CPU work: call it off the event loop for big maps)."""
    data = np.ascontiguousarray(grid.data, dtype=np.int8)
    return CompressedMap(
        version=grid.version,
        resolution=grid.resolution,
        origin=grid.origin,
        width=grid.width,
        height=grid.height,
        zdata=zlib.compress(data.tobytes(), level),
    )


_latest_lock = threading.Lock()
_latest: tuple[OccupancyGrid, int, CompressedMap] | None = None


def compressed(grid: OccupancyGrid, level: int) -> tuple[CompressedMap, float]:
    """``compress_map(grid, level)`` and the CPU seconds it took, computed once for every
    sender of this grid (the peers and the stations: a robot's map goes to both), 0 s for
    all but the first. One entry, held with its grid so that its key stays unique; call it
    in a worker thread."""
    global _latest
    with _latest_lock:
        if _latest is not None and _latest[0] is grid and _latest[1] == level:
            return _latest[2], 0.0
        cpu = time.thread_time()
        wire = compress_map(grid, level)
        _latest = (grid, level, wire)
        return wire, time.thread_time() - cpu


def _merge_wire(m: MergeResult) -> list[Any]:
    return [
        bool(m.accepted),
        {str(k): float(v) for k, v in m.rotations.items()},
        {str(k): float(v) for k, v in m.scores.items()},
        m.method,
        m.order,
        float(m.compute_ms),
        None if m.current is None else {str(k): float(v) for k, v in m.current.items()},
        m.depart_owner,
    ]


def peer_wire(body: object) -> list[Any] | None:
    """The wire form of a peer protocol body (not the handshake's), or None for another."""
    if isinstance(body, State):
        center = None if body.center is None else [float(body.center[0]), float(body.center[1])]
        return [body.seq, center, _pose(body.pose), _pose(body.depart), body.map_version]
    if isinstance(body, CompressedMap):
        return [
            body.version,
            float(body.resolution),
            _pose(body.origin),
            body.width,
            body.height,
            "zlib",
            body.zdata,
        ]
    if isinstance(body, MergeResult):
        return _merge_wire(body)
    return None


def _state_of(v: Any, limits: Limits) -> State:
    seq, center, pose, depart, map_version = _list(v, "state", 5)
    c = None
    if center is not None:
        cx, cy = _list(center, "state.center", 2)
        c = (_float(cx, "state.center.x", math.inf), _float(cy, "state.center.y", math.inf))
        _within(limits, check_position, "state.center", *c)
    return State(
        seq=_int(seq, "state.seq"),
        center=c,
        pose=None if pose is None else _pose_of(pose, "state.pose", limits),
        depart=None if depart is None else _pose_of(depart, "state.depart", limits),
        map_version=None if map_version is None else _int(map_version, "state.map_version"),
    )


@dataclass(frozen=True, slots=True)
class _MapHeader:
    version: int
    resolution: float
    origin: Pose2D
    width: int
    height: int
    zdata: bytes


def _map_header(v: Any, limits: Limits) -> _MapHeader:
    version, resolution, origin, width, height, codec, zdata = _list(v, "map", 7)
    w = _int(width, "map.width", 1, limits.max_map_cells)
    h = _int(height, "map.height", 1, limits.max_map_cells)
    res = _float(resolution, "map.resolution", math.inf)
    pose = _pose_of(origin, "map.origin", limits)
    _within(limits, check_map_header, "map", res, pose, w, h)
    if codec != "zlib":
        raise InvalidMessage("map.codec: only zlib is known")
    if not isinstance(zdata, bytes):
        raise InvalidMessage("map.data: expected bytes")
    return _MapHeader(_int(version, "map.version"), res, pose, w, h, zdata)


def _map_of(v: Any, limits: Limits) -> OccupancyGrid:
    head = _map_header(v, limits)
    w, h, zdata = head.width, head.height, head.zdata
    cells = w * h
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(zdata, cells)
    except zlib.error as exc:
        raise InvalidMessage(f"map.data: {exc}") from None
    if len(raw) != cells or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
        raise InvalidMessage(f"map.data does not inflate to exactly {w}×{h} cells")
    data: Int8Array = np.frombuffer(raw, dtype=np.int8).reshape(h, w)
    if data.min() < -1 or data.max() > 100:
        raise InvalidMessage("map.data: cells outside -1..100")
    return OccupancyGrid(
        stamp=0.0, resolution=head.resolution, origin=head.origin, data=data, version=head.version
    )


def _merge_of(v: Any, limits: Limits) -> MergeResult:
    accepted, rotations, scores, method, order, compute_ms, current, owner = _list(v, "merge", 8)
    if not isinstance(accepted, bool):
        raise InvalidMessage("merge.accepted: expected a boolean")
    ms = _float(compute_ms, "merge.compute_ms", MAX_SCORE)
    if ms < 0.0:
        raise InvalidMessage("merge.compute_ms must not be negative")
    return MergeResult(
        stamp=0.0,
        accepted=accepted,
        rotations=_angles(rotations, "merge.rotations", limits),
        scores=_angles(scores, "merge.scores", limits, MAX_SCORE),
        method=_text(method, "merge.method"),
        order=_text(order, "merge.order"),
        compute_ms=ms,
        current=None if current is None else _angles(current, "merge.current", limits),
        depart_owner=None if owner is None else _name(owner, "merge.depart_owner"),
    )
