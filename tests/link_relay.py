"""A TCP relay that can make a link slow and lossy, where the kernel has no tc netem.

    python tests/link_relay.py --listen 127.0.0.2:7447 --to 192.0.2.1:7447 [--seed S]

Forwards every connection to `--to`. Clean at first; SIGUSR1 switches on the impairment:
every byte is held `--delay-ms` (per direction), and each TCP segment (`--mss` bytes) is
"lost" with probability `--loss`, which for a TCP stream means what the kernel would do with
a lost packet: that segment, and everything after it (delivery is in order), waits one more
retransmission timeout (`--rto-ms`, Linux's minimum 200 ms). SIGUSR2 makes it clean again.
Every toggle and, at SIGTERM, the totals are printed as one JSON line on stdout
(`segments`, `lost`, `connections`, `impaired`).

tests/test_two_machines.py puts one in each namespace, in front of the other machine's
router (the namespace's /etc/hosts names the other machine by the relay's address), so the
shipped router configs are used as they are. Test tooling, not product code.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
import sys
import time


class Relay:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.rng = random.Random(args.seed)
        self.impaired = False
        self.segments = self.lost = self.connections = 0

    def report(self, event: str) -> None:
        line = {
            "event": event,
            "impaired": self.impaired,
            "segments": self.segments,
            "lost": self.lost,
            "connections": self.connections,
        }
        print(json.dumps(line), flush=True)

    def toggle(self, on: bool) -> None:
        self.impaired = on
        self.report("impair" if on else "clean")

    def release_time(self, size: int, last: float) -> float:
        """When `size` bytes read now may be written on (in order: never before `last`)."""
        now = time.monotonic()
        if not self.impaired:
            return max(now, last)
        at = max(now + self.args.delay_ms / 1000.0, last)
        for _ in range(max(1, -(-size // self.args.mss))):
            self.segments += 1
            if self.rng.random() < self.args.loss:
                self.lost += 1
                at += self.args.rto_ms / 1000.0
        return at

    async def pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                at, data = await queue.get()
                if not data:
                    break
                await asyncio.sleep(max(0.0, at - time.monotonic()))
                writer.write(data)
                await writer.drain()

        sender = asyncio.create_task(deliver())
        last = 0.0
        try:
            while data := await reader.read(65536):
                last = self.release_time(len(data), last)
                queue.put_nowait((last, data))
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait((last, b""))
            try:
                await sender
            except (ConnectionError, OSError):
                pass
            writer.close()

    async def serve_one(
        self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter
    ) -> None:
        host, port = self.args.to.rsplit(":", 1)
        try:
            server_r, server_w = await asyncio.open_connection(host, int(port))
        except OSError:
            client_w.close()
            return
        self.connections += 1
        await asyncio.gather(self.pipe(client_r, server_w), self.pipe(server_r, client_w))

    async def main(self) -> None:
        host, port = self.args.listen.rsplit(":", 1)
        server = await asyncio.start_server(self.serve_one, host, int(port))
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        loop.add_signal_handler(signal.SIGUSR1, self.toggle, True)
        loop.add_signal_handler(signal.SIGUSR2, self.toggle, False)
        loop.add_signal_handler(signal.SIGTERM, stop.set)
        self.report("listening")
        async with server:
            await stop.wait()
        self.report("stopped")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", required=True, help="HOST:PORT to accept connections on")
    p.add_argument("--to", required=True, help="HOST:PORT every connection is relayed to")
    p.add_argument("--delay-ms", type=float, default=20.0, help="one-way delay when impaired")
    p.add_argument("--loss", type=float, default=0.01, help="chance a segment is lost")
    p.add_argument("--rto-ms", type=float, default=200.0, help="what a lost segment costs")
    p.add_argument("--mss", type=int, default=1448, help="bytes per TCP segment")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if not (0.0 <= args.loss < 1.0) or args.delay_ms < 0 or args.rto_ms < 0 or args.mss < 1:
        p.error("--loss must be in [0, 1), --delay-ms and --rto-ms >= 0, --mss >= 1")
    asyncio.run(Relay(args).main())
    return 0


if __name__ == "__main__":
    sys.exit(main())
