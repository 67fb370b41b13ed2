"""Hostile clients of a robot's peer port, in a process of their own (issue 14).

Each client connects from one of ``sources`` loopback addresses (127.0.0.2 and up), says
nothing, and connects again the moment the robot closes the connection: the flood that
held every inbound slot of the first design. Run ``python -m tests.net.support_flood PORT
[--clients N] [--sources K]``; it prints its connection count every second and runs until
it is killed or its stdin closes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys


async def hammer(host: str, port: int, source: str, count: list[int]) -> None:
    """One hostile client, forever."""
    while True:
        try:
            reader, writer = await asyncio.open_connection(host, port, local_addr=(source, 0))
        except OSError:
            await asyncio.sleep(0.001)
            continue
        count[0] += 1
        try:
            with contextlib.suppress(ConnectionError):
                while await reader.read(4096):
                    pass
        finally:
            writer.close()


async def flood(host: str, port: int, clients: int, sources: int, first: int) -> None:
    count = [0]
    loop = asyncio.get_running_loop()
    stdin_closed = loop.run_in_executor(None, sys.stdin.read)
    tasks = [
        asyncio.create_task(hammer(host, port, f"127.0.0.{first + k % sources}", count))
        for k in range(clients)
    ]
    try:
        while not stdin_closed.done():
            print(count[0], flush=True)
            await asyncio.wait([stdin_closed], timeout=1.0)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("port", type=int)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--sources", type=int, default=1)
    parser.add_argument(
        "--first", type=int, default=2, help="first source 127.0.0.FIRST (1: the peers' own)"
    )
    args = parser.parse_args()
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(flood(args.host, args.port, args.clients, args.sources, args.first))


if __name__ == "__main__":
    main()
