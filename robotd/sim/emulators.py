"""The devices behind each simulated robot's serial ports: an RPLidar and a Kobuki emulator
per robot on pty pairs, fed by the world (:class:`~robotd.sim.world.World`), and the faults
a fault injector can put on them.

Fault hooks (each returns at once; what it undoes later is scheduled on the running loop
and cancelled by :meth:`Emulators.stop`). ``robot`` is the world's index, ``device`` is
``"lidar"`` or ``"base"``:

- :meth:`Emulators.unplug` ``(robot, device, seconds)``: the USB adapter is pulled out and
  plugged back ``seconds`` later (the device node goes away, as on a real robot; the base
  keeps running on its battery and holds its last command, the lidar loses its power);
- :meth:`Emulators.freeze` ``(robot, device, seconds)``: the device stays enumerated but
  says nothing (a hung firmware; a frozen base still obeys commands);
- :meth:`Emulators.line_noise` ``(robot, device, seconds, rate, seed)``: both directions
  of the cable are damaged for ``seconds`` (:class:`~robotd.sim.pty.LineNoise`);
- :meth:`Emulators.power_cycle_base` ``(robot, off_s)``: the base is switched off and on.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import LineNoise, PtyPort
from robotd.sim.rplidar_emu import RplidarEmulator, battery_drift
from robotd.sim.world import World

Device = Literal["lidar", "base"]


@dataclass
class Emulators:
    lidar_ports: list[PtyPort] = field(default_factory=list)
    base_ports: list[PtyPort] = field(default_factory=list)
    lidars: list[RplidarEmulator] = field(default_factory=list)
    bases: list[KobukiEmulator] = field(default_factory=list)
    tasks: list[asyncio.Task[None]] = field(default_factory=list)
    _timers: list[asyncio.TimerHandle] = field(default_factory=list)

    @property
    def ports(self) -> list[PtyPort]:
        return [*self.lidar_ports, *self.base_ports]

    def port(self, robot: int, device: Device) -> PtyPort:
        return (self.lidar_ports if device == "lidar" else self.base_ports)[robot]

    def _later(self, seconds: float, undo: Callable[[], None]) -> None:
        loop = asyncio.get_running_loop()
        self._timers = [t for t in self._timers if not t.cancelled() and t.when() > loop.time()]
        self._timers.append(loop.call_later(max(0.0, seconds), undo))

    def unplug(self, robot: int, device: Device, seconds: float) -> None:
        """Pull the device's USB adapter out now and plug it back after ``seconds``."""
        port = self.port(robot, device)
        port.vanish()
        self._later(seconds, port.reappear)

    def freeze(self, robot: int, device: Device, seconds: float) -> None:
        """The device says nothing for ``seconds`` (its port stays)."""
        emu = self.lidars[robot] if device == "lidar" else self.bases[robot]
        emu.freeze()
        self._later(seconds, emu.thaw)

    def line_noise(
        self, robot: int, device: Device, seconds: float, rate: float = 0.2, seed: int = 0
    ) -> LineNoise:
        """Damage a ``rate`` share of the writes both ways on the device's cable for
        ``seconds``; returns the corruptor (its counts say what it did)."""
        port = self.port(robot, device)
        noise = LineNoise(seed, rate)
        port.corrupt_out = port.corrupt_in = noise

        def clean() -> None:
            if port.corrupt_out is noise:
                port.corrupt_out = port.corrupt_in = None

        self._later(seconds, clean)
        return noise

    def power_cycle_base(self, robot: int, off_s: float) -> None:
        """Switch robot ``robot``'s base off for ``off_s`` seconds and on again."""
        self.bases[robot].power_cycle(off_s)

    async def stop(self) -> None:
        for timer in self._timers:
            timer.cancel()
        for task in self.tasks:
            task.cancel()
        for task in self.tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for port in self.ports:
            port.close()


async def start_emulators(
    world: World, directories: Sequence[Path], realistic: bool = True
) -> Emulators:
    """One lidar and one base emulator per robot, their ports linked as DIR/rplidar and
    DIR/kobuki (what the generated configs name). ``realistic``: the lidar's motor drifts
    with its battery and its first revolution is partial (see robotd/sim/rplidar_emu.py)."""
    emus = Emulators()
    for i, directory in enumerate(directories):
        lidar_port = PtyPort(directory / "rplidar")
        base_port = PtyPort(directory / "kobuki")
        lidar = RplidarEmulator(
            world.lidar(i),
            model="A1",
            motor=battery_drift() if realistic else None,
            partial_first=realistic,
            seed=i,
        )
        base = KobukiEmulator(world.base(i))
        emus.lidar_ports.append(lidar_port)
        emus.base_ports.append(base_port)
        emus.lidars.append(lidar)
        emus.bases.append(base)
        name = world.names[i]
        emus.tasks.append(asyncio.create_task(lidar.serve(lidar_port), name=f"lidar:{name}"))
        emus.tasks.append(asyncio.create_task(base.serve(base_port), name=f"base:{name}"))
    return emus
