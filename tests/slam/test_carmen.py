"""The CARMEN log reader: FLASER layout, ROBOTLASER1, ODOM, gzip and bad lines."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from robotd.slam.carmen import CarmenLog, LaserReading, OdomReading, count_scans, flaser_angles


def test_flaser_angles_follow_carmen_layout() -> None:
    a180 = np.degrees(flaser_angles(180))
    assert a180[0] == pytest.approx(-90.0)
    assert a180[-1] == pytest.approx(89.0)
    assert a180[90] == pytest.approx(0.0)
    a181 = np.degrees(flaser_angles(181))
    assert a181[-1] == pytest.approx(90.0)
    a360 = np.degrees(flaser_angles(360))
    assert a360[1] - a360[0] == pytest.approx(0.5)
    assert a360[-1] == pytest.approx(89.5)
    a361 = np.degrees(flaser_angles(361))
    assert a361[-1] == pytest.approx(90.0)


LOG = """# comment
PARAM robot_frontlaser_offset 0.0 nohost 0
ODOM 1.0 2.0 0.5 0.1 0.2 0 10.5 host 10.5
FLASER 3 1.0 2.0 3.0 5 6 0.7 1.5 2.5 0.25 11.000000 host 11.0
FLASER 3 1.0 2.0 broken 5 6 0.7 1.5 2.5 0.25 12.0 host 12.0
FLASER 5 1.0 2.0
ROBOTLASER1 0 -1.5 3.0 1.5 20 0.01 0 3 4.0 5.0 nan 0 7.0 8.0 0.1 7.5 8.5 0.2 0 0 0 0 0 13.25 h 13.25
ODOM nan 0 0 0 0 0 14 host 14
garbage line
"""


@pytest.mark.parametrize("compress", [False, True])
def test_reader_parses_messages_and_skips_bad_lines(tmp_path: Path, compress: bool) -> None:
    path = tmp_path / ("x.log.gz" if compress else "x.log")
    if compress:
        with gzip.open(path, "wt") as f:
            f.write(LOG)
    else:
        path.write_text(LOG)
    log = CarmenLog(path)
    items = list(log)
    assert [type(i) for i in items] == [OdomReading, LaserReading, LaserReading]
    odom, fl, rl = items
    assert isinstance(odom, OdomReading)
    assert odom.stamp == 10.5
    assert odom.v == 0.1
    np.testing.assert_allclose(odom.odom, [1.0, 2.0, 0.5])
    assert isinstance(fl, LaserReading)
    np.testing.assert_allclose(fl.ranges, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(fl.odom, [1.5, 2.5, 0.25])
    np.testing.assert_allclose(fl.angles, [-math.pi / 2, 0.0, math.pi / 2])
    assert fl.stamp == 11.0
    assert isinstance(rl, LaserReading)
    np.testing.assert_allclose(rl.angles, [-1.5, 0.0, 1.5])
    assert math.isnan(rl.ranges[2])
    np.testing.assert_allclose(rl.odom, [7.0, 8.0, 0.1])
    assert rl.stamp == 13.25
    assert log.bad_lines == 3
    assert count_scans(path) == 4
    assert len(list(CarmenLog(path).scans())) == 2
