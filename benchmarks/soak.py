"""Soak: an hour of figure-8 flight on the virtual clock, with gusts, telemetry noise and link loss.

The one closed loop (:class:`mavguide_sim.flight.VirtualFlight`: the daemon's
:class:`~mavguide.link.loop.GuidanceLoop` against the simulator's ``Simulation`` exchanging MAVLink
bytes over the ``[sim]`` link model) flies ``configs/figure8-noise-delay.toml`` (the daemon
default's controller and compensation on a 1.5 m figure-8 at 0.2 m/s, 1 cm / 2 cm/s telemetry
noise, 30 ms each way) for ``--duration`` seconds of virtual time, with on top:

- a gust of eq. (30) every ``--gust-every`` s (axis x, y, z in turn, 3 s long, peak ±0.2 m/s
  drawn with seed 0);
- link loss: 1 % of the datagrams each way, i.i.d., plus Gilbert-Elliott bursts (one every 60 s
  on average, 0.1 s mean length: most pass within the 0.3 s stale-state timeout, a few do not, and
  none reaches PX4's 1 s offboard-loss timeout in practice);
- the solve time drawn (lognormal, median 5 ms, σ 0.3: ``[virtual] solve_time = "drawn"``).

What it reports (JSON on stdout, and ``--json OUT``):

- memory: the process's RSS (``/proc/self/statm``) and, with ``--tracemalloc``, Python's traced
  heap, sampled every ``--sample-s`` s of virtual time; the growth from the first sample after
  the engage to the last, per hour; with ``--tracemalloc`` the ten allocation sites that grew most;
- the schedule: every tick's time against the ideal grid k·δ (largest |t − k·δ|), the ticks
  against the deadlines the flight spanned (skipped ones counted by the loop), heartbeats against
  the 1 s grid;
- the logs: size and rate (bytes and rows per second of flight) of ``guidance.csv``,
  ``flight.tlog`` and ``truth.csv``; the link's sent/lost counts;
- the flight: phases, fallbacks, RMSE, the CPU time it cost and the virtual/CPU ratio.

The flight keeps no tick record (``VirtualFlight(keep_records=False)``; the daemon's recorder
keeps none either: summary.json comes from its scratch file, :class:`mavguide.app.recorder.TickSpool`):
the memory measured is the daemon's loop and recorder, the simulation and the link.  The
schedule's and the flight's figures are running values over every tick (:class:`TickStats`).

Usage::

    nice -n 10 python benchmarks/soak.py [--duration 3600] [--out DIR] [--tracemalloc] [--json OUT]

A benchmark, not a test: nothing here asserts.  The hour takes a few minutes of CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.app.replay import read_tlog
from mavguide.config import Config, Gust, load, shipped_configs
from mavguide.link.loop import TickRecord
from mavguide_sim.flight import VIRTUAL_EPOCH_S, VirtualFlight
from mavguide_sim.simulation import TruthRow

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    """This process's resident set size (MB), from /proc/self/statm."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE / 1e6


def soak_config(duration_s: float, gust_every_s: float, seed: int = 0) -> Config:
    """configs/figure8-noise-delay.toml for ``duration_s``, with gusts, link loss and drawn solve times."""
    cfg = load(shipped_configs() / "figure8-noise-delay.toml")
    rng = np.random.default_rng(seed)
    gusts = tuple(Gust(axis="xyz"[k % 3], start_s=float(t), duration_s=3.0,  # type: ignore[arg-type]
                       peak_m_s=float(rng.choice([-0.2, 0.2])))
                  for k, t in enumerate(np.arange(gust_every_s, duration_s, gust_every_s)))
    return dataclasses.replace(
        cfg,
        reference=dataclasses.replace(cfg.reference, duration_s=duration_s),
        truth=dataclasses.replace(cfg.truth, gusts=gusts),
        sim=dataclasses.replace(cfg.sim, uplink_loss=0.01, downlink_loss=0.01, burst_good_s=60.0,
                                burst_bad_s=0.1, burst_loss=1.0, seed=seed, auto_disarm_s=0.0),
        virtual=dataclasses.replace(cfg.virtual, solve_time="drawn", solve_time_s=0.005,
                                    solve_time_sigma=0.3, seed=seed),
    )


class Sampler:
    """Memory every ``every_s`` of virtual time (called with each truth row)."""

    def __init__(self, every_s: float, traced: bool) -> None:
        self.every_s = every_s
        self.traced = traced
        self.on_sample: Any = None  # called before each sample
        self.next_s = 0.0
        self.samples: list[dict[str, float]] = []
        self.snapshots: list[tuple[float, tracemalloc.Snapshot]] = []

    def __call__(self, row: TruthRow) -> None:
        if row.t_s < self.next_s:
            return
        self.next_s += self.every_s
        if self.on_sample is not None:
            self.on_sample()
        s = {"t_s": round(row.t_s, 3), "rss_mb": round(rss_mb(), 2), "cpu_s": round(time.process_time(), 2)}
        if self.traced:
            cur, _peak = tracemalloc.get_traced_memory()
            s["traced_mb"] = round(cur / 1e6, 3)
            if len(self.samples) >= 1:  # the second sample (after the engage) and the latest
                self.snapshots = [*self.snapshots[:1], (row.t_s, tracemalloc.take_snapshot())]
        self.samples.append(s)


class TickStats:
    """Running figures over every tick record (O(1) memory): count, the largest |t − k·δ| and
    the smallest and largest period, the guided ticks, their fallbacks, the first guided tick's
    time, the phases."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.ticks = 0
        self.k_first: int | None = None
        self.k_last = 0
        self.grid_error_s = 0.0
        self.period_s = [math.inf, -math.inf]
        self.t_last: float | None = None
        self.guided = 0
        self.fallbacks = 0
        self.engage_s: float | None = None
        self.phases: Counter[str] = Counter()

    def __call__(self, r: TickRecord) -> None:
        t = r.t_wall_s
        k = round(t / self.dt_s)
        self.k_first = k if self.k_first is None else self.k_first
        self.k_last = k
        self.grid_error_s = max(self.grid_error_s, abs(t - k * self.dt_s))
        if self.t_last is not None:
            self.period_s = [min(self.period_s[0], t - self.t_last), max(self.period_s[1], t - self.t_last)]
        self.t_last = t
        self.ticks += 1
        self.phases[r.phase] += 1
        if r.action == "guide":
            self.guided += 1
            self.fallbacks += int(r.fallback)
            if self.engage_s is None:
                self.engage_s = t


def _growth(samples: list[dict[str, float]], key: str, t_from_s: float) -> dict[str, Any]:
    pts = [(s["t_s"], s[key]) for s in samples if key in s and s["t_s"] >= t_from_s]
    if len(pts) < 2:
        return {}
    t = np.array([p[0] for p in pts])
    v = np.array([p[1] for p in pts])
    slope = float(np.polyfit(t, v, 1)[0]) * 3600.0
    return {"from_mb": float(v[0]), "to_mb": float(v[-1]), "max_mb": float(v.max()),
            "from_t_s": float(t[0]), "to_t_s": float(t[-1]), "slope_mb_per_h": round(slope, 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="virtual seconds of figure-8 (3600)")
    ap.add_argument("--gust-every", type=float, default=60.0, help="a gust every this many seconds (60)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="memory sample period, virtual s (60)")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations (slower)")
    ap.add_argument("--out", type=Path, default=None, help="log directory (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None, help="write the result here too")
    a = ap.parse_args(argv)

    cfg = soak_config(a.duration, a.gust_every)
    tmp = None
    out = a.out
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="mavguide-soak-")
        out = Path(tmp.name)
    if a.tracemalloc:
        tracemalloc.start(1)
    sampler = Sampler(a.sample_s, a.tracemalloc)
    stats = TickStats(cfg.controller.dt_s)
    vf = VirtualFlight(cfg, label="soak", out_dir=out, keep_truth=False, keep_records=False,
                       exit_after_finish_s=1.0, on_row=sampler, on_tick=stats)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    res = vf.run()
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0

    engage_s = stats.engage_s if stats.engage_s is not None else 0.0
    metrics = vf.loop.metrics
    # our heartbeats as sent, from the tlog (µs; the loop keeps only their count and gaps)
    epoch_us = round(VIRTUAL_EPOCH_S * 1e6)
    hb = np.array([(f.t_unix_us - epoch_us) / 1e6 for f in read_tlog(out / "flight.tlog")
                   if f.sent and f.msg_ids[0] == 0])
    span = stats.k_last - stats.k_first + 1 if stats.k_first is not None else 0
    files = {}
    for name in ("guidance.csv", "flight.tlog", "truth.csv", "summary.json"):
        p = out / name
        if p.exists():
            size = p.stat().st_size
            files[name] = {"bytes": size, "bytes_per_s": round(size / res.virtual_s, 1)}
    with (out / "guidance.csv").open() as fh:
        files["guidance.csv"]["rows"] = sum(1 for _ in fh) - 1
    with (out / "truth.csv").open() as fh:
        files["truth.csv"]["rows"] = sum(1 for _ in fh) - 1
    for name in ("guidance.csv", "truth.csv"):
        files[name]["rows_per_s"] = round(files[name]["rows"] / res.virtual_s, 2)
    run = res.run
    result: dict[str, Any] = {
        "config": "configs/figure8-noise-delay.toml + soak (benchmarks/soak.py)",
        "virtual_s": round(res.virtual_s, 3), "cpu_s": round(cpu_s, 1), "wall_s": round(wall_s, 1),
        "virtual_per_cpu_s": round(res.virtual_s / cpu_s, 1), "exit_reason": res.exit_reason,
        "tracemalloc": a.tracemalloc, "gusts": len(cfg.truth.gusts),
        "memory": {
            "rss": _growth(sampler.samples, "rss_mb", engage_s + a.sample_s),
            "traced": _growth(sampler.samples, "traced_mb", engage_s + a.sample_s),
            "samples": sampler.samples,
        },
        "schedule": {
            "ticks": stats.ticks, "deadlines_spanned": span, "skipped_ticks": metrics.skipped_ticks,
            "busy_ticks": metrics.busy_ticks, "late_solves": metrics.late_solves,
            "tick_grid_error_s_max": stats.grid_error_s if stats.ticks else None,
            "tick_period_s": stats.period_s if stats.ticks > 1 else None,
            "heartbeats": len(hb),
            # the tlog's stamps are truncated to whole µs: an error below 1e-6 s is none
            "heartbeat_grid_error_s_max": float(np.max(np.abs(hb - np.rint(hb)))) if len(hb) else None,
            "heartbeat_period_s": [metrics.heartbeats_sent.min_gap_s, metrics.heartbeats_sent.max_gap_s],
        },
        "logs": files,
        "link": {"uplink": res.extra["virtual"]["uplink"], "downlink": res.extra["virtual"]["downlink"]},
        "flight": {
            "engage_s": round(engage_s, 3), "guided_ticks": stats.guided,
            "phases": dict(stats.phases),
            "fallback_ticks": stats.fallbacks,
            "rmse_pos_m": run.get("rmse_pos_m"),
            "max_pos_err_second_half_m": run.get("max_pos_err_second_half_m"),
            "companion": res.summary.get("companion", {}),
        },
    }
    if a.tracemalloc and len(sampler.snapshots) == 2:
        (t_a, s_a), (t_b, s_b) = sampler.snapshots
        top = s_b.compare_to(s_a, "lineno")[:10]
        result["memory"]["top_growth"] = {
            "between_s": [round(t_a, 1), round(t_b, 1)],
            "sites": [{"site": str(st.traceback[0]), "kb": round(st.size_diff / 1e3, 1),
                       "count": st.count_diff} for st in top]}
    text = json.dumps(result, indent=1, default=str)
    sys.stdout.write(text + "\n")
    if a.json is not None:
        a.json.write_text(text + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0 if math.isfinite(res.virtual_s) else 1


if __name__ == "__main__":
    sys.exit(main())
