"""The ``kobuki`` plugin: odometry and bumpers from the base, BASE_CMD velocities to it.

It mirrors kobuki_core's loop (the link in :mod:`robotd.drivers.kobuki.client`): every 50 Hz
feedback packet updates odometry and the bumpers, and is answered with the current Base
Control command. On top of that:

- the deadman of kobuki_node (``cmd_vel_timeout`` 0.6 s): the base gets a stop when the
  velocity mux fell silent, because the firmware holds the last command forever (§2.9);
- kobuki_core's acceleration limiter, except that a stop and the safety layer's commands
  are never ramped (:class:`~robotd.drivers.kobuki.motion.AccelerationLimiter`);
- the firmware check of kobuki_core: nothing but stops is sent until the base said its
  firmware version, and a major version other than 1 is refused for good (reported down,
  never driven) instead of being driven anyway;
- the odom frame survives a reopened link and a restarted daemon (module doc of
  :mod:`robotd.drivers.kobuki.motion`): the last raw counters, the pose and the epoch are
  saved to the state piece ``kobuki_odometry`` a few times a second;
- the gyro's bias is learned while the wheels stand and taken out of the heading
  (:mod:`robotd.drivers.kobuki.gyro`), saved with the odom frame; ``gyro`` reports it once a
  second, and the planner departs only once it says calibrated.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import serial

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.drivers.kobuki.client import KobukiClient, KobukiStats
from robotd.drivers.kobuki.config import BaseConfig
from robotd.drivers.kobuki.gyro import MAX_BIAS_RAD_S, GyroBias
from robotd.drivers.kobuki.motion import (
    AccelerationLimiter,
    BaseClock,
    DiffDriveOdometry,
    Reading,
    continuity_break,
)
from robotd.drivers.kobuki.protocol import (
    COMPATIBLE_FIRMWARE_MAJOR,
    STOP_FRAME,
    BaseControl,
    CoreSensors,
    Extra,
    FeedbackPacket,
    Inertia,
    Version,
    encode_base_control,
    encode_request_extra,
    velocity_to_base_control,
)
from robotd.frames import Pose2D
from robotd.log import Throttle
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    GYRO,
    ODOM,
    Bumper,
    BumperBits,
    CliffBits,
    GyroStatus,
    Odometry,
    VelocityCommand,
    VelocitySource,
    WheelDropBits,
)
from robotd.plugins import Plugin, PluginContext
from robotd.state import StateError

BOOT_ID = Path("/proc/sys/kernel/random/boot_id")
STATE_NAME = "kobuki_odometry"


def boot_id() -> str:
    """This host's boot (Linux); "" if unknown. ``time.monotonic`` is comparable across
    processes within one boot only."""
    try:
        return BOOT_ID.read_text().strip()
    except OSError:
        return ""


@dataclass(frozen=True, slots=True)
class OdomSnapshot:
    """What a restarted daemon needs to continue the odom frame: the last packet's raw
    counters and when it was produced (host monotonic time of this boot), the pose, the
    gyro offset, the epoch and the gyro's bias (:attr:`GyroBias.saved`)."""

    boot: str
    produced_at: float
    reading: Reading
    pose: Pose2D
    gyro_offset: float | None
    epoch: int
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_json(self) -> dict[str, Any]:
        r, p = self.reading, self.pose
        return {
            "boot": self.boot,
            "produced_at": self.produced_at,
            "reading": [r.timestamp_ms, r.left, r.right],
            "pose": [p.x, p.y, p.theta],
            "gyro_offset": self.gyro_offset,
            "epoch": self.epoch,
            "gyro_bias": list(self.gyro_bias),
        }

    @classmethod
    def from_json(cls, value: dict[str, Any]) -> OdomSnapshot:
        """Raises ValueError (naming the field) for anything but what :meth:`to_json` wrote."""

        def number(x: Any, name: str) -> float:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ValueError(f"{name} is not a finite number")
            return float(x)

        def u16(x: Any, name: str) -> int:
            if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= 0xFFFF:
                raise ValueError(f"{name} is not a 16-bit counter")
            return x

        reading, pose = value.get("reading"), value.get("pose")
        if not (isinstance(reading, list) and len(reading) == 3):
            raise ValueError("reading is not [timestamp_ms, left, right]")
        if not (isinstance(pose, list) and len(pose) == 3):
            raise ValueError("pose is not [x, y, theta]")
        boot, epoch, offset = value.get("boot"), value.get("epoch"), value.get("gyro_offset")
        if not isinstance(boot, str):
            raise ValueError("boot is not a string")
        if isinstance(epoch, bool) or not isinstance(epoch, int):
            raise ValueError("epoch is not an integer")
        bias = value.get("gyro_bias", [0.0, 0.0, 0.0])  # files saved before it was learned
        if not (isinstance(bias, list) and len(bias) == 3):
            raise ValueError("gyro_bias is not [rad_s, weight_s, learned_s]")
        rate, weight, learned = (number(x, f"gyro_bias[{i}]") for i, x in enumerate(bias))
        if abs(rate) > MAX_BIAS_RAD_S or weight < 0.0 or learned < 0.0:
            raise ValueError(f"gyro_bias {bias} is no gyro's bias")
        return cls(
            boot,
            number(value.get("produced_at"), "produced_at"),
            Reading(*(u16(x, f"reading[{i}]") for i, x in enumerate(reading))),
            Pose2D(*(number(x, f"pose[{i}]") for i, x in enumerate(pose))),
            None if offset is None else number(offset, "gyro_offset"),
            epoch,
            (rate, weight, learned),
        )


class KobukiPlugin(Plugin[BaseConfig]):
    """The Kobuki base's link: velocities to the base, odometry and bumpers from it.

    Reads ``base_cmd``. Publishes ``odom``, ``bumper``, ``gyro``, ``device`` (``base``).
    """

    name = "kobuki"
    section = "devices.base"
    devices = ("base",)
    shutdown_stage = 1
    heartbeat_s = 1.0
    """The link loop beats while it reads or tries to reopen (at least every 0.25 s)."""

    EXTRA_EVERY = 10
    """Re-ask for versions/UDID every this many packets until they came (kobuki_core)."""
    SAVE_EVERY_S = 0.25
    GYRO_REPORT_S = 1.0
    """``gyro`` goes out this often, and at once when it becomes calibrated."""

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.stats = KobukiStats()
        self.odometry = DiffDriveOdometry(
            use_gyro_heading=self.config.use_gyro_heading,
            gyro_bias=GyroBias(self.config.gyro_calibration_s),
        )
        self._gyro_reported: tuple[float, bool] = (-math.inf, False)
        """When the last GyroStatus went out, and whether it said calibrated."""
        self.clock = BaseClock()
        self.limiter = AccelerationLimiter(
            self.config.linear_accel,
            self.config.linear_decel,
            self.config.angular_accel,
            self.config.angular_decel,
        )
        self.hardware: Version | None = None
        self.firmware: Version | None = None
        self.udid: tuple[int, int, int] | None = None
        self.refused = ""
        """Why this base is never driven (an incompatible firmware); "" if it is not refused."""
        self._ctx: PluginContext | None = None
        self._client: KobukiClient | None = None
        self._command = VelocityCommand.stop(0.0)
        self._command_at = -math.inf
        self._deadman_tripped = True
        self._reported: tuple[bool, str] | None = None
        self._since_extra = self.EXTRA_EVERY
        self._gap_from: tuple[Reading, float] | None = None
        """The reading (and its production time) the next session's first packet must
        continue from, or None."""
        self._saved_at = -math.inf
        self._save_failures = Throttle(60.0)
        self._boot = boot_id()
        self._rng = random.Random()

    @property
    def alive(self) -> bool:
        return self._client is not None and self._client.alive

    # -- commands ---------------------------------------------------------------------

    def target(self, now: float) -> BaseControl:
        """What the base should do now: the last command within the base's limits and
        ramped, or a stop once it is older than deadman_s (or the firmware is not known
        to be compatible)."""
        if now - self._command_at > self.config.deadman_s:
            if not self._deadman_tripped:
                self._deadman_tripped = True
                self.stats.deadman_stops += 1
            self.limiter.reset(now)
            return BaseControl(0, 0)
        cmd = self._command
        if not self.drivable or not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
            self.limiter.reset(now)  # min/max would pass a NaN through as full speed
            return BaseControl(0, 0)
        v = max(-self.config.max_v, min(self.config.max_v, cmd.v))
        omega = max(-self.config.max_omega, min(self.config.max_omega, cmd.omega))
        if self.config.limit_acceleration:
            v, omega = self.limiter.limit(v, omega, now, cmd.source == VelocitySource.SAFETY)
        return velocity_to_base_control(v, omega)

    @property
    def drivable(self) -> bool:
        """A base whose firmware said it is compatible."""
        return self.firmware is not None and not self.refused

    def _target_frame(self) -> bytes:
        target = self.target(time.monotonic())
        return encode_base_control(target.speed_mm_s, target.radius_mm)

    async def _follow_commands(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(BASE_CMD, mode="latest", name="kobuki") as sub:
            async for cmd in sub:
                if not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
                    ctx.log.error("non-finite velocity command; stopping", v=cmd.v, omega=cmd.omega)
                self._command = cmd
                self._command_at = time.monotonic()
                self._deadman_tripped = False
                client = self._client
                # Do not wait up to 20 ms for the next feedback packet (a stop matters).
                if client is not None and client.alive and client.send(self._target_frame()):
                    self.stats.commands_sent += 1

    def emergency_stop(self) -> None:
        """Write a stop frame now, on the open port or by opening the device afresh."""
        port = self._client.port if self._client is not None else None
        if port is not None and not port.stream.closed:
            with contextlib.suppress(OSError):
                os.write(port.fd, STOP_FRAME)  # a bare syscall: safe from any thread
                return
        with contextlib.suppress(OSError, ValueError):
            ser = serial.Serial(self.config.port, self.config.baud, timeout=0, write_timeout=0)
            try:
                ser.write(STOP_FRAME)
            finally:
                ser.close()

    # -- the plugin ---------------------------------------------------------------------

    async def run(self, ctx: PluginContext) -> None:
        self._ctx = ctx
        self._restore(ctx)
        client = KobukiClient(self.config, self.stats, self, ctx.beat, ctx.log)
        self._client = client
        commands = asyncio.create_task(self._follow_commands(ctx), name="kobuki-commands")
        try:
            await client.run()
        finally:
            await cancel_and_wait(commands)
            self._save(ctx)

    def _report(self, up: bool, detail: str) -> None:
        """Publish the base's state when it changed."""
        if self._reported != (up, detail) and self._ctx is not None:
            self._reported = (up, detail)
            self._ctx.device("base", up, detail)

    # -- the link's handler -------------------------------------------------------------

    def link_opened(self) -> None:
        # Ask again on every session: it may be another base, or a re-flashed one.
        self.hardware = self.firmware = self.udid = None
        self._since_extra = self.EXTRA_EVERY
        self.limiter.reset()
        last, produced = self.odometry.last_reading, self.clock.produced_at
        if last is not None and produced is not None:
            self._gap_from = (last, produced)

    def link_alive(self, alive: bool, detail: str) -> None:
        if not alive:
            self.limiter.reset()
            self._report(False, self.refused or detail)
        elif self.drivable:
            self._report(True, f"firmware {self.firmware}")

    def port_missing(self, error: OSError) -> None:
        self._report(False, f"cannot open {self.config.port}: {error}")

    def feedback(self, now: float, packets: list[FeedbackPacket]) -> bytes:
        ctx = self._ctx
        assert ctx is not None
        cores = 0
        for fb in packets:
            self._extras(ctx, fb)
            if fb.core is not None:
                cores += 1
                self._publish(ctx, now, fb.core, fb.inertia)
        if not cores:
            return b""
        if now - self._saved_at >= self.SAVE_EVERY_S:
            self._save(ctx)
        frames = self._target_frame()
        self.stats.commands_sent += 1
        self._since_extra += cores
        missing = self._missing_extras()
        if missing and self._since_extra >= self.EXTRA_EVERY:
            frames += encode_request_extra(missing)
            self._since_extra = 0
        return frames

    def _missing_extras(self) -> int:
        flags = 0
        if self.hardware is None:
            flags |= Extra.HARDWARE_VERSION
        if self.firmware is None:
            flags |= Extra.FIRMWARE_VERSION
        if self.udid is None:
            flags |= Extra.UDID
        return flags

    def _extras(self, ctx: PluginContext, fb: FeedbackPacket) -> None:
        if fb.hardware is not None:
            self.hardware = fb.hardware
        if fb.udid is not None:
            self.udid = fb.udid
        if fb.firmware is None or fb.firmware == self.firmware:
            return
        self.firmware = fb.firmware
        if fb.firmware.major != COMPATIBLE_FIRMWARE_MAJOR:
            self.refused = (
                f"firmware {fb.firmware} is incompatible (major must be "
                f"{COMPATIBLE_FIRMWARE_MAJOR}): not driving this base"
            )
            ctx.log.error("kobuki firmware refused", version=str(fb.firmware), reason=self.refused)
            self._report(False, self.refused)
            return
        self.refused = ""
        ctx.log.info("kobuki firmware", version=str(fb.firmware), hardware=str(self.hardware))
        if self.alive:
            self._report(True, f"firmware {self.firmware}")

    def _publish(
        self, ctx: PluginContext, now: float, core: CoreSensors, inertia: Inertia | None
    ) -> None:
        if self._gap_from is not None:
            last, last_at = self._gap_from
            self._gap_from = None
            why = continuity_break(last, last_at, Reading.of(core), now)
            if why is None:
                ctx.log.info(
                    "odometry continues", gap_s=round(now - last_at, 2), epoch=self.odometry.epoch
                )
            else:
                self._new_frame(ctx, why)
        self.clock.observe(core.timestamp_ms, now)
        if self.odometry.update(core, inertia):
            o = self.odometry
            ctx.bus.publish(ODOM, Odometry(now, o.pose, o.v, o.omega, o.epoch))
            if inertia is not None and self.config.use_gyro_heading:
                self._report_gyro(ctx, now)
        # Every packet: the safety layer must see a press within one 20 ms packet.
        ctx.bus.publish(
            BUMPER,
            Bumper(
                now,
                BumperBits(core.bumper & 0x07),
                CliffBits(core.cliff & 0x07),
                WheelDropBits(core.wheel_drop & 0x03),
            ),
        )

    def _report_gyro(self, ctx: PluginContext, now: float) -> None:
        bias = self.odometry.gyro_bias
        last_at, said_calibrated = self._gyro_reported
        if bias.calibrated == said_calibrated and now - last_at < self.GYRO_REPORT_S:
            return
        if bias.calibrated and not said_calibrated:
            ctx.log.info(
                "gyro calibrated",
                bias_deg_min=round(math.degrees(bias.rate) * 60.0, 3),
                learned_s=round(bias.learned_s, 1),
            )
        self._gyro_reported = (now, bias.calibrated)
        ctx.bus.publish(GYRO, GyroStatus(now, bias.rate, bias.learned_s, bias.calibrated))

    # -- the odom frame across restarts -------------------------------------------------

    def _new_frame(self, ctx: PluginContext, why: str) -> None:
        epoch = self.odometry.epoch
        while epoch in (0, self.odometry.epoch):
            epoch = self._rng.getrandbits(31)
        ctx.log.info("odometry starts a new frame", reason=why, epoch=epoch)
        self.odometry.restart(epoch)
        self.clock.reset()

    def _restore(self, ctx: PluginContext) -> None:
        """Take up the odom frame a previous run saved, if it can be trusted."""
        store = ctx.store
        try:
            saved = store.load_json(STATE_NAME)
            snapshot = None if saved is None else OdomSnapshot.from_json(saved)
        except (StateError, ValueError) as exc:
            self._new_frame(ctx, f"saved odometry unusable: {exc}")
            return
        if snapshot is None:
            self._new_frame(ctx, "no saved odometry")
            return
        if not snapshot.boot or snapshot.boot != self._boot:
            self._new_frame(ctx, "saved odometry is from another boot")
            return
        self.odometry.restore(
            snapshot.pose,
            snapshot.epoch,
            snapshot.reading,
            snapshot.gyro_offset,
            snapshot.gyro_bias,
        )
        self.clock.anchor(snapshot.reading.timestamp_ms, snapshot.produced_at)
        self._gap_from = (snapshot.reading, snapshot.produced_at)

    def _save(self, ctx: PluginContext) -> None:
        last, produced = self.odometry.last_reading, self.clock.produced_at
        if last is None or produced is None:
            return
        o = self.odometry
        snapshot = OdomSnapshot(
            self._boot, produced, last, o.pose, o.gyro_offset, o.epoch, o.gyro_bias.saved
        )
        self._saved_at = time.monotonic()
        try:
            # Not synced to disk: it only has to outlive the process (after a power cut
            # the boot differs and the base restarted anyway).
            ctx.store.save_json(STATE_NAME, snapshot.to_json(), durable=False)
        except OSError as exc:
            suppressed = self._save_failures.allow()
            if suppressed is not None:
                ctx.log.warning("cannot save odometry", error=str(exc), suppressed=suppressed)
