"""SLAM on robotd.sim's world, read through the drivers' codecs as a daemon reads it.

The mission turns in place at goals at the controller's 1.5 rad/s, the worst case for the
heading: a revolution then spans 15° of turn. The scene is 4-fold symmetric.
"""

from __future__ import annotations

import statistics

from robotd.config import RobotConfig
from robotd.slam.config import SlamConfig
from robotd.slam.frontend import SlamFrontEnd
from tests.slam.support_world import WorldRobots, run_slam

SIM_SLAM = {
    "particles": 10,
    "maxUrange": 5.5,
    "maxRange": 12.0,
    "linearUpdate": 0.15,
    "angularUpdate": 0.15,
    "xmin": -6.0,
    "ymin": -6.0,
    "xmax": 6.0,
    "ymax": 6.0,
}


def test_heading_holds_through_fast_turns_in_a_symmetric_room() -> None:
    world = WorldRobots("square4", robots=1, seed=3)
    front = SlamFrontEnd(RobotConfig(name="lyon", slam=SlamConfig(**SIM_SLAM, seed=3)))
    (run,) = run_slam(world, [front], duration_s=45.0)  # two goals and their turns
    assert run.updates > 60
    assert statistics.fmean(run.trans) < 0.05
    assert max(run.rot_deg) < 3.0
