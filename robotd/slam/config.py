"""The ``slam`` section: gmapping's parameters."""

from __future__ import annotations

from pydantic import ConfigDict, Field

from robotd.section import Section


class SlamConfig(Section):
    """gmapping with slam_gmapping's parameter names and defaults (ROS wiki)."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, populate_by_name=True
    )

    particles: int = Field(30, ge=1, le=1000)
    delta: float = Field(0.05, gt=0.0)
    xmin: float = -10.0
    ymin: float = -10.0
    xmax: float = 10.0
    ymax: float = 10.0
    maxUrange: float = Field(8.0, gt=0.0)
    maxRange: float = Field(12.0, gt=0.0)
    sigma: float = 0.05
    kernelSize: int = Field(1, ge=0)
    lstep: float = 0.05
    astep: float = 0.05
    iterations: int = Field(5, ge=0)
    lsigma: float = 0.075
    ogain: float = 3.0
    lskip: int = Field(0, ge=0)
    minimumScore: float = 0.0
    srr: float = 0.1
    srt: float = 0.2
    rot_trans: float = Field(0.1, alias="str")
    """gmapping's ``str`` (its YAML key): the odometry error that grows with the turn in
    the motion model's x and y (robotd/slam/motion.py); renamed so as not to shadow the
    builtin."""
    stt: float = 0.2
    linearUpdate: float = 1.0
    angularUpdate: float = 0.5
    temporalUpdate: float = -1.0
    resampleThreshold: float = 0.5
    llsamplerange: float = 0.01
    llsamplestep: float = 0.01
    lasamplerange: float = 0.005
    lasamplestep: float = 0.005
    occ_thresh: float = 0.25
    map_update_interval: float = Field(5.0, gt=0.0)
    seed: int = 0
    angularOdometryReliability: float = Field(0.0, ge=0.0)
    """gmapping's weight exp(-a dtheta^2) on a match straying from the odometry's heading
    (off, as in slam_gmapping)."""
    linearOdometryReliability: float = Field(0.0, ge=0.0)
    """The same for the distance from the odometry's position (off)."""
    heading_point_sigma: float = Field(0.2, ge=0.0)
    """The matching noise of one scan endpoint (m) by which a scan's hold on rotation is
    weighed against the gyro's heading (robotd/slam/heading.py): where the scan holds
    little (a round room), the heading follows the gyro. Only when the odometry's heading
    is the gyro's (``devices.base.use_gyro_heading``); 0: off, as in gmapping. 0.2 was
    chosen on the simulator's tuning scenes (docs/slam.md)."""
    match_gate: float = Field(4.0, ge=0.0)
    """A scan match that moves the position farther from the odometry's than this many of
    the motion model's standard deviations (srr, srt, str, stt) is not believed: that
    particle's pose is drawn from the motion model, as when the matcher finds nothing
    (robotd/slam/scanmatch.py ``strays``). 0: off, as in gmapping."""
    gyro_stt: float = Field(0.01, ge=0.0)
    """Heading noise per radian turned when the odometry's heading is the gyro's
    (``devices.base.use_gyro_heading``); replaces stt and srt, which model wheel slip."""
    gyro_drift: float = Field(0.0003, ge=0.0)
    """Heading drift of that gyro, radians per second (standard deviation): what is left of
    its bias once learned standing (robotd/drivers/kobuki/gyro.py), and its wandering since.
    0.001 before the bias was learned (docs/slam.md, "The gyro's bias")."""
