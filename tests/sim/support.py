"""Small scenes and noise-free parameters shared by the simulator tests."""

from __future__ import annotations

from robotd.sim.scene import Circle, Polyline, Scene, Segment
from robotd.sim.world import DriveModel, LidarModel, WorldParams

QUIET = WorldParams(
    lidar=LidarModel(sigma_m=0.0, sigma_rel=0.0, dropout=0.0),
    drive=DriveModel(
        slip_scale_sigma=0.0,
        slip_noise=0.0,
        gyro_scale_sigma=0.0,
        gyro_noise_rad_s=0.0,
        gyro_bias_sigma_rad_s=0.0,
        gyro_bias_walk=0.0,
    ),
    click_sigma_m=0.0,
)


def box_room(half_x: float = 3.5, half_y: float = 3.0, *extra: Circle | Segment) -> Scene:
    """A bare rectangular room centred on the origin, plus extra primitives."""
    walls = Polyline(
        type="polyline",
        label="wall",
        closed=True,
        points=[(-half_x, -half_y), (half_x, -half_y), (half_x, half_y), (-half_x, half_y)],
    )
    return Scene("box", "test room", None, (0.0, 0.0), 1.5, -90.0, (walls, *extra))
