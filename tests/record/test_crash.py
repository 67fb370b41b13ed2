"""A daemon killed with SIGKILL while recording: its unfinished MCAP file still reads back.

A real ``robotd`` process runs the recorder and a traffic plugin (loaded through an entry
point, as a third-party plugin is) at the daemon's rates; the test kills it with SIGKILL
and reads the file it left: by the reader, by ``robotd replay`` and by the sim report.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

import pytest

from robotd.record import replay as replay_mod
from robotd.record.reader import count_messages, read_config, read_messages
from robotd.sim.report import read_recording
from tests.record.support import Killed, SeededSlam, kill_mid_recording, traffic_scan

KILL_AFTER_SCANS = 20
"""About 3.6 s of traffic at 5.5 scans/s: less than fills one chunk (1 MiB before
compression), so only the periodic flush (``record.flush_s``) gets whole chunks to disk;
with ``flush_s=10`` the same kill leaves a file that gives back no message at all."""


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> Killed:
    return kill_mid_recording(tmp_path_factory.mktemp("killed"), KILL_AFTER_SCANS)


def test_the_killed_file_reads_back_up_to_the_kill(killed: Killed) -> None:
    [path] = killed.files
    stream = read_messages(killed.files)
    back = list(stream)
    [status] = stream.files
    assert not status.complete
    assert status.messages == len(back)
    assert 0 < status.read_bytes <= status.size
    note = status.describe()
    assert path.name in note
    assert "not closed (cut off" in note
    assert stream.damage() == [note]
    # what came back is the run from its first message on, with nothing missing in between
    assert [r.seq for r in back] == list(range(1, len(back) + 1))
    scans = [r.msg for r in back if r.topic == "scan"]
    assert KILL_AFTER_SCANS // 2 <= len(scans) <= killed.published_scans
    for i, got in enumerate(scans):
        want = traffic_scan(i, got.stamp)
        assert got.angles.tobytes() == want.angles.tobytes()
        assert got.ranges.tobytes() == want.ranges.tobytes()
        assert got.valid.tobytes() == want.valid.tobytes()
    assert max(r.recv for r in back) < killed.killed_at
    assert {"odom", "pose", "map", "peer_state"} <= {r.topic for r in back}
    assert read_config(path).name == "lyon"
    assert count_messages(killed.files, "scan") == len(scans)


def test_replay_reads_the_killed_file_and_says_what_it_recovered(
    killed: Killed,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(replay_mod, "load_plugin", {"slam": SeededSlam}.__getitem__)
    parser = argparse.ArgumentParser()
    replay_mod.configure_parser(parser)
    out = tmp_path / "out"
    args = parser.parse_args([*map(str, killed.files), "--slam", "--out", str(out)])
    assert replay_mod.main(args) == 0
    err = capsys.readouterr().err
    assert f"robotd replay: {killed.files[0].name}: not closed" in err
    scans = sum(1 for r in read_messages(killed.files, ["scan"]))
    assert len((out / "trajectory.txt").read_text().splitlines()) == scans


async def test_the_sim_report_reads_the_killed_file(killed: Killed) -> None:
    rec = await asyncio.to_thread(read_recording, killed.state_dir)
    assert rec.error == ""
    assert len(rec.poses) >= KILL_AFTER_SCANS // 2
    assert rec.last_map is not None
    [note] = rec.recovered
    assert "not closed (cut off" in note


def test_a_damaged_chunk_ends_the_read_there_and_says_so(killed: Killed, tmp_path: Path) -> None:
    [path] = killed.files
    whole = list(read_messages(killed.files))
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)  # zeros over part of a compressed chunk
    damaged = tmp_path / path.name
    damaged.write_bytes(bytes(data))
    stream = read_messages([damaged])
    back = list(stream)
    [status] = stream.files
    assert "damaged after byte" in status.problem
    assert status.read_bytes < middle
    assert 0 < len(back) < len(whole)
    assert [r.seq for r in back] == [r.seq for r in whole[: len(back)]]
