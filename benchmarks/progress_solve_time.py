"""The solve time of the progress problem against the clock's (``reference.timing``), fastrti.

The issue's bound: ``fastrti`` compiles the progress problem (9 states, 5 inputs, the rate's box,
the progress reward and the patience floor) in the same speed class, p99 at N = 20 within 1.5x of
the clock problem's.  Each case flies ``mavguide bench``'s closed loop
(:func:`mavguide.app.bench.closed_loop`: the one loop on the virtual clock, no gusts or noise, a
fixed N, the controller built before any timing) with either timing, everything else equal, the
runs interleaved (``--repeats`` times: clock, progress, clock, ...) so the machine's load drifts
hit both; the step time is the wall time of the whole ``Guidance.step`` (the progress step's own
additions included: the lag and the blocked-path look ahead of :meth:`Guidance.hold`).  Cases: the
paper's 3-D circle (configs/circle.toml) and the paper's obstacle scenario (configs/obstacle.toml:
one sphere, so the look ahead runs every tick).

Each step is timed twice: its wall time (the loop's solve log, the issue's measure) and the CPU
time of the thread running ``Guidance.step`` (``time.thread_time``).  On a loaded machine the wall
p99 of 600 steps is the scheduler's: a step that loses the core for a time slice takes 4-9 ms
under either timing, so above a load of about 2 on 2 cores the wall ratio says nothing about the
code; the CPU time leaves the time off the core out.

Usage::

    nice -n 10 python benchmarks/progress_solve_time.py --json benchmarks/progress_solve_time.result.json

Nothing here asserts; the ratio's verdict is printed and written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mavguide import config as cfgmod
from mavguide.app.bench import WARMUP_STEPS, closed_loop, guidance_controller, machine_facts
from mavguide.config import shipped_configs

CASES = ("circle", "obstacle")
BOUND = 1.5  # p99 of progress within 1.5x of the clock's


def _config(case: str, timing: str) -> cfgmod.Config:
    cfg = cfgmod.load(shipped_configs() / f"{case}.toml")
    return dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, timing=timing))  # type: ignore[arg-type]


def _cpu_timed(step: Callable[..., Any], sink: list[int]) -> Callable[..., Any]:
    """``step`` appending the CPU time (ns) of the calling thread spent in each call to ``sink``."""

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time_ns()
        try:
            return step(*args, **kwargs)
        finally:
            sink.append(time.thread_time_ns() - t0)

    return timed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizon", type=int, default=20, help="N (fixed)")
    ap.add_argument("--steps", type=int, default=600, help="timed steps per run")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated from {','.join(CASES)}")
    ap.add_argument("--json", type=Path, default=None, help="write the numbers to this file")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    facts = machine_facts()
    t0 = time.perf_counter()
    ctrls = {(case, timing): guidance_controller(_config(case, timing), "fastrti", args.horizon,
                                                 stability=None, key="fastrti")
             for case in cases for timing in ("clock", "progress")}
    times: dict[tuple[str, str], list[np.ndarray]] = {k: [] for k in ctrls}
    cpu_times: dict[tuple[str, str], list[np.ndarray]] = {k: [] for k in ctrls}
    fallbacks: dict[tuple[str, str], int] = dict.fromkeys(ctrls, 0)
    cpu_ns: list[int] = []
    for ctrl in ctrls.values():
        setattr(ctrl.controller, "step", _cpu_timed(ctrl.controller.step, cpu_ns))  # noqa: B010
    for rep in range(args.repeats):
        for case in cases:
            for timing in ("clock", "progress"):
                cpu_ns.clear()
                ms, _rmse, failed, _it = closed_loop(ctrls[(case, timing)], args.steps)
                times[(case, timing)].append(ms)
                cpu = np.array(cpu_ns[WARMUP_STEPS:], float) / 1e6
                cpu_times[(case, timing)].append(cpu)
                fallbacks[(case, timing)] += failed
                p50, p99 = np.percentile(ms, [50, 99])
                c50, c99 = np.percentile(cpu, [50, 99])
                print(f"  {case:<9} {timing:<8} N = {args.horizon}: p50 {p50:.3f} ms, p99 {p99:.3f} ms "
                      f"(CPU {c50:.3f} / {c99:.3f} ms, repeat {rep + 1}/{args.repeats})", flush=True)
    rows: list[dict[str, Any]] = []
    for case in cases:
        out: dict[str, Any] = {"case": case, "horizon": args.horizon}
        for timing in ("clock", "progress"):
            per = [np.percentile(ms, [50, 99]) for ms in times[(case, timing)]]
            cper = [np.percentile(c, [50, 99]) for c in cpu_times[(case, timing)]]
            out[timing] = {"p50_ms": float(np.median([p[0] for p in per])),
                           "p99_ms": float(np.median([p[1] for p in per])),
                           "p99_ms_per_repeat": [float(p[1]) for p in per],
                           "cpu_p50_ms": float(np.median([p[0] for p in cper])),
                           "cpu_p99_ms": float(np.median([p[1] for p in cper])),
                           "cpu_p99_ms_per_repeat": [float(p[1]) for p in cper],
                           "steps": int(sum(ms.size for ms in times[(case, timing)])),
                           "fallback_steps": fallbacks[(case, timing)]}
        out["p50_ratio"] = out["progress"]["p50_ms"] / out["clock"]["p50_ms"]
        out["p99_ratio"] = out["progress"]["p99_ms"] / out["clock"]["p99_ms"]
        out["within_bound"] = bool(out["p99_ratio"] <= BOUND)
        out["cpu_p50_ratio"] = out["progress"]["cpu_p50_ms"] / out["clock"]["cpu_p50_ms"]
        out["cpu_p99_ratio"] = out["progress"]["cpu_p99_ms"] / out["clock"]["cpu_p99_ms"]
        out["cpu_within_bound"] = bool(out["cpu_p99_ratio"] <= BOUND)
        rows.append(out)
        print(f"{case}: N = {args.horizon} p50 clock {out['clock']['p50_ms']:.3f} / progress "
              f"{out['progress']['p50_ms']:.3f} ms ({out['p50_ratio']:.2f}x), p99 clock "
              f"{out['clock']['p99_ms']:.3f} / progress {out['progress']['p99_ms']:.3f} ms "
              f"({out['p99_ratio']:.2f}x): {'within' if out['within_bound'] else 'NOT within'} {BOUND}x; "
              f"CPU p50 {out['cpu_p50_ratio']:.2f}x, p99 clock {out['clock']['cpu_p99_ms']:.3f} / progress "
              f"{out['progress']['cpu_p99_ms']:.3f} ms ({out['cpu_p99_ratio']:.2f}x): "
              f"{'within' if out['cpu_within_bound'] else 'NOT within'} {BOUND}x")
    facts["loadavg_1min_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    summary = {"machine": facts, "settings": {"horizon": args.horizon, "steps": args.steps,
                                              "repeats": args.repeats, "warmup_steps": WARMUP_STEPS,
                                              "wall_s": time.perf_counter() - t0, "bound": BOUND},
               "rows": rows}
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
