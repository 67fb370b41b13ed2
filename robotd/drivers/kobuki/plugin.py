"""The ``kobuki`` plugin: odometry and bumpers from the base, BASE_CMD velocities to it.

It mirrors kobuki_core's loop: every 50 Hz feedback packet updates odometry and the
bumpers, and is answered with the current Base Control command; nothing is sent while the
link is not alive. On top of that sits the deadman of kobuki_node (``cmd_vel_timeout``
0.6 s): the base gets a stop when the velocity mux fell silent, because the firmware itself
holds the last command forever (docs/protocols.md §2.9).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import time
from dataclasses import dataclass

import serial

from robotd.aio import cancel_and_wait
from robotd.config import BaseConfig, RobotConfig
from robotd.drivers.kobuki.motion import DiffDriveOdometry
from robotd.drivers.kobuki.protocol import (
    COMPATIBLE_FIRMWARE_MAJOR,
    STOP_FRAME,
    BaseControl,
    CoreSensors,
    Extra,
    FeedbackPacket,
    Inertia,
    PacketFinder,
    Version,
    decode_feedback,
    encode_base_control,
    encode_request_extra,
    velocity_to_base_control,
)
from robotd.drivers.serial import Backoff, LinkStalled, PortClosed, SerialPort, open_when_present
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    ODOM,
    Bumper,
    BumperBits,
    CliffBits,
    Odometry,
    VelocityCommand,
    WheelDropBits,
)
from robotd.plugins import Plugin, PluginContext


@dataclass
class KobukiStats:
    packets: int = 0
    bad_checksum: int = 0
    bad_length: int = 0
    bytes_skipped: int = 0
    malformed_sub_payloads: int = 0
    commands_sent: int = 0
    deadman_stops: int = 0
    link_timeouts: int = 0
    connects: int = 0
    link_errors: int = 0


class KobukiPlugin(Plugin):
    """Odometry and bumpers from the base; BASE_CMD velocities to it."""

    name = "kobuki"
    devices = ("base",)
    shutdown_stage = 1

    BACKOFF_MIN_S = 0.05
    EXTRA_EVERY = 10
    """Re-ask for versions/UDID every this many packets until they came (kobuki_core)."""

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg: BaseConfig = robot.devices.base
        self.stats = KobukiStats()
        self.odometry = DiffDriveOdometry(use_gyro_heading=self.cfg.use_gyro_heading)
        self.hardware: Version | None = None
        self.firmware: Version | None = None
        self.udid: tuple[int, int, int] | None = None
        self.alive = False
        self._command = VelocityCommand.stop(0.0)
        self._command_at = -math.inf
        self._port: SerialPort | None = None
        self._deadman_tripped = True

    # -- commands ---------------------------------------------------------------------

    def target(self, now: float) -> BaseControl:
        """What the base should do now: the last command within the base's limits, or a
        stop once it is older than deadman_s."""
        if now - self._command_at > self.cfg.deadman_s:
            if not self._deadman_tripped:
                self._deadman_tripped = True
                self.stats.deadman_stops += 1
            return BaseControl(0, 0)
        cmd = self._command
        if not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
            return BaseControl(0, 0)  # min/max would pass a NaN through as full speed
        v = max(-self.cfg.max_v, min(self.cfg.max_v, cmd.v))
        omega = max(-self.cfg.max_omega, min(self.cfg.max_omega, cmd.omega))
        return velocity_to_base_control(v, omega)

    def _send_target(self, port: SerialPort) -> None:
        target = self.target(time.monotonic())
        port.write(encode_base_control(target.speed_mm_s, target.radius_mm))
        self.stats.commands_sent += 1

    async def _follow_commands(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(BASE_CMD, mode="latest", name="kobuki") as sub:
            async for cmd in sub:
                if not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
                    ctx.log.error("non-finite velocity command; stopping", v=cmd.v, omega=cmd.omega)
                self._command = cmd
                self._command_at = time.monotonic()
                self._deadman_tripped = False
                port = self._port
                if self.alive and port is not None and not port.stream.closed:
                    # Do not wait up to 20 ms for the next feedback packet (a stop matters).
                    with contextlib.suppress(PortClosed):
                        self._send_target(port)

    def emergency_stop(self) -> None:
        """Write a stop frame now, on the open port or by opening the device afresh."""
        port = self._port
        if port is not None and not port.stream.closed:
            with contextlib.suppress(OSError):
                os.write(port.fd, STOP_FRAME)  # a bare syscall: safe from any thread
                return
        with contextlib.suppress(OSError, ValueError):
            ser = serial.Serial(self.cfg.port, self.cfg.baud, timeout=0, write_timeout=0)
            try:
                ser.write(STOP_FRAME)
            finally:
                ser.close()

    # -- link ---------------------------------------------------------------------------

    async def run(self, ctx: PluginContext) -> None:
        commands = asyncio.create_task(self._follow_commands(ctx), name="kobuki-commands")
        try:
            await self._connect_loop(ctx)
        finally:
            await cancel_and_wait(commands)

    async def _connect_loop(self, ctx: PluginContext) -> None:
        backoff = Backoff(self.BACKOFF_MIN_S, self.cfg.reconnect_max_s)
        announce: bool = True

        def missing(exc: OSError) -> None:
            ctx.device("base", False, f"cannot open {self.cfg.port}: {exc}")
            ctx.log.warning("base port unavailable", port=self.cfg.port, error=str(exc))

        while True:
            port = await open_when_present(
                self.cfg.port, self.cfg.baud, backoff, missing if announce else None
            )
            self.stats.connects += 1
            self._port = port
            packets_before = self.stats.packets
            try:
                await self._session(ctx, port)
            except (PortClosed, LinkStalled) as exc:
                self.stats.link_errors += 1
                ctx.log.warning("base link lost", error=str(exc), kind=type(exc).__name__)
            finally:
                if not port.stream.closed:
                    with contextlib.suppress(PortClosed):
                        port.write(STOP_FRAME)  # last word to the base: stop
                self._port = None
                port.close()
                if self.alive:
                    self.alive = False
                    ctx.device("base", False, "link lost")
            announce = False  # the loss was logged; the port's absence needs no second line
            if self.stats.packets > packets_before:
                backoff.reset()
            await backoff.wait()

    async def _session(self, ctx: PluginContext, port: SerialPort) -> None:
        finder = PacketFinder()
        self.odometry.rebase()
        last_valid = time.monotonic()
        since_extra = self.EXTRA_EVERY
        while True:
            limit = self.cfg.link_timeout_s if self.alive else self.cfg.reopen_after_s
            wait = last_valid + limit - time.monotonic()
            if wait <= 0:
                if not self.alive:
                    raise LinkStalled(f"no valid packet for {self.cfg.reopen_after_s} s")
                # kobuki_core: not alive after link_timeout without a valid packet, and
                # then nothing is sent until the base talks again. One stop first: the
                # firmware holds the last command, and the other direction may still work.
                self.alive = False
                self.stats.link_timeouts += 1
                ctx.device("base", False, "no feedback")
                port.write(STOP_FRAME)
                continue
            try:
                async with asyncio.timeout(wait):
                    data = await port.read()
            except TimeoutError:
                continue
            payloads = finder.feed(data)
            self._count(finder)
            for payload in payloads:
                fb = decode_feedback(payload)
                self.stats.malformed_sub_payloads += fb.malformed
                self._extras(ctx, fb)
                if fb.core is None:
                    continue
                now = time.monotonic()
                last_valid = now
                self._publish(ctx, now, fb.core, fb.inertia)
                if not self.alive:
                    self.alive = True
                    ctx.device("base", True, f"firmware {self.firmware}" if self.firmware else "")
                self._send_target(port)
                since_extra += 1
                if self._missing_extras() and since_extra >= self.EXTRA_EVERY:
                    port.write(encode_request_extra(self._missing_extras()))
                    since_extra = 0

    def _count(self, finder: PacketFinder) -> None:
        s = self.stats
        s.packets += finder.packets
        s.bad_checksum += finder.bad_checksum
        s.bad_length += finder.bad_length
        s.bytes_skipped += finder.bytes_skipped
        finder.packets = finder.bad_checksum = finder.bad_length = finder.bytes_skipped = 0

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
        if fb.firmware is not None:
            if self.firmware is None:
                ctx.log.info(
                    "kobuki firmware", version=str(fb.firmware), hardware=str(self.hardware)
                )
                if fb.firmware.major != COMPATIBLE_FIRMWARE_MAJOR:
                    ctx.log.error(
                        "kobuki firmware major version is not 1; kobuki_core would refuse it",
                        version=str(fb.firmware),
                    )
            self.firmware = fb.firmware

    def _publish(
        self, ctx: PluginContext, now: float, core: CoreSensors, inertia: Inertia | None
    ) -> None:
        if self.odometry.update(core, inertia):
            o = self.odometry
            ctx.bus.publish(ODOM, Odometry(now, o.pose, o.v, o.omega))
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
