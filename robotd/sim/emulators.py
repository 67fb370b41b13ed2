"""The devices behind each simulated robot's serial ports: an RPLidar and a Kobuki emulator
per robot on pty pairs, fed by the world (:class:`~robotd.sim.world.World`)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import PtyPort
from robotd.sim.rplidar_emu import RplidarEmulator
from robotd.sim.world import World


@dataclass
class Emulators:
    ports: list[PtyPort] = field(default_factory=list)
    lidars: list[RplidarEmulator] = field(default_factory=list)
    bases: list[KobukiEmulator] = field(default_factory=list)
    tasks: list[asyncio.Task[None]] = field(default_factory=list)

    async def stop(self) -> None:
        for task in self.tasks:
            task.cancel()
        for task in self.tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for port in self.ports:
            port.close()


async def start_emulators(world: World, directories: Sequence[Path]) -> Emulators:
    """One lidar and one base emulator per robot, their ports linked as DIR/rplidar and
    DIR/kobuki (what the generated configs name)."""
    emus = Emulators()
    for i, directory in enumerate(directories):
        lidar_port = PtyPort(directory / "rplidar")
        base_port = PtyPort(directory / "kobuki")
        lidar = RplidarEmulator(world.lidar(i), model="A1")
        base = KobukiEmulator(world.base(i))
        emus.ports += [lidar_port, base_port]
        emus.lidars.append(lidar)
        emus.bases.append(base)
        name = world.names[i]
        emus.tasks.append(asyncio.create_task(lidar.serve(lidar_port), name=f"lidar:{name}"))
        emus.tasks.append(asyncio.create_task(base.serve(base_port), name=f"base:{name}"))
    return emus
