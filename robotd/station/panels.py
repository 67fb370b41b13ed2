"""What Foxglove's and Lichtblick's own panels publish, parsed into the station's requests.

The station's server accepts client publishing in JSON only (its ``supportedEncodings``),
so each panel sends its message as a JSON object. The shapes, from the panels' sources:

* the 3D panel's publish tool, "point" mode, on ``/<robot>/clicked_point``:
  ``geometry_msgs/PointStamped`` ``{"header": {"stamp", "frame_id"}, "point": {x, y, z}}``
  (Lichtblick, which publishes only with a ROS data source; ``makePointMessage`` in
  ``ThreeDeeRender/publish.ts``) or ``foxglove.Point3InFrame``
  ``{"timestamp", "frame_id", "point": {x, y, z}}`` (Foxglove, on a non-ROS source). The
  point is in the panel's display frame (its ``frame_id``).
* its "pose" mode, on ``/<robot>/goal``: ``geometry_msgs/PoseStamped``
  ``{"header", "pose": {"position", "orientation"}}`` or ``foxglove.PoseInFrame``
  ``{"timestamp", "frame_id", "pose"}``: a goal where the arrow starts.
* the Publish panel, on ``/<robot>/goal``: the JSON its layout pre-fills,
  ``{"d": 1.5, "theta_deg": 90}`` (optional ``"speed"``, ``"direction"``); on
  ``/<robot>/clicked_point`` also ``{"x", "y", "frame_id"}``; on ``/<robot>/stop`` or
  ``/fleet/stop`` anything (a stop button).
* the Teleop panel, on ``/<robot>/cmd_vel``: ``geometry_msgs/Twist``
  ``{"linear": {x, y, z}, "angular": {x, y, z}}`` (``TeleopPanel.tsx``), repeated at its
  publish rate while a direction is held, nothing when released (``TwistStamped``'s
  ``{"twist": ...}`` is taken too).

Pure functions; anything else raises :class:`PanelError` with a message for the operator.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

MAX_MESSAGE_BYTES = 64 * 1024
MAX_COORD = 1.0e4
MAX_SPEED = 10.0
FLEET = "fleet"
"""The pseudo-robot of topics about every robot (``/fleet/stop``, ``/fleet/map``)."""
KINDS = ("clicked_point", "goal", "cmd_vel", "stop")
_TOPIC = re.compile(r"/([A-Za-z0-9_.-]{1,64})/([a-z_]{1,32})")


class PanelError(ValueError):
    """A panel message the station cannot use; the message says why."""


@dataclass(frozen=True, slots=True)
class ClickedPoint:
    frame_id: str
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class Twist:
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class GoalRequest:
    """A goal (d, θ) as typed in a Publish panel; ``theta`` in radians."""

    d: float
    theta: float
    speed: float | None = None
    direction: int = 0


@dataclass(frozen=True, slots=True)
class GoalPoint:
    """A goal where the 3D panel's pose arrow starts, in the panel's display frame."""

    frame_id: str
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class StopRequest:
    pass


PanelRequest = ClickedPoint | Twist | GoalRequest | GoalPoint | StopRequest


def route(topic: str) -> tuple[str, str]:
    """``/<robot>/<kind>`` -> (robot, kind), kind one of :data:`KINDS`."""
    m = _TOPIC.fullmatch(topic)
    if m is None or m.group(2) not in KINDS:
        raise PanelError(f"{topic[:80]!r}: publish on /<robot>/{{{','.join(KINDS)}}}")
    return m.group(1), m.group(2)


def _object(data: bytes) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise PanelError(f"message of {len(data)} bytes (at most {MAX_MESSAGE_BYTES})")
    try:
        obj = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise PanelError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise PanelError("expected a JSON object")
    return obj


def _num(obj: Any, key: str, bound: float, default: float | None = None) -> float:
    value = obj.get(key, default) if isinstance(obj, dict) else None
    if value is None:
        raise PanelError(f"missing number {key!r}")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PanelError(f"{key!r} must be a number")
    try:
        f = float(value)
    except OverflowError:
        raise PanelError(f"{key!r} is out of range") from None
    if not math.isfinite(f) or abs(f) > bound:
        raise PanelError(f"{key!r} must be finite and at most {bound:g} in size")
    return f


def _frame(obj: dict[str, Any]) -> str:
    header = obj.get("header")
    frame = header.get("frame_id", "") if isinstance(header, dict) else obj.get("frame_id", "")
    if not isinstance(frame, str) or len(frame) > 256:
        raise PanelError("'frame_id' must be a string")
    return frame


def _point(obj: dict[str, Any], key: str) -> tuple[float, float]:
    inner = obj.get(key)
    if not isinstance(inner, dict):
        raise PanelError(f"expected {key!r} with x and y")
    return _num(inner, "x", MAX_COORD), _num(inner, "y", MAX_COORD)


def parse_point(data: bytes) -> ClickedPoint:
    """A clicked point: PointStamped, Point3InFrame, or ``{"x", "y", "frame_id"}``."""
    obj = _object(data)
    if "point" in obj:
        x, y = _point(obj, "point")
    else:
        x, y = _num(obj, "x", MAX_COORD), _num(obj, "y", MAX_COORD)
    return ClickedPoint(_frame(obj), x, y)


def parse_twist(data: bytes) -> Twist:
    """The Teleop panel's Twist (or a TwistStamped): forward speed and yaw rate."""
    obj = _object(data)
    twist = obj.get("twist", obj)
    if not isinstance(twist, dict):
        raise PanelError("expected a Twist: {linear: {x}, angular: {z}}")
    linear, angular = twist.get("linear"), twist.get("angular")
    if not isinstance(linear, dict) or not isinstance(angular, dict):
        raise PanelError("expected a Twist: {linear: {x}, angular: {z}}")
    return Twist(_num(linear, "x", MAX_SPEED, 0.0), _num(angular, "z", MAX_SPEED, 0.0))


def parse_goal(data: bytes) -> GoalRequest | GoalPoint:
    """A goal: ``{"d", "theta_deg"}`` from a Publish panel, or a pose from the 3D panel's
    pose tool (PoseStamped, PoseInFrame): where its arrow starts."""
    obj = _object(data)
    if "d" in obj or "theta_deg" in obj:
        direction = obj.get("direction", 0)
        if isinstance(direction, bool) or direction not in (-1, 0, 1):
            raise PanelError("'direction' must be -1, 0 or 1")
        speed = None if obj.get("speed") is None else _num(obj, "speed", MAX_SPEED)
        return GoalRequest(
            _num(obj, "d", MAX_COORD),
            math.radians(_num(obj, "theta_deg", 1.0e4)),
            speed,
            int(direction),
        )
    pose = obj.get("pose")
    if isinstance(pose, dict) and "pose" in pose:  # PoseWithCovariance
        pose = pose["pose"]
    if not isinstance(pose, dict):
        raise PanelError('expected {"d": M, "theta_deg": DEG} or a pose')
    x, y = _point(pose, "position")
    return GoalPoint(_frame(obj), x, y)


def parse(kind: str, data: bytes) -> PanelRequest:
    """The request a message on ``/<robot>/<kind>`` makes."""
    if kind == "clicked_point":
        return parse_point(data)
    if kind == "cmd_vel":
        return parse_twist(data)
    if kind == "goal":
        return parse_goal(data)
    if kind == "stop":
        if len(data) > MAX_MESSAGE_BYTES:
            raise PanelError("message too large")
        return StopRequest()
    raise PanelError(f"unknown kind {kind!r}")
