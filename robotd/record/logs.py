"""A structlog processor that hands every log event to the running recorders.

The daemon passes :func:`forward_to_recorders` to ``configure_logging(extra_processors=...)``
(it must come after ``add_log_level`` and ``format_exc_info``, before the renderer). The
record and live plugins :func:`attach` a callback while they run; with none attached the
processor costs one truthiness test. Callbacks must only enqueue: they run in whatever
thread logged.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, MutableMapping
from typing import Any

LogTarget = Callable[[Mapping[str, Any], str, float], None]

_lock = threading.Lock()
_targets: tuple[LogTarget, ...] = ()


def attach(target: LogTarget) -> None:
    """Start sending log events to ``target(event, method, epoch_seconds)``."""
    global _targets
    with _lock:
        _targets = (*_targets, target)


def detach(target: LogTarget) -> None:
    global _targets
    with _lock:
        _targets = tuple(t for t in _targets if t is not target)


def forward_to_recorders(
    logger: Any, method: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """structlog processor: pass a copy of the event on, return it unchanged."""
    targets = _targets
    if targets:
        snapshot = dict(event_dict)
        now = time.time()
        for target in targets:
            target(snapshot, method, now)
    return event_dict
