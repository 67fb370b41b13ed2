"""map_server I/O and the ``robotd slam`` command on a simulated CARMEN log."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from robotd.slam import offline
from robotd.slam.carmen import flaser_angles
from robotd.slam.mapio import MapFormatError, MapServerMap, read_map, write_map, write_png
from tests.slam.support_world import cast, loop_path, noisy_odometry


def test_map_roundtrip(tmp_path: Path) -> None:
    data = np.full((5, 7), -1, np.int8)
    data[1, 2] = 100
    data[3, 4] = 0
    grid = MapServerMap(data, 0.05, (-1.0, 2.0, 0.0))
    pgm, yml = write_map(grid, tmp_path / "m")
    back = read_map(yml)
    np.testing.assert_array_equal(back.data, data)
    assert back.resolution == 0.05
    assert back.origin == (-1.0, 2.0, 0.0)
    assert pgm.read_bytes().startswith(b"P5")
    meta = yaml.safe_load(yml.read_text())
    assert meta["image"] == "m.pgm"
    assert meta["negate"] == 0
    # the PGM's first row is the map's top row
    with Image.open(pgm) as img:
        px = np.asarray(img)
    assert px[5 - 1 - 1, 2] == 0
    assert px[5 - 1 - 3, 4] == 254
    assert px[0, 0] == 205
    write_png(grid, np.array([[-0.9, 2.05, 0.0], [-0.7, 2.2, 0.0]]), tmp_path / "m.png")
    with Image.open(tmp_path / "m.png") as img:
        assert img.size == (7, 5)


def test_read_map_rejects_garbage(tmp_path: Path) -> None:
    (tmp_path / "bad.yaml").write_text("just: text\n")
    with pytest.raises(MapFormatError):
        read_map(tmp_path / "bad.yaml")
    (tmp_path / "x.pgm").write_bytes(b"P2\n1 1\n255\n0")
    (tmp_path / "x.yaml").write_text("image: x.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError):
        read_map(tmp_path / "x.yaml")


def _write_log(path: Path) -> np.ndarray:
    truth = loop_path(48)
    odom = noisy_odometry(truth, 4)
    angles = flaser_angles(181)
    with path.open("w") as f:
        for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
            r = cast(p, angles)
            t = 100.0 + 0.25 * k
            f.write(f"ODOM {o[0]} {o[1]} {o[2]} 0 0 0 {t:.6f} sim {t:.6f}\n")
            ranges = " ".join(f"{v:.3f}" for v in r)
            pose = f"{o[0]} {o[1]} {o[2]}"
            f.write(f"FLASER 181 {ranges} {pose} {pose} {t:.6f} sim {t:.6f}\n")
    return truth


def test_offline_cli_writes_map_trajectory_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "sim.clf"
    truth = _write_log(log)
    parser = argparse.ArgumentParser()
    offline.configure_parser(parser)
    out = tmp_path / "out"
    args = parser.parse_args(
        ["--log", str(log), "--out", str(out), "--particles", "4", "--seed", "2",
         "--param", "linearUpdate=0", "--param", "angularUpdate=0", "--param", "maxUrange=10"]
    )  # fmt: skip
    assert offline.main(args) == 0
    lines = (out / "trajectory.txt").read_text().splitlines()
    assert len(lines) == len(truth)
    assert lines[0].split()[0] == "100.000000"
    assert len(lines[0].split()) == 4
    grid = read_map(out / "map.yaml")
    assert (grid.data == 100).sum() > 100
    with Image.open(out / "map.png") as img:
        assert img.size == grid.data.shape[::-1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processed"] == len(truth)
    assert summary["peak_rss_mb"] > 0
    err = capsys.readouterr().err
    assert f"{len(truth)}/{len(truth)}" in err  # the progress bar reached the end


def test_offline_cli_reports_bad_arguments(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    offline.configure_parser(parser)
    missing = parser.parse_args(["--log", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert offline.main(missing) == 2
    log = tmp_path / "l.clf"
    log.write_text("")
    bad = parser.parse_args(["--log", str(log), "--out", str(tmp_path), "--param", "nosuch=1"])
    assert offline.main(bad) == 2
    empty = parser.parse_args(["--log", str(log), "--out", str(tmp_path / "o")])
    assert offline.main(empty) == 1
