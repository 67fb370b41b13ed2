"""The ``record`` and ``live`` sections: MCAP recording and the Foxglove server."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator

from robotd.section import Section


class RecordConfig(Section):
    """MCAP recording (the ``record`` plugin): files rotated by size, the oldest removed to
    stay under a total cap, chunks written out on a period so that a crash loses little."""

    directory: Path = Path("recordings")
    """Relative to state_dir unless absolute. The recorder's own: files named as it names
    them (``ROBOT-YYYYmmddTHHMMSSZ-NNN.mcap``) are removed, oldest first, to keep the cap."""
    max_file_mb: float = Field(256.0, gt=0.0, allow_inf_nan=False)
    """A file is closed and the next one opened before it grows past this size."""
    max_total_mb: float = Field(8192.0, gt=0.0, allow_inf_nan=False)
    """All recordings in ``directory`` together: before a file is opened, the oldest are
    removed until the others and a full new file fit."""
    flush_s: float = Field(0.5, gt=0.0, le=10.0, allow_inf_nan=False)
    """The open chunk goes to disk at least this often: about what a SIGKILL loses of the
    newest data (a power cut also loses what the kernel had not written out yet)."""
    topics: list[str] = Field(
        default_factory=lambda: [
            "scan",
            "odom",
            "pose",
            "slam_status",
            "map",
            "frames",
            "center",
            "peer_state",
            "merge",
            "nav_status",
            "mission",
            "safety",
            "gyro",
        ]
    )
    """Bus topics to record (names of robotd.messages' topics); log lines always are."""
    queue_size: int = Field(4096, ge=16)
    """Messages waiting for the writer thread; beyond this the oldest are dropped."""

    @model_validator(mode="after")
    def _room_for_two_files(self) -> RecordConfig:
        if self.max_total_mb < 2 * self.max_file_mb:
            raise ValueError(
                f"max_total_mb ({self.max_total_mb:g}) must hold at least two files of "
                f"max_file_mb ({self.max_file_mb:g}): the one being written and the last one"
            )
        return self


class LiveConfig(Section):
    """The Foxglove WebSocket server (the ``live`` plugin, not in the default pipeline)."""

    host: str = "127.0.0.1"
    """Loopback by default: anyone who reaches the port sees the robot's data."""
    port: int = Field(8765, gt=0, lt=65536)
    topics: list[str] = Field(
        default_factory=lambda: [
            "scan",
            "odom",
            "pose",
            "map",
            "frames",
            "center",
            "peer_state",
            "merge",
            "nav_status",
            "mission",
            "safety",
        ]
    )
    queue_size: int = Field(256, ge=16)
    """Messages waiting for the server thread; beyond this the oldest are dropped."""
