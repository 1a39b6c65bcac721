"""What asyncio alone costs the daemon's event-loop thread at the 50 Hz case's event rates.

Usage::

    python benchmarks/asyncio_floor.py [SECONDS] [--loops asyncio,uvloop] [--modes sleep,wait,direct]

No MAVLink, no guidance: a sender thread puts two 40-byte datagrams on loopback UDP every 10 ms
(LOCAL_POSITION_NED and ATTITUDE at 100 Hz each); the event loop receives them and ticks every
20 ms on deadlines (``await asyncio.sleep(next_t - loop.time())``, as ``mavguide.app.service``
does) and sends one datagram per tick.  Variants:

- ``sleep``: that alone, datagrams through ``create_datagram_endpoint`` (the daemon's transport:
  one event-loop iteration per datagram);
- ``wait``: each tick also hands a trivial job to a worker thread and waits for it with
  ``asyncio.wait(..., timeout=)`` (the daemon's solve hand-off);
- ``direct``: the hand-off the daemon uses now (:func:`mavguide.app.service.handoff_direct`): the
  job queued to the one solver thread, its end delivered with ``loop.call_soon_threadsafe`` onto
  one asyncio future, the timeout one ``loop.call_at`` (no ``wrap_future``, no ``asyncio.wait``);
- ``drain-sleep`` / ``drain`` / ``drain-direct``: the same, the socket read with ``loop.add_reader``
  and drained to empty per wake-up (every queued datagram in one iteration).

Each on every event loop of ``--loops``: the standard library's and uvloop (``pip install
'mavguide[fast]'``; the daemon runs on it with ``service.event_loop = "uvloop"`` or ``"auto"``).

Reported: the loop thread's CPU time (``time.thread_time``) per 20 ms period, the floor under
everything the daemon's own code adds (``benchmarks/tick_cpu.py``).  The sender thread shares
the process, as the daemon's worker does.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from mavguide.app.service import SolverThread, handoff_direct, loop_factory

PERIOD_S = 0.02
TELEMETRY_PERIOD_S = 0.01
DATAGRAM = bytes(40)


def _sender(port: int, stop: threading.Event) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t = time.monotonic()
    while not stop.is_set():
        s.sendto(DATAGRAM, ("127.0.0.1", port))
        s.sendto(DATAGRAM, ("127.0.0.1", port))
        t += TELEMETRY_PERIOD_S
        time.sleep(max(0.0, t - time.monotonic()))
    s.close()


class _Count(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.n = 0

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.n += 1


async def _run(mode: str, seconds: float) -> dict[str, float]:
    loop = asyncio.get_running_loop()
    drain = mode.startswith("drain")
    count = _Count()
    sock: socket.socket | None = None
    transport: asyncio.DatagramTransport | None = None
    if drain:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        rx = sock

        def ready() -> None:
            while True:
                try:
                    rx.recvfrom(65536)
                except BlockingIOError:
                    return
                count.n += 1

        loop.add_reader(sock.fileno(), ready)
        port = sock.getsockname()[1]
    else:
        transport, _ = await loop.create_datagram_endpoint(lambda: count, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
    stop = threading.Event()
    thread = threading.Thread(target=_sender, args=(port, stop), daemon=True)
    thread.start()
    executor = ThreadPoolExecutor(1)
    handoff = mode in ("wait", "drain")
    direct = mode.endswith("direct")
    solver = SolverThread() if direct else None
    t0 = loop.time()
    next_t = t0
    cpu0 = time.thread_time()
    ticks = 0
    try:
        while loop.time() - t0 < seconds:
            next_t += PERIOD_S
            await asyncio.sleep(max(0.0, next_t - loop.time()))
            if handoff:
                fut = loop.run_in_executor(executor, sum, range(100))
                await asyncio.wait({fut}, timeout=0.7 * PERIOD_S)
            elif solver is not None:
                await handoff_direct(loop, solver, sum, range(100), loop.time() + 0.7 * PERIOD_S)
            if sock is not None:
                sock.sendto(DATAGRAM, ("127.0.0.1", 9))
            elif transport is not None:
                transport.sendto(DATAGRAM, ("127.0.0.1", 9))
            ticks += 1
        cpu_s = time.thread_time() - cpu0
    finally:
        stop.set()
        thread.join()
        executor.shutdown()
        if solver is not None:
            solver.shutdown()
        if sock is not None:
            loop.remove_reader(sock.fileno())
            sock.close()
        if transport is not None:
            transport.close()
    return {"ticks": ticks, "datagrams": count.n, "cpu_ms_per_period": cpu_s / ticks * 1e3}


MODES = ("sleep", "wait", "direct", "drain-sleep", "drain", "drain-direct")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", nargs="?", type=float, default=10.0, help="seconds per variant")
    ap.add_argument("--loops", default="asyncio,uvloop",
                    help="comma-separated event loops: asyncio (the standard library's), uvloop")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated variants: " + ", ".join(MODES))
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the numbers, load too, to FILE")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    rows: list[dict[str, Any]] = []
    print(f"load average {load0:.1f}")
    print("| event loop | variant | ticks | datagrams in | loop-thread CPU per 20 ms period, ms "
          "| % of a core |")
    print("|---|---|---|---|---|---|")
    for name in args.loops.split(","):
        factory = loop_factory(name)
        if factory is None:
            print(f"| {name} | (not installed) | | | | |")
            continue
        for mode in args.modes.split(","):
            with asyncio.Runner(loop_factory=factory) as runner:
                r = runner.run(_run(mode, args.seconds))
            ms = r["cpu_ms_per_period"]
            rows.append({"loop": name, "mode": mode, **r, "core_share_pct": 100 * ms * 1e-3 / PERIOD_S})
            print(f"| {name} | {mode} | {r['ticks']:.0f} | {r['datagrams']:.0f} | {ms:.3f} "
                  f"| {100 * ms * 1e-3 / PERIOD_S:.1f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python benchmarks/asyncio_floor.py", "args": vars(args),
                       "load_start": load0, "load_end": os.getloadavg()[0], "rows": rows}, fh, indent=2)
            fh.write("\n")


if __name__ == "__main__":
    main()
