"""Constants, message types, errors, the fleet key, limits and field validators (the parts
of the wire every body and session shares)."""

from __future__ import annotations

import enum
import math
import os
import re
import stat
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robotd.config import RobotConfig
from robotd.frames import Pose2D, wrap_angle
from robotd.limits import LimitsConfig, OutOfBounds, check_pose, check_position

PROTOCOL_VERSION = 1
LEN_BYTES = 4
TAG_BYTES = 32
NONCE_BYTES = 16
SESSION_BYTES = 16
MIN_KEY_BYTES = 16
MAX_ANGLE = 1.0e3
"""Largest |angle| accepted before wrapping, radians (anything larger is garbage)."""
MAX_SCORE = 1.0e9
MAX_TEXT = 256
HANDSHAKE_FRAME_BYTES = 512
"""Largest frame before authentication (a hello or challenge takes ~100 bytes): a client
without the key cannot make us buffer more than this."""
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_TEXT = re.compile(r"[ -~]*")


class MsgType(enum.IntEnum):
    CHALLENGE = 0
    HELLO = 1
    STATE = 2
    MAP = 3
    MERGE = 4
    # The operator link (robot <-> station, see "the operator link" below).
    WELCOME = 5
    REPORT = 6
    SCAN = 7
    ACK = 8
    SUBSCRIBE = 9
    CENTER_CMD = 10
    GOAL_CMD = 11
    STOP_CMD = 12
    TELEOP_CMD = 13


class WireError(Exception):
    """Anything wrong with received bytes. The connection they came on must be closed."""

    reason = "wire"


class FrameTooLarge(WireError):
    reason = "too_large"


class MalformedFrame(WireError):
    reason = "malformed"


class BadMac(WireError):
    reason = "bad_mac"


class UnsupportedVersion(WireError):
    reason = "version"


class InvalidMessage(WireError):
    reason = "invalid"


class BeyondLimits(InvalidMessage):
    """A well-formed value that is not physically possible (robotd/limits.py)."""

    reason = "out_of_bounds"


class ReplayError(WireError):
    reason = "replay"


class ProtocolError(WireError):
    reason = "protocol"


class KeyFileError(Exception):
    """The fleet key file is missing, unreadable or too short."""


def load_key(path: Path, owner_only: bool = True) -> bytes:
    """The fleet key: the file's bytes without surrounding whitespace (at least 16 bytes).

    Generate one with ``head -c 32 /dev/urandom | base64 > fleet.key; chmod 600 fleet.key``.
    Whoever reads it can join the fleet and steer its robots, so a file that its group or
    others may read is refused (``owner_only``). A systemd credential is exempt: systemd
    makes it readable by the service's user alone, with an ACL whose mask shows as group
    bits (``stat`` reads 0440 although no group can read it).
    """
    try:
        with open(path, "rb") as f:
            mode = stat.S_IMODE(os.fstat(f.fileno()).st_mode)
            key = f.read(64 * 1024).strip()
    except OSError as exc:
        raise KeyFileError(f"cannot read fleet key {path}: {exc.strerror or exc}") from None
    if owner_only and mode & 0o077:
        raise KeyFileError(
            f"fleet key {path} has mode {mode:04o}: others could join the fleet; "
            f"make it owner-only (chmod 600 {path}) or hand it over with systemd's "
            "LoadCredential="
        )
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"fleet key {path} holds {len(key)} bytes, need {MIN_KEY_BYTES}")
    return key


def systemd_credential(environ: Mapping[str, str], name: str) -> Path | None:
    """The systemd credential ``name`` (``LoadCredential=``) if ``$CREDENTIALS_DIRECTORY``
    holds it. A credential is exempt from the owner-only check (see :func:`load_key`)."""
    creds = environ.get("CREDENTIALS_DIRECTORY")
    if creds:
        path = Path(creds) / name
        if path.is_file():
            return path
    return None


def fleet_key_path(robot: RobotConfig, environ: Mapping[str, str]) -> tuple[Path | None, bool]:
    """Where the fleet key is and whether it must be owner-only: the systemd credential
    ``net.key_credential`` when ``$CREDENTIALS_DIRECTORY`` holds it, else ``net.key_file``."""
    credential = systemd_credential(environ, robot.net.key_credential)
    if credential is not None:
        return credential, False
    if robot.net.key_file is None:
        return None, True
    return robot.resolve(robot.net.key_file), True


@dataclass(frozen=True, slots=True)
class Limits:
    """Hard bounds on what a peer may make us allocate (``max_*``) and tell us (``bounds``:
    positions, resolutions and map sizes, the config's ``limits``)."""

    max_frame_bytes: int = 4 * 1024 * 1024
    max_entries: int = 64
    bounds: LimitsConfig = field(default_factory=LimitsConfig)

    @property
    def max_map_cells(self) -> int:
        return self.bounds.max_map_cells

    @classmethod
    def from_config(cls, robot: RobotConfig) -> Limits:
        return cls(robot.net.max_frame_bytes, robot.net.max_entries, robot.limits)


# --- validation of received fields -----------------------------------------------------------


def _pose(p: Pose2D | None) -> list[float] | None:
    return None if p is None else [float(p.x), float(p.y), float(p.theta)]


def _int(v: Any, what: str, lo: int = 0, hi: int = 2**64 - 1) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise InvalidMessage(f"{what}: expected an integer in [{lo}, {hi}]")
    return v


def _float(v: Any, what: str, bound: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InvalidMessage(f"{what}: expected a number")
    try:
        f = float(v)
    except OverflowError:
        raise InvalidMessage(f"{what}: integer too large") from None
    if not math.isfinite(f) or abs(f) > bound:
        raise InvalidMessage(f"{what}: {f!r} is not finite or exceeds {bound:g}")
    return f


def _within(limits: Limits, check: Callable[..., None], *args: Any) -> None:
    """A robotd.limits check, its refusal as a wire error."""
    try:
        check(limits.bounds, *args)
    except OutOfBounds as exc:
        raise BeyondLimits(str(exc)) from None


def _name(v: Any, what: str) -> str:
    if not isinstance(v, str) or not _NAME.fullmatch(v):
        raise InvalidMessage(f"{what}: not a robot name")
    return v


def _text(v: Any, what: str) -> str:
    if not isinstance(v, str) or len(v) > MAX_TEXT or not _TEXT.fullmatch(v):
        raise InvalidMessage(f"{what}: expected printable text of at most {MAX_TEXT} chars")
    return v


def _bin(v: Any, what: str, size: int) -> bytes:
    if not isinstance(v, bytes) or len(v) != size:
        raise InvalidMessage(f"{what}: expected {size} bytes")
    return v


def _list(v: Any, what: str, size: int) -> list[Any]:
    if not isinstance(v, list) or len(v) != size:
        raise InvalidMessage(f"{what}: expected a list of {size}")
    return v


def _pose_of(v: Any, what: str, limits: Limits) -> Pose2D:
    x, y, th = _list(v, what, 3)
    theta = _float(th, f"{what}.theta", MAX_ANGLE)
    pose = Pose2D(_float(x, f"{what}.x", math.inf), _float(y, f"{what}.y", math.inf), theta)
    _within(limits, check_pose, what, pose)
    return Pose2D(pose.x, pose.y, wrap_angle(theta))


def _angles(v: Any, what: str, limits: Limits, bound: float = MAX_ANGLE) -> dict[str, float]:
    if not isinstance(v, dict) or len(v) > limits.max_entries:
        raise InvalidMessage(f"{what}: expected a map of at most {limits.max_entries} entries")
    return {_name(k, f"{what} key"): _float(a, f"{what}[{k}]", bound) for k, a in v.items()}


def _opt_float(v: Any, what: str, bound: float) -> float | None:
    return None if v is None else _float(v, what, bound)


def _bool(v: Any, what: str) -> bool:
    if not isinstance(v, bool):
        raise InvalidMessage(f"{what}: expected a boolean")
    return v


def _opt_pose(p: Any, what: str, limits: Limits) -> Pose2D | None:
    return None if p is None else _pose_of(p, what, limits)


def _xy(v: Any, what: str, limits: Limits) -> tuple[float, float]:
    x, y = _list(v, what, 2)
    bound = limits.bounds.max_coord_m
    xy = (_float(x, f"{what}.x", bound), _float(y, f"{what}.y", bound))
    _within(limits, check_position, what, *xy)
    return xy
