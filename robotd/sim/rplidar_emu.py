"""A byte-exact RPLidar on the master side of a pty (docs/protocols.md §1).

A1 by default (GET_INFO as a real A1M8: model 0x18, firmware 1.29, hardware 7; motor on
DTR, which a pty cannot carry, so the A1 streams regardless); "A2" adds the accessory
board: GET_ACC_BOARD_FLAG answers bit0, and samples flow only while SET_MOTOR_PWM > 0;
"A1-fw1.15" is an old A1 without GET_SAMPLERATE and EXPRESS_SCAN (both firmware 1.17),
which it ignores like any unknown request. SCAN samples are paced at a fixed sample rate
(the source's samples per revolution times its scan rate) in ~10 ms bursts, as they would
trickle out of a 115200-baud line. Any request other than SET_MOTOR_PWM ends the scan
(§1.4). RESET stops everything and prints the text banner a real A1 prints (§1.10).
EXPRESS_SCAN sends the same samples in legacy 84-byte capsules. GET_LIDAR_CONF is not
emulated (ignored, as an older firmware would).

What real devices add, each optional (off by default, so tests see exact revolutions):

- ``motor``: the motor's speed over time as a fraction of the source's scan rate (see
  :func:`battery_drift`). The sample rate stays, so a slower motor makes longer
  revolutions; each emitted sample is the source's nearest one at or below its angle.
- ``partial_first``: the first revolution after SCAN starts where the head happens to be
  (a random angle, with S=1), so it is short.

An unplugged port (:meth:`~robotd.sim.pty.PtyPort.vanish`) powers the lidar off: the scan
ends; plugged back, it is a freshly powered lidar waiting for requests.

    emu = RplidarEmulator(source, model="A1")
    await emu.serve(port)        # until cancelled
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robotd.drivers.rplidar.protocol import (
    ACC_BOARD_DESCRIPTOR,
    CAPSULE_SAMPLES,
    EXPRESS_DESCRIPTOR,
    HEALTH_DESCRIPTOR,
    INFO_DESCRIPTOR,
    SAMPLERATE_DESCRIPTOR,
    SCAN_DESCRIPTOR,
    Capsule,
    Cmd,
    DeviceInfo,
    Health,
    HealthStatus,
    Request,
    RequestParser,
    SampleRate,
    encode_acc_board_flag,
    encode_samples,
)
from robotd.sim.notify import Changes
from robotd.sim.pty import PtyPort
from robotd.sim.sources import LidarRevolution, LidarSource

DEFAULT_SERIAL = bytes(range(0x10, 0x20))


@dataclass(frozen=True)
class LidarModel:
    info: DeviceInfo
    accessory_board: bool
    sample_rate: SampleRate | None
    """GET_SAMPLERATE's answer; None for a firmware before 1.17, which ignores it."""
    express: bool
    """EXPRESS_SCAN (firmware 1.17 on)."""


MODELS = {
    "A1": LidarModel(
        DeviceInfo(0x18, (1, 29), 7, DEFAULT_SERIAL), False, SampleRate(500, 250), True
    ),
    "A2": LidarModel(
        DeviceInfo(0x28, (1, 27), 5, DEFAULT_SERIAL), True, SampleRate(500, 250), True
    ),
    "A1-fw1.15": LidarModel(DeviceInfo(0x18, (1, 15), 5, DEFAULT_SERIAL), False, None, False),
}


def battery_drift(
    droop_per_min: float = 0.01, wobble: float = 0.02, period_s: float = 7.0
) -> Callable[[float], float]:
    """An A1's motor speed (a fraction of nominal) ``t`` seconds after power-up: it falls
    by ``droop_per_min`` a minute as the battery drains (never under a third) and wobbles
    by ±``wobble`` with ``period_s``."""

    def speed(t: float) -> float:
        droop = max(1.0 / 3.0, 1.0 - droop_per_min * t / 60.0)
        return droop * (1.0 + wobble * math.sin(2.0 * math.pi * t / period_s))

    return speed


BURST_S = 0.01
INTER_BYTE_TIMEOUT_S = 0.05
"""A request whose bytes stop coming for this long is dropped, so a garbage A5 with a
large SIZE cannot swallow the requests after it."""
RESET_DELAY_S = 0.01


class RplidarEmulator:
    def __init__(
        self,
        source: LidarSource,
        model: str = "A1",
        clock: Callable[[], float] = time.monotonic,
        motor: Callable[[float], float] | None = None,
        partial_first: bool = False,
        seed: int = 0,
    ) -> None:
        if model not in MODELS:
            raise ValueError(f"unknown lidar model {model!r} (known: {', '.join(MODELS)})")
        self.source = source
        self.model = MODELS[model]
        self.clock = clock
        self.motor = motor
        """Motor speed as a fraction of nominal at t s after power-up (module doc)."""
        self.partial_first = partial_first
        self._rng = random.Random(seed)
        self._powered_at = clock()
        self.health = Health(HealthStatus.GOOD)
        self.stuck_error = False
        """If set, a protection stop survives RESET (a hardware failure)."""
        self.pwm = 0
        self.commands: list[Request] = []
        self.parser = RequestParser()
        self.samples_sent = 0
        self.revolutions_sent = 0
        self.changes = Changes()
        """Notified after every request handled and every revolution sent."""
        self._frozen = asyncio.Event()
        self._frozen.set()
        self._motor = asyncio.Event()
        self._stream: asyncio.Task[None] | None = None
        self._pending: set[asyncio.Task[None]] = set()

    @property
    def banner(self) -> bytes:
        info = self.model.info
        major, minor = info.firmware
        return (
            f"RP LIDAR System.\r\nFirmware Ver {major}.{minor:02d} - rc0, "
            f"HW Ver {info.hardware}\r\nModel: {info.model:02X}\r\n"
        ).encode()

    def freeze(self) -> None:
        """Go silent (a stalled device): no answers, no samples, until :meth:`thaw`."""
        self._frozen.clear()

    def thaw(self) -> None:
        self._frozen.set()

    def interrupt_scan(self) -> None:
        """The scan dies without a request (the host then sees samples time out)."""
        self._stop_stream()

    def power_up(self) -> None:
        """The state after power-on (and after the port re-appears)."""
        self._stop_stream()
        self.pwm = 0
        self._motor.clear()
        self.parser = RequestParser()
        self._powered_at = self.clock()

    def _turn(self, now: float) -> tuple[npt.NDArray[np.intp], LidarRevolution, float]:
        """The source's revolution at ``now`` as the motor makes it: indices of the source
        samples emitted (one per sample period, nearest at or below each angle), the
        revolution, and the sample period."""
        rev = self.source.revolution(now)
        n_src = int(rev.angles_deg.shape[0])
        sample_s = 1.0 / (self.source.scan_rate_hz * max(n_src, 1))
        speed = self.motor(now - self._powered_at) if self.motor is not None else 1.0
        n = max(8, round(n_src / speed)) if n_src else 0
        return (np.arange(n, dtype=np.intp) * n_src) // max(n, 1), rev, sample_s

    async def serve(self, port: PtyPort) -> None:
        generation = port.generation
        last = self.clock()
        try:
            while True:
                data = await port.read()
                await self._frozen.wait()
                now = self.clock()
                if now - last > INTER_BYTE_TIMEOUT_S:
                    self.parser.discard_partial()
                last = now
                if port.generation != generation:
                    generation = port.generation
                    self.power_up()
                for req in self.parser.feed(data):
                    self.commands.append(req)
                    self._handle(req, port)
                    self.changes.notify()
        finally:
            self._stop_stream()
            for task in list(self._pending):
                task.cancel()

    def _reply(self, port: PtyPort, descriptor: bytes, payload: bytes) -> None:
        port.write(descriptor + payload)

    def _handle(self, req: Request, port: PtyPort) -> None:
        cmd = req.cmd
        if cmd == Cmd.SET_MOTOR_PWM:
            if self.model.accessory_board and len(req.payload) == 2:
                self.pwm = min(int.from_bytes(req.payload, "little"), 1023)
                if self.pwm:
                    self._motor.set()
                else:
                    self._motor.clear()
            return
        self._stop_stream()
        if cmd == Cmd.GET_INFO:
            self._reply(port, INFO_DESCRIPTOR.encode(), self.model.info.encode())
        elif cmd == Cmd.GET_HEALTH:
            self._reply(port, HEALTH_DESCRIPTOR.encode(), self.health.encode())
        elif cmd == Cmd.GET_SAMPLERATE and self.model.sample_rate is not None:
            self._reply(port, SAMPLERATE_DESCRIPTOR.encode(), self.model.sample_rate.encode())
        elif cmd == Cmd.GET_ACC_BOARD_FLAG and self.model.accessory_board:
            self._reply(port, ACC_BOARD_DESCRIPTOR.encode(), encode_acc_board_flag(1))
        elif cmd in (Cmd.SCAN, Cmd.FORCE_SCAN):
            port.write(SCAN_DESCRIPTOR.encode())
            self._stream = asyncio.create_task(self._stream_samples(port), name="rplidar-emu-scan")
        elif cmd == Cmd.EXPRESS_SCAN and len(req.payload) == 5 and self.model.express:
            port.write(EXPRESS_DESCRIPTOR.encode())
            self._stream = asyncio.create_task(
                self._stream_capsules(port), name="rplidar-emu-express"
            )
        elif cmd == Cmd.RESET:
            task = asyncio.create_task(self._reset(port), name="rplidar-emu-reset")
            self._pending.add(task)
            task.add_done_callback(self._pending.discard)

    def _stop_stream(self) -> None:
        if self._stream is not None:
            self._stream.cancel()
            self._stream = None

    async def _reset(self, port: PtyPort) -> None:
        self.power_up()
        if not self.stuck_error:
            self.health = Health(HealthStatus.GOOD)
        await asyncio.sleep(RESET_DELAY_S)  # the reboot takes a moment
        port.write(self.banner)

    def _first_from(self, n: int) -> int:
        """Where the first revolution after a start begins: where the head happens to be."""
        return self._rng.randrange(n) if self.partial_first and n > 1 else 0

    async def _stream_samples(self, port: PtyPort) -> None:
        """Revolutions from the source, each spread over its samples at the sample rate."""
        generation = port.generation
        first = True
        deadline = self.clock()
        while port.generation == generation:  # unplugged: the lidar lost its power
            if self.model.accessory_board:
                await self._motor.wait()  # SCAN waits for a spinning motor (§1.10)
            picks, rev, sample_s = self._turn(self.clock())
            if first:
                picks = picks[self._first_from(len(picks)) :]
            n = int(picks.shape[0])
            if n == 0:
                await asyncio.sleep(1.0 / self.source.scan_rate_hz)
                continue
            start = np.zeros(n, dtype=np.bool_)
            start[0] = True
            data = encode_samples(
                start, rev.quality[picks], rev.angles_deg[picks], rev.distances_mm[picks]
            )
            burst = max(1, round(BURST_S / sample_s))
            if first:
                deadline = self.clock()
                first = False
            for i in range(0, n, burst):
                j = min(n, i + burst)
                deadline += sample_s * (j - i)
                delay = deadline - self.clock()
                if delay > 0:
                    await asyncio.sleep(delay)
                await self._frozen.wait()
                port.write(data[5 * i : 5 * j])
                self.samples_sent += j - i
            self.revolutions_sent += 1
            self.changes.notify()

    async def _stream_capsules(self, port: PtyPort) -> None:
        """The same samples in legacy express capsules of 32 (§1.9): the capsule's start
        angle, and per sample dθ = start + k·Δ/32 − angle (q3, clipped to 0..63)."""
        generation = port.generation
        angles = np.zeros(0)
        dists = np.zeros(0)
        first = True
        deadline = self.clock()
        k = np.arange(CAPSULE_SAMPLES, dtype=np.float64)
        while port.generation == generation:
            if self.model.accessory_board:
                await self._motor.wait()
            picks, rev, sample_s = self._turn(self.clock())
            if first:
                picks = picks[self._first_from(len(picks)) :]
            angles = np.concatenate((angles, rev.angles_deg[picks]))
            dists = np.concatenate((dists, rev.distances_mm[picks]))
            while angles.shape[0] > CAPSULE_SAMPLES:
                start_q6 = round(angles[0] * 64.0) % (360 * 64)
                next_q6 = round(angles[CAPSULE_SAMPLES] * 64.0) % (360 * 64)
                delta = ((next_q6 - start_q6) % (360 * 64)) / 64.0
                raw = start_q6 / 64.0 + k * delta / CAPSULE_SAMPLES
                lag = (raw - angles[:CAPSULE_SAMPLES] + 180.0) % 360.0 - 180.0
                capsule = Capsule(
                    start_q6,
                    first,
                    np.round(dists[:CAPSULE_SAMPLES]).astype(np.int64),
                    np.clip(np.round(lag * 8.0), 0, 63).astype(np.int64),
                )
                angles, dists = angles[CAPSULE_SAMPLES:], dists[CAPSULE_SAMPLES:]
                deadline += CAPSULE_SAMPLES * sample_s
                delay = deadline - self.clock()
                if delay > 0:
                    await asyncio.sleep(delay)
                await self._frozen.wait()
                port.write(capsule.encode())
                first = False
                self.samples_sent += CAPSULE_SAMPLES
            self.revolutions_sent += 1
            self.changes.notify()
