"""The daemon's own CPU per control period outside the solve, on the one loop's virtual clock.

Usage::

    python benchmarks/tick_cpu.py [SECONDS] [--cases 50hz,10hz] [--repeats 3]
    PYTHONPATH=OLD_TREE python benchmarks/tick_cpu.py   # the same flights on another tree's daemon
    python benchmarks/tick_cpu.py 10 --sections          # and where it goes, per section
    python benchmarks/tick_cpu.py 10 --idle-ms 2         # the same work with the thread idle between events

Each case of ``mavguide bench --daemon-cpu`` (``50hz``: the shipped default with δ = 0.02 s, N = 50,
telemetry at 100 Hz; ``10hz``: the shipped default) flies :class:`mavguide_sim.flight.VirtualFlight`:
the daemon's GuidanceLoop and its recorder against the simulator on a virtual clock, the solve run
in this thread (``[virtual] solve_time``: a fixed 5 ms of virtual time).  Every call into the
daemon's side (``GuidanceLoop.datagram_received`` / ``tick`` / ``finish_tick`` / ``solve_finished``
/ ``heartbeat`` and the recorder's ``tick`` / ``frame``: guidance.csv and flight.tlog, written to a
temporary folder) is timed with ``time.thread_time`` (CPU,
not wall: preemption does not count) and summed per control period (one tick's start to the
next: the telemetry handled in between belongs to it); the solve and the simulator are not in
it.  Reported over the guided periods: p50 / p99 / max (ms) and the share of one core this is at
the case's rate (mean per period / δ).  The work is deterministic (the same datagrams, the same
decisions, run to run); its CPU time is this machine's, so say the load with it.  The real
daemon adds asyncio, the socket calls and the worker's solve (``mavguide bench --daemon-cpu``).

``--idle-ms``: the thread sleeps before every call into the daemon (untimed), as the real daemon
waits in ``epoll`` between events; the same calls then run after other threads and processes had
the core (cold caches and branch predictors, a possibly slower clock), which is most of why the
real daemon's loop thread costs more CPU for the same work than the back-to-back virtual flight.

``--sections``: the loop's own :class:`~mavguide.link.tick_profile.TickProfile` on the thread's
CPU clock (``thread_time_ns``; the daemon's shell uses wall time), started before every timed call
as the shell starts it before every event; the recorder's calls lap ``recorder``.  Per section its
p50 / p99 / max over the guided periods (ms), and ``tick``: the calls of the tick itself
(``tick`` to ``finish_tick`` and the recorder's row, the telemetry between ticks left out).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
import tomllib
from collections.abc import Callable
from typing import Any

import numpy as np

from mavguide import config
from mavguide.app.bench_daemon import case_config_text
from mavguide.link.tick_profile import SECTIONS, Histogram, TickProfile
from mavguide_sim.flight import VirtualFlight


def measure(case: str, duration_s: float, sections: bool = False, idle_ms: float = 0.0) -> dict[str, Any]:
    """Fly ``case`` for ``duration_s`` of reference; CPU (ms) per guided control period
    (``sections``: also per profile section, ``r["sections"]``, and the tick's own, ``r["tick"]``;
    ``idle_ms``: the thread sleeps that long before each call into the daemon, untimed)."""
    cfg = config.from_dict(tomllib.loads(case_config_text(case, duration_s)))
    with tempfile.TemporaryDirectory() as out:
        return _measure(cfg, case, out, sections, idle_ms)


def _measure(cfg: config.Config, case: str, out: str, sections: bool = False,
             idle_ms: float = 0.0) -> dict[str, Any]:
    fl = VirtualFlight(cfg, exit_after_finish_s=1.0, keep_truth=False, out_dir=out)
    periods: list[float] = []
    cur = [0.0]
    prof = TickProfile(time.thread_time_ns) if sections else None
    if prof is not None:
        fl.loop.profile = prof
    tick_cpu = [0.0]  # the tick's own calls in the period in progress (tick .. recorder row)
    tick_hist = Histogram()

    def timed(f: Callable[..., Any], starts_period: bool = False, lap: str = "") -> Callable[..., Any]:
        # the tick's own: its calls into the loop and its guidance.csv row (not the tlog frames)
        own = f.__name__ in ("tick", "finish_tick", "solve_finished") or (lap and f.__name__ == "tick")

        @functools.wraps(f)
        def g(*a: Any, **k: Any) -> Any:
            if idle_ms > 0.0:  # as the daemon waits in epoll between events: others run meanwhile
                time.sleep(idle_ms * 1e-3)
            if starts_period:
                periods.append(cur[0])
                cur[0] = 0.0
            if prof is not None:
                prof.start()
            t0 = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                d = time.thread_time() - t0
                if prof is not None and lap:
                    prof.lap(lap)
                cur[0] += d
                if own:
                    tick_cpu[0] += d
        return g

    loop = fl.loop
    tick = timed(loop.tick, starts_period=True)

    def tick_and_close(now_s: float) -> Any:  # the tick's own CPU of the period that just ended
        if guided_idx and guided_idx[-1] == len(periods):
            tick_hist.add(tick_cpu[0] * 1e3)
        tick_cpu[0] = 0.0
        return tick(now_s)

    loop.tick = tick_and_close  # type: ignore[method-assign]
    for name in ("datagram_received", "finish_tick", "solve_finished", "heartbeat"):
        setattr(loop, name, timed(getattr(loop, name)))
    guided_idx: list[int] = []  # periods whose tick guided (the index its sum will have)
    finish = loop.finish_tick

    def finish_and_label(now_s: float) -> Any:
        end = finish(now_s)
        if end.record is not None and end.record.action == "guide":
            guided_idx.append(len(periods))
        return end

    loop.finish_tick = finish_and_label  # type: ignore[method-assign]
    rec = fl.recorder
    assert rec is not None
    rec.tick = timed(rec.tick, lap="recorder")  # type: ignore[method-assign]
    rec.frame = timed(rec.frame, lap="recorder")  # type: ignore[method-assign]
    res = fl.run()
    periods.append(cur[0])
    ms = np.asarray([periods[k] * 1e3 for k in guided_idx if k < len(periods) - 1])  # whole periods
    dt = cfg.controller.dt_s
    r: dict[str, Any] = {
        "case": case, "guided_periods": len(ms), "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()), "core_share_pct": 100.0 * float(ms.mean()) * 1e-3 / dt,
        "exit": res.exit_reason}
    if prof is not None:
        r["sections"] = {name: h.summary() for name, h in prof.sections.items()}
        r["sections_total"] = prof.total.summary()
        r["tick"] = tick_hist.summary()
    return r


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", nargs="?", type=float, default=10.0, help="reference seconds per case")
    ap.add_argument("--cases", default="50hz,10hz", help="comma-separated: 50hz, 10hz")
    ap.add_argument("--repeats", type=int, default=3, help="flights per case; the fastest is reported")
    ap.add_argument("--sections", action="store_true",
                    help="also per profile section (the loop's TickProfile on the CPU clock)")
    ap.add_argument("--idle-ms", type=float, default=0.0,
                    help="sleep this long before every call into the daemon (untimed): the real daemon's "
                    "waits between events, in which other threads and processes run")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the numbers, load too, to FILE")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    print(f"daemon code: {os.path.dirname(os.path.dirname(config.__file__))}; "
          f"load average {os.getloadavg()[0]:.1f}")
    print("| case | guided periods | loop CPU per period p50 / p99 / max ms | mean ms | % of a core |")
    print("|---|---|---|---|---|")
    best = []
    for case in args.cases.split(","):
        runs = [measure(case, args.seconds, args.sections, args.idle_ms) for _ in range(args.repeats)]
        r = min(runs, key=lambda x: x["mean_ms"])
        best.append(r)
        print(f"| {case} | {r['guided_periods']} | {r['p50_ms']:.3f} / {r['p99_ms']:.3f} / {r['max_ms']:.3f} "
              f"| {r['mean_ms']:.3f} | {r['core_share_pct']:.1f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python benchmarks/tick_cpu.py", "args": vars(args), "load_start": load0,
                       "load_end": os.getloadavg()[0], "cases": best}, fh, indent=2)
            fh.write("\n")
    if not args.sections:
        return
    print()
    print("| case | " + " | ".join(("tick", *SECTIONS, "sum")) + " |")
    print("|---|" + "---|" * (len(SECTIONS) + 2))
    for r in best:
        cells = [r["tick"], *(r["sections"][n] for n in SECTIONS), r["sections_total"]]
        print(f"| {r['case']} p50 / p99 ms | "
              + " | ".join(f"{c['p50']:.3f} / {c['p99']:.3f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
