"""Map files and the offline CLI."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from robotd.merge import mapfile, offline
from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap
from robotd.merge.mapfile import MapFileError, read_map
from robotd.merge.synthetic import robot_map, room


def write_map(m: GridMap, folder: Path, negate: bool = False) -> Path:
    """``m`` as map_saver writes it; ``negate``: with the grey levels inverted, as
    ``negate: 1`` declares (written by PIL, so the reader is checked on a PNG too)."""
    path = mapfile.write_map(m, folder / f"{m.name}.yaml")
    if negate:
        img = np.full(m.codes.shape, 255 - 205, np.uint8)
        img[m.codes == FREE] = 255 - 254
        img[m.codes == OCC] = 255
        Image.fromarray(img[::-1]).save(folder / f"{m.name}.png")
        text = path.read_text().replace(f"{m.name}.pgm", f"{m.name}.png")
        path.write_text(text.replace("negate: 0", "negate: 1"))
    return path


@pytest.mark.parametrize("negate", [False, True])
def test_map_roundtrip(tmp_path: Path, negate: bool) -> None:
    codes = np.array([[UNKNOWN, FREE], [OCC, FREE], [FREE, UNKNOWN]], np.uint8)
    m = GridMap(codes, 0.05, (-1.0, 2.0), (0.5, 0.25), 0.0, "a")
    got = read_map(write_map(m, tmp_path, negate))
    assert np.array_equal(got.codes, codes)
    assert got.origin == (-1.0, 2.0)
    assert got.center == (0.5, 0.25)
    assert got.name == "a"


def test_map_file_errors_are_clean(tmp_path: Path) -> None:
    (tmp_path / "x.yaml").write_text("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFileError, match="center"):
        read_map(tmp_path / "x.yaml")
    (tmp_path / "y.yaml").write_text(
        "image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\ncenter: [0, 0]\n"
    )
    with pytest.raises(MapFileError, match="missing"):
        read_map(tmp_path / "y.yaml")
    (tmp_path / "z.yaml").write_text(": : [\n")
    with pytest.raises(MapFileError):
        read_map(tmp_path / "z.yaml")


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    offline.configure_parser(parser)
    return offline.main(parser.parse_args(argv))


def test_offline_json_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = room(True)
    frames = [(0.0, 10.0), (120.0, -75.0), (240.0, 160.0)]
    paths = [
        str(write_map(robot_map(w, s, 30.0, 2.0, f, f"r{k}"), tmp_path))
        for k, (s, f) in enumerate(frames)
    ]
    png = tmp_path / "merged.png"
    assert run_cli([*paths, "--json", "--png", str(png)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["accepted"] is True
    assert out["method"] == "similarity"
    for k in (1, 2):
        want = frames[k][1] - frames[0][1]
        got = out["rotations_deg"][f"r{k}"]
        assert abs((got - want + 180.0) % 360.0 - 180.0) <= 0.2
    assert isinstance(out["ms"], float)
    assert "nu01" in out["scores"]
    rgb = np.asarray(Image.open(png))
    assert rgb.ndim == 3
    assert (rgb == 255).all(axis=2).any()


def test_offline_rejects_one_map(tmp_path: Path) -> None:
    m = GridMap(np.full((4, 4), FREE, np.uint8), 0.05, (0.0, 0.0), (0.1, 0.1), 0.0, "a")
    assert run_cli([str(write_map(m, tmp_path))]) == 2


def test_offline_reports_bad_file(tmp_path: Path) -> None:
    assert run_cli([str(tmp_path / "nope.yaml"), str(tmp_path / "nope2.yaml")]) == 1


def test_offline_text_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = room(False)
    paths = [
        str(write_map(robot_map(w, s, 30.0, 2.0, f, f"r{k}"), tmp_path))
        for k, (s, f) in enumerate([(0.0, 0.0), (120.0, 50.0)])
    ]
    assert run_cli([*paths, "--method", "hough"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("rejected")
    assert "r1:" in text
    assert math.isfinite(float(text.split("r1:")[1].split("°")[0]))


def test_offline_report_profile_takes_a_symmetric_room(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the room without objects is 180° ambiguous: robotd's symmetry vote refuses it, the
    # report's method as printed does not look
    w = room(False)
    paths = [
        str(write_map(robot_map(w, s, 45.0, 2.0, f, f"r{k}"), tmp_path))
        for k, (s, f) in enumerate([(0.0, 0.0), (120.0, 50.0), (240.0, -70.0)])
    ]
    verdicts = {}
    for profile in ("robotd", "report"):
        assert run_cli([*paths, "--json", "--profile", profile]) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert out["profile"] == profile
        verdicts[profile] = out["accepted"]
    assert verdicts == {"robotd": False, "report": True}
