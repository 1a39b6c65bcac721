"""The daemon's solve hand-off (``service.handoff_direct`` onto the one ``SolverThread``) on each
event loop ``service.event_loop`` can pick: the loop goes on while the solver thread works, the
wait ends at its deadline for a late job and at the job's end for a quick one, and a late job is
reported on the event loop when it ends."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import pytest

from mavguide.app.service import SolverThread, event_loop_name, handoff_direct, loop_factory, run_on_loop
from mavguide.config import from_dict

LOOPS = ["asyncio", pytest.param("uvloop", marks=pytest.mark.skipif(
    loop_factory("uvloop") is None, reason="uvloop is not installed (pip install 'mavguide[fast]')"))]


def _blocking(release: threading.Event) -> str:
    release.wait(5.0)  # the solve: holds the solver thread (CasADi releases the GIL; so does a wait)
    return "solved"


@pytest.mark.parametrize("name", LOOPS)
def test_the_loop_runs_while_the_solver_thread_works(name: str) -> None:
    cfg = from_dict({"service": {"event_loop": name}})
    solver = SolverThread()

    async def main() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        release = threading.Event()
        beats: list[float] = []

        async def heartbeat() -> None:  # the daemon's other tasks: they must not wait for the solve
            while True:
                beats.append(time.monotonic())
                await asyncio.sleep(0.005)

        hb = asyncio.create_task(heartbeat())
        await asyncio.sleep(0)
        done_on: list[tuple[str, bool]] = []
        on_loop = threading.get_ident()
        t0 = time.monotonic()
        late = await handoff_direct(loop, solver, _blocking, release, loop.time() + 0.15,
                                    lambda f: done_on.append((f.result(), threading.get_ident() == on_loop)))
        waited_late = time.monotonic() - t0
        beats_during = len(beats)
        late_done_at_deadline = late.done()
        release.set()
        for _ in range(400):  # the late job ends now; its report comes on the loop (bounded wait)
            if done_on:
                break
            await asyncio.sleep(0.005)
        t1 = time.monotonic()
        quick = await handoff_direct(loop, solver, str.upper, "x", loop.time() + 2.0)
        waited_quick = time.monotonic() - t1
        hb.cancel()
        return {"loop": event_loop_name(loop), "waited_late": waited_late, "late_done": late_done_at_deadline,
                "beats": beats_during, "done_on": done_on, "quick": quick.result(),
                "waited_quick": waited_quick}

    try:
        r = run_on_loop(cfg, main())
    finally:
        solver.shutdown()
    assert r["loop"] == name
    assert not r["late_done"]           # the wait gave up at its deadline, the job still running
    assert r["waited_late"] >= 0.14
    assert r["beats"] >= 3              # the heartbeat task ran during the wait (every 5 ms asked)
    assert r["done_on"] == [("solved", True)]  # reported when it ended, on the event loop's thread
    assert r["quick"] == "X"
    assert r["waited_quick"] < 1.9      # a job that ends wakes the wait before its deadline


def test_a_deadline_already_past_does_not_wait() -> None:
    solver = SolverThread()

    async def main() -> bool:
        loop = asyncio.get_running_loop()
        release = threading.Event()
        fut = await handoff_direct(loop, solver, _blocking, release, loop.time() - 1.0)
        running = not fut.done()
        release.set()
        return running

    try:
        assert asyncio.run(main())
    finally:
        solver.shutdown()
