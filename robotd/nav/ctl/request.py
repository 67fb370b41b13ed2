"""A control socket request: one JSON line, parsed and its numbers checked (pure, so that
the tests feed it any bytes).
"""

from __future__ import annotations

import json
import math
from typing import Any


class RequestError(ValueError):
    """A request that cannot be served; its message goes back to the client."""


def number(req: dict[str, Any], key: str, *, optional: bool = False) -> float | None:
    if key not in req or req[key] is None:
        if optional:
            return None
        raise RequestError(f"missing number {key!r}")
    value = req[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RequestError(f"{key!r} must be a number")
    try:
        value = float(value)
    except OverflowError:  # a 400-digit integer is valid JSON
        raise RequestError(f"{key!r} is out of range") from None
    if not math.isfinite(value):
        raise RequestError(f"{key!r} must be finite")
    return value


def required(req: dict[str, Any], key: str) -> float:
    value = number(req, key)
    assert value is not None
    return value


def parse_request(line: bytes) -> dict[str, Any]:
    """One request line as a dict with a string ``cmd``, or RequestError."""
    try:
        req = json.loads(line)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, bad UTF-8, int digits
        raise RequestError(f"not JSON: {exc}") from None
    if not isinstance(req, dict):
        raise RequestError("a request is a JSON object")
    if not isinstance(req.get("cmd"), str):
        raise RequestError("missing string 'cmd'")
    return req
