"""structlog set-up: readable lines on a terminal, JSON with syslog priorities under journald.

Under systemd, stderr goes to the journal, which reads a ``<N>`` prefix as the line's
syslog priority (SyslogLevelPrefix=, on by default); ``JOURNAL_STREAM`` tells us we are there.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable, Hashable, MutableMapping
from typing import Any, Literal, TextIO

import structlog

from robotd.section import Section

SYSLOG_PRIORITY = {"critical": 2, "error": 3, "warning": 4, "info": 6, "debug": 7}

Processor = Callable[[Any, str, MutableMapping[str, Any]], Any]


class LogConfig(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "console", "json"] = "auto"


def under_journald(stream: TextIO) -> bool:
    """True when ``stream`` is the journal's stream socket (systemd sets JOURNAL_STREAM)."""
    value = os.environ.get("JOURNAL_STREAM", "")
    dev, _, inode = value.partition(":")
    if not (dev and inode):
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError):
        return False
    return f"{st.st_dev}:{st.st_ino}" == value


class _PrefixedJSON:
    """Render JSON and put the syslog priority in front, for journald."""

    def __init__(self) -> None:
        self._json = structlog.processors.JSONRenderer(sort_keys=False)

    def __call__(self, logger: Any, method: str, event_dict: MutableMapping[str, Any]) -> str:
        level = str(event_dict.get("level", method))
        priority = SYSLOG_PRIORITY.get(level, 6)
        rendered = self._json(logger, method, event_dict)
        text = rendered.decode() if isinstance(rendered, bytes) else rendered
        return f"<{priority}>{text}"


def configure_logging(
    level: str = "info",
    fmt: str = "auto",
    stream: TextIO | None = None,
    extra_processors: tuple[Processor, ...] = (),
) -> None:
    """Configure structlog (and the stdlib root logger, for libraries) once per process.

    ``fmt``: ``console`` (coloured when a TTY), ``json`` (journald-style prefixed JSON) or
    ``auto`` (json under journald, console otherwise). ``extra_processors`` run before the
    renderer (the recorder taps log events there).
    """
    out = stream or sys.stderr
    if fmt == "auto":
        fmt = "json" if under_journald(out) else "console"
    renderer: Processor
    if fmt == "json":
        renderer = _PrefixedJSON()
        timestamper = structlog.processors.TimeStamper(fmt="iso", utc=True)
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=out.isatty())
        timestamper = structlog.processors.TimeStamper(fmt="%H:%M:%S.%f", utc=False)
    numeric = logging.getLevelNamesMapping()[level.upper()]
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            timestamper,
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            *extra_processors,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )
    # Libraries (asyncio's "exception in callback" among them) log through the stdlib: their
    # records get the same processors and renderer, so a JSON log has no plain-text line.
    handler = logging.StreamHandler(out)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[
                structlog.stdlib.add_logger_name,
                structlog.stdlib.add_log_level,
                timestamper,
                structlog.processors.format_exc_info,
                *extra_processors,
            ],
            processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
        )
    )
    logging.basicConfig(level=max(numeric, logging.INFO), handlers=[handler], force=True)


class Throttle:
    """At most one log line per ``period_s`` for each key of an event that can repeat at
    loop or cycle rate (a refused connection, a blocked planner), with the count held back.

    ``allow(key)`` returns None while the key is held back, else how many of its events were
    held back since its last line (0 the first time), to log as ``suppressed=``. The first
    event of a key always passes, so a change that matters is never delayed. ``due()``
    hands over the counts of keys whose period has run out since their last line, for a
    periodic "N more since" line when the events stop coming.

    At most ``max_keys`` keys are remembered (keys can come from the network: a source
    address): :meth:`fold` sends the events of keys beyond that to a shared key, and
    :meth:`due` forgets keys that held nothing for a whole period.
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 256,
    ) -> None:
        if period_s <= 0.0:
            raise ValueError("period_s must be positive")
        if max_keys < 1:
            raise ValueError("max_keys must be at least 1")
        self.period_s = period_s
        self.max_keys = max_keys
        self._clock = clock
        self._last: dict[Hashable, float] = {}
        """Each key's last line, oldest first (a key that logs again moves to the end)."""
        self._held: dict[Hashable, int] = {}

    def allow(self, key: Hashable = None) -> int | None:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._logged(key, now)
        return self._held.pop(key, 0)

    def fold(self, key: Hashable, overflow: Hashable) -> Hashable:
        """``key`` while it is remembered or there is room for it, else ``overflow`` (say
        "other sources"): what to pass to :meth:`allow` for keys from the network."""
        return key if key in self._last or len(self._last) < self.max_keys - 1 else overflow

    def due(self) -> list[tuple[Hashable, int]]:
        """(key, count) for each key holding events whose period has run out; each counts
        as a line logged now. Keys that held nothing for a period are forgotten: their next
        event is logged at once, as a first one."""
        now = self._clock()
        out: list[tuple[Hashable, int]] = []
        for key, last in list(self._last.items()):
            if now - last < self.period_s:
                continue
            held = self._held.pop(key, 0)
            if held:
                out.append((key, held))
                self._logged(key, now)
            else:
                del self._last[key]
        return out

    def forget(self, key: Hashable = None) -> int:
        """Drop a key (its condition ended); returns how many of its events were held back,
        so the caller can say so in the line that reports the end."""
        self._last.pop(key, None)
        return self._held.pop(key, 0)

    def _logged(self, key: Hashable, now: float) -> None:
        self._last.pop(key, None)
        self._last[key] = now
        while len(self._last) > self.max_keys:
            oldest = next(iter(self._last))
            del self._last[oldest]
            self._held.pop(oldest, None)
