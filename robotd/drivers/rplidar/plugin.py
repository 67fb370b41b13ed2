"""The ``rplidar`` plugin: the host flow of docs/protocols.md §1.10 (health, RESET on
protection stop, motor, SCAN, health re-check when samples stop, reconnect with backoff),
publishing one ``Scan`` per revolution in base_link on SCAN.

The lidar is reported up (DeviceStatus) while it publishes revolutions: no sample for
``sample_timeout_s``, or samples that make no revolution for twice that, report it down
with the reason, and it is up again with the next revolution. EXPRESS_SCAN needs firmware
1.17 (docs/protocols.md §1.3): an older lidar configured for it scans in standard mode,
with one warning, rather than never scanning.
"""

from __future__ import annotations

import asyncio
import time

from robotd.config import RobotConfig
from robotd.drivers.rplidar.client import LidarError, Motor, RplidarClient, RplidarStats
from robotd.drivers.rplidar.config import LidarConfig
from robotd.drivers.rplidar.protocol import (
    CapsuleDecoder,
    DeviceInfo,
    Health,
    HealthStatus,
    SampleDecoder,
    SampleRate,
)
from robotd.drivers.rplidar.revolutions import RevolutionAssembler, in_sequence, revolution_to_scan
from robotd.drivers.serial import Backoff, LinkStalled, PortClosed, SerialPort, open_when_present
from robotd.log import Throttle
from robotd.messages import SCAN
from robotd.plugins import Plugin, PluginContext


class RplidarPlugin(Plugin[LidarConfig]):
    """The RPLidar's link: one ``Scan`` per revolution from the lidar at ``devices.lidar.port``.

    Reads nothing. Publishes ``scan``, ``device`` (``lidar``).
    """

    name = "rplidar"
    section = "devices.lidar"
    devices = ("lidar",)
    shutdown_stage = 1

    BACKOFF_MIN_S = 0.05

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.stats = RplidarStats()
        self.info: DeviceInfo | None = None
        self.health: Health | None = None
        self.sample_rate: SampleRate | None = None
        self.express = False
        """EXPRESS_SCAN in use: configured, and the firmware has it."""
        self._reported: tuple[bool, str] | None = None
        self._streamed = False
        self._timeouts = Throttle(60.0)

    async def run(self, ctx: PluginContext) -> None:
        backoff = Backoff(self.BACKOFF_MIN_S, self.config.reconnect_max_s)
        announce = True

        def missing(exc: OSError) -> None:
            self._report(ctx, False, f"cannot open {self.config.port}: {exc}")
            ctx.log.warning("lidar port unavailable", port=self.config.port, error=str(exc))

        while True:
            port = await open_when_present(
                self.config.port, self.config.baud, backoff, missing if announce else None
            )
            self.stats.connects += 1
            self._streamed = False
            try:
                await self._session(ctx, port)
            except (PortClosed, LinkStalled, LidarError) as exc:
                self.stats.link_errors += 1
                ctx.log.warning("lidar link lost", error=str(exc), kind=type(exc).__name__)
                self._report(ctx, False, str(exc))
                announce = False
            finally:
                port.close()
            if self._streamed:
                backoff.reset()
                announce = False
            await backoff.wait()

    def _report(self, ctx: PluginContext, up: bool, detail: str) -> None:
        """Publish the lidar's state when it changed."""
        if self._reported != (up, detail):
            self._reported = (up, detail)
            ctx.device("lidar", up, detail)

    async def _start(self, client: RplidarClient, motor: Motor | None) -> Motor:
        """Health (with RESET on protection stop), info, motor, SCAN (§1.10 steps 1-2)."""
        health = await client.get_health()
        if health.status == HealthStatus.ERROR:
            await client.reset()
            health = await client.get_health()
            if health.status == HealthStatus.ERROR:
                raise LidarError(f"protection stop persists after RESET (code {health.error_code})")
        self.health = health
        if motor is None:
            info = await client.get_info()
            self.info = info
            pwm_capable = False
            if info.major >= 2:
                try:
                    pwm_capable = bool(await client.get_acc_board_flag() & 1)
                except LinkStalled:
                    pwm_capable = False
            if info.firmware >= (1, 17):
                self.sample_rate = await client.get_samplerate()
            self.express = self.config.scan_mode == "express" and info.firmware >= (1, 17)
            motor = Motor(client.port, pwm_capable, self.config.motor_pwm)
        motor.start()
        await client.start_scan(express=self.express)
        return motor

    async def _session(self, ctx: PluginContext, port: SerialPort) -> None:
        """Start the lidar and publish its revolutions until the link fails."""
        client = RplidarClient(port, self.stats, self.config.request_timeout_s)
        assembler = RevolutionAssembler()
        motor: Motor | None = None
        try:
            motor = await self._start(client, None)
            info = self.info
            assert info is not None
            decoder = CapsuleDecoder() if self.express else SampleDecoder()
            ctx.log.info(
                "lidar scanning",
                model=info.model_name,
                firmware=info.firmware,
                mode="express" if self.express else "standard",
                pwm=motor.pwm_capable,
                dtr=motor.dtr_supported,  # False on a pty: no modem lines
                health=self.health,
            )
            if self.config.scan_mode == "express" and not self.express:
                ctx.log.warning(
                    "lidar firmware has no EXPRESS_SCAN (needs 1.17): standard scan instead",
                    firmware=info.firmware,
                )
            if info.major != int(self.config.model[1]):
                ctx.log.warning("lidar model differs from config", found=info.model_name)
            if self.health is not None and self.health.status == HealthStatus.WARNING:
                ctx.log.warning("lidar health warning", code=self.health.error_code)
            base = (self.stats.samples, self.stats.bytes_skipped)
            base_revs = (self.stats.revolutions, self.stats.revolutions_dropped)
            progress = time.monotonic()
            while True:
                # Samples must keep coming, and must keep making revolutions: line noise
                # that only decodes to bogus samples is a stall too.
                now = time.monotonic()
                wait = min(
                    self.config.sample_timeout_s, progress + 2 * self.config.sample_timeout_s - now
                )
                try:
                    if wait <= 0:
                        raise TimeoutError
                    async with asyncio.timeout(wait):
                        data = await client.read_stream()
                except TimeoutError:
                    # §1.10 step 4: samples stopped; ask for health (it ends the scan),
                    # restart. No answer at all raises LinkStalled: reconnect.
                    self.stats.sample_timeouts += 1
                    silent = round(time.monotonic() - progress, 1)
                    suppressed = self._timeouts.allow()
                    if suppressed is not None:
                        ctx.log.warning(
                            "lidar samples timed out; checking health",
                            silent_s=silent,
                            suppressed=suppressed,
                        )
                    if self._reported is None or self._reported[0]:  # once per outage
                        self._report(ctx, False, f"no revolution for {silent} s")
                    decoder.reset()
                    assembler.reset()
                    motor = await self._start(client, motor)
                    progress = time.monotonic()
                    continue
                now = time.monotonic()
                samples = decoder.feed(data)
                revs = assembler.feed(samples, now)
                self.stats.samples = base[0] + decoder.samples
                self.stats.bytes_skipped = base[1] + decoder.bytes_skipped
                self.stats.revolutions = base_revs[0] + assembler.revolutions
                self.stats.revolutions_dropped = base_revs[1] + assembler.dropped
                for rev in revs:
                    progress = now
                    plausible = in_sequence(rev.samples.angle_deg)
                    self.stats.samples_out_of_sequence += int((~plausible).sum())
                    scan = revolution_to_scan(
                        rev,
                        self.config.mount_yaw_deg,
                        self.config.range_min,
                        self.config.range_max,
                        self.config.mount_x,
                        self.config.mount_y,
                        plausible,
                    )
                    ctx.bus.publish(SCAN, scan)
                    self._streamed = True
                    self._report(ctx, True, info.model_name)
        finally:
            if not port.stream.closed:
                # §1.10 step 5: STOP, wait ≥1 ms, motor off. Best effort: the port may
                # be half gone, and a cancelled task gets no second chance.
                try:
                    await client.stop()
                    if motor is not None:
                        motor.stop()
                except (PortClosed, OSError) as exc:
                    ctx.log.debug("lidar stop failed", error=str(exc))
