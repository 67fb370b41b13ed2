"""Logging: JSON lines for every record, and the throttle's periodic counts."""

from __future__ import annotations

import io
import json
import logging
import subprocess
import sys
from pathlib import Path

import structlog

from robotd.log import Throttle, configure_logging
from tests.support import ROOT


def test_due_reports_what_was_held_back_once_the_period_is_over() -> None:
    now = [0.0]
    throttle = Throttle(10.0, clock=lambda: now[0])
    assert throttle.allow("x") == 0
    for _ in range(3):
        assert throttle.allow("x") is None
    assert throttle.due() == []
    now[0] = 10.0
    assert throttle.due() == [("x", 3)]
    assert throttle.allow("x") is None, "the count line counts as a line"
    now[0] = 30.0
    assert throttle.due() == [("x", 1)]
    now[0] = 45.0
    assert throttle.due() == [], "nothing held: the key is forgotten"
    assert throttle.allow("x") == 0


def test_keys_from_the_network_fold_into_one_beyond_the_bound() -> None:
    throttle = Throttle(10.0, clock=lambda: 0.0, max_keys=4)
    keys = []
    for k in range(10):
        keys.append(throttle.fold(f"10.0.0.{k}", "other"))
        throttle.allow(keys[-1])
    assert keys[:3] == ["10.0.0.0", "10.0.0.1", "10.0.0.2"]
    assert set(keys[3:]) == {"other"}
    assert throttle.fold("10.0.0.1", "other") == "10.0.0.1"


def test_library_records_are_json_lines_too() -> None:
    """Issue 14: a traceback from asyncio's exception handler came out as plain text in
    the JSON log."""
    out = io.StringIO()
    try:
        configure_logging("info", "json", stream=out)
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            logging.getLogger("asyncio").exception("Exception in callback")
        structlog.get_logger("robotd").info("ours", n=1)
    finally:
        structlog.reset_defaults()
        logging.basicConfig(force=True)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    first, second = (json.loads(line[line.index(">") + 1 :]) for line in lines)
    assert first["logger"] == "asyncio"
    assert first["level"] == "error"
    assert "RuntimeError: boom" in first["exception"]
    assert second["event"] == "ours"


def test_the_daemon_writes_only_json_lines(tmp_path: Path) -> None:
    """A daemon whose only plugin is the control socket, stopped by SIGTERM: every line of
    its log parses."""
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(f"name: lyon\nstate_dir: {tmp_path / 'state'}\npipeline: [ctl]\ncritical: []\n")
    with subprocess.Popen(
        [sys.executable, "-m", "robotd", "--config", str(cfg), "--log-format", "json"],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "control socket" in line:
                break
        proc.terminate()
        rest = proc.stderr.read()
        assert proc.wait(timeout=30) == 0
    for line in rest.splitlines():
        json.loads(line[line.index(">") + 1 :])
