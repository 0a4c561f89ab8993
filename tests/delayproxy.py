"""A TCP forwarder that delays every byte by a fixed time, each way: the 50 ms of a slow link
for tests whose kernel has no `sch_netem` (so `tc netem delay` cannot add it). Order and
content are kept; only the time each chunk is handed on changes. Loss is added elsewhere
(iptables on the link), so TCP's retransmissions under loss happen on the real link.

    python tests/delayproxy.py --listen 127.0.0.1:7449 --to 10.9.1.1:7448 --delay 0.05

Prints `PROXY_READY` once it listens; on SIGTERM prints `PROXY_BYTES <up> <down>` and exits.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

totals = {"up": 0, "down": 0}


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
                way: str) -> None:
    """Copy reader to writer, each chunk `delay` seconds after it was read."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()

    async def send() -> None:
        while True:
            due, data = await queue.get()
            if data is None:
                break
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
            totals[way] += len(data)
        writer.close()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(65536):
            queue.put_nowait((loop.time() + delay, data))
    except ConnectionError:
        pass
    queue.put_nowait((0.0, None))
    try:
        await sender
    except ConnectionError:
        pass


async def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", required=True, help="HOST:PORT")
    p.add_argument("--to", required=True, help="HOST:PORT")
    p.add_argument("--delay", type=float, required=True, help="seconds, each way")
    args = p.parse_args(argv)
    lhost, lport = args.listen.rsplit(":", 1)
    thost, tport = args.to.rsplit(":", 1)

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(thost, int(tport))
        except OSError:
            writer.close()
            return
        await asyncio.gather(_pump(reader, up_w, args.delay, "up"),
                             _pump(up_r, writer, args.delay, "down"))

    server = await asyncio.start_server(serve, lhost, int(lport))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    print("PROXY_READY", flush=True)
    async with server:
        await stop.wait()
    print(f"PROXY_BYTES {totals['up']} {totals['down']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
