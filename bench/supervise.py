"""The stop chain without the world: how long after a daemon is killed (SIGKILL) or frozen
(SIGSTOP) the base hears its first zero-velocity frame.

A real daemon (``robotd --config``, the centre plugin only: no devices) runs under the
simulator's systemd (:class:`robotd.sim.supervisor.DaemonUnit`, the settings of
``deploy/robotd.service``); its config names a pty as the base's port, and the bench reads
that pty for the Base Control frames ``robotd base stop`` (``ExecStopPost=``) sends. Each
fault is repeated; the figures are medians, with the chain's steps from the event log
(death noticed, ExecStopPost started) beside them, measured in the same run.

    .venv/bin/python bench/supervise.py [--kills N] [--stops N]

Run it under the shared lock (flock /work/locks/cpu ...): it measures latencies.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.cli import SUBCOMMANDS
from robotd.sim.pty import PtyPort
from robotd.sim.supervisor import DaemonUnit, EventLog, UnitSettings

STOP_FRAME_START = bytes([0xAA, 0x55])


class Base:
    """The base's end of the pty: when each Kobuki packet arrived (monotonic)."""

    def __init__(self, port: PtyPort) -> None:
        self.port = port
        self.heard: list[float] = []
        self.changed = asyncio.Event()

    async def listen(self) -> None:
        while True:
            if STOP_FRAME_START in await self.port.read():
                self.heard.append(time.monotonic())
                self.changed.set()

    async def first_after(self, t0: float) -> float:
        while True:
            later = [t for t in self.heard if t > t0]
            if later:
                return later[0]
            self.changed.clear()
            await self.changed.wait()


async def one_fault(
    unit: DaemonUnit, base: Base, events: EventLog, sig: signal.Signals
) -> dict[str, float]:
    async with asyncio.timeout(60):
        await unit.changes.wait_until(lambda: unit.ready.is_set())
    await asyncio.sleep(1.5)  # a ping or two: the watchdog's phase differs between faults
    pid = unit.pid
    if pid is None:
        raise RuntimeError(f"the daemon died by itself: {events.records[-3:]}")
    seen = len(events.records)
    t0 = time.monotonic()
    os.kill(pid, sig)
    async with asyncio.timeout(30):
        t_frame = await base.first_after(t0)
        await unit.changes.wait_until(
            lambda: any(e["event"] == "base_stop" for e in events.records[seen:])
        )
    after = events.records[seen:]
    died = next(e["t"] for e in after if e["event"] == "died")
    stop = next(e for e in after if e["event"] == "base_stop")
    async with asyncio.timeout(60):
        await unit.changes.wait_until(lambda: unit.ready.is_set() and unit.pid != pid)
    return {
        "frame_s": t_frame - t0,
        "died_s": died - t0,
        "stop_post_started_s": stop["t"] - stop["took_s"] - t0,
    }


async def run(kills: int, stops: int) -> None:
    settings = UnitSettings.shipped()
    with tempfile.TemporaryDirectory(prefix="bench-supervise-") as tmp:
        directory = Path(tmp)
        port = PtyPort(directory / "kobuki")
        config = directory / "robot.yaml"
        config.write_text(
            f"name: lyon\nstate_dir: {directory / 'state'}\npipeline: [center]\ncritical: []\n"
            f"devices: {{base: {{port: {directory / 'kobuki'}}}}}\n"
        )
        events = EventLog(None)
        robotd = [sys.executable, "-m", "robotd"]
        stop_post = [str(config) if a == settings.config else a for a in settings.stop_post]
        unit = DaemonUnit(
            "lyon",
            [*robotd, "--config", str(config)],
            [*robotd, *stop_post],
            directory=directory,
            settings=settings,
            events=events,
        )
        task = asyncio.create_task(unit.run())
        base = Base(port)
        listener = asyncio.create_task(base.listen())
        try:
            results: dict[str, list[dict[str, float]]] = {"SIGKILL": [], "SIGSTOP": []}
            for sig, n in ((signal.SIGKILL, kills), (signal.SIGSTOP, stops)):
                for _ in range(n):
                    results[sig.name].append(await one_fault(unit, base, events, sig))
        finally:
            await unit.stop()
            await task
            listener.cancel()
            port.close()
    print(f"WatchdogSec={settings.watchdog_s:g} s, load {os.getloadavg()[0]:.2f}")
    print("fault    n  first zero frame s  death noticed s  ExecStopPost started s  (medians)")
    for name, rows in results.items():
        if not rows:
            continue
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        worst = max(r["frame_s"] for r in rows)
        print(
            f"{name:<8} {len(rows):<2} {med['frame_s']:>18.3f}  {med['died_s']:>15.3f}  "
            f"{med['stop_post_started_s']:>22.3f}   (slowest frame {worst:.3f})"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=7)
    parser.add_argument("--stops", type=int, default=5)
    args = parser.parse_args()
    if "base" not in SUBCOMMANDS:
        print("bench/supervise.py: needs `robotd base stop` (branch drivers)", file=sys.stderr)
        return 2
    print(f"load before: {os.getloadavg()[0]:.2f}")
    asyncio.run(run(args.kills, args.stops))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
