"""Scaling benchmark of ``mavguide sweep`` (not a test): draws per second on 1 and 2 local workers
and on a loopback Dask cluster (a scheduler and two one-thread worker processes, started here).

The workload: ``--draws`` draws of the circle scenario (40 s, N = 7, NMPC; true K and τ drawn
±40 %), the same draws for every configuration.  Each configuration first flies warm-up runs
until every worker process has flown one (process start, imports, CasADi solver
build: excluded), then the timed draws.
Printed per configuration: wall time, draws/s, the p50/p95 of one run's time inside the worker
(``wall_s``), the overhead per draw = (workers × wall − Σ run times) / draws (scheduling,
pickling, result transport; idle tails included), and the speed-up against 1 worker::

    python -m mavguide.app.sweep_bench              # 24 draws per configuration
    python -m mavguide.app.sweep_bench --draws 48 --json scaling.json

Timings depend on the machine's load: run it on a quiet machine (the load average is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.app import sweep as sw
from mavguide.app import sweep_exec as se

__all__ = ["main"]

WORKLOAD = """
[sweep]
name = "scaling"
base = "circle"
draws = {draws}
seed = 99
[sweep.random]
"truth.gain_factor" = {{ dist = "uniform", low = 0.6, high = 1.4 }}
"truth.tau_s" = {{ dist = "uniform", low = 0.6, high = 1.4, scale = "model.tau_s" }}
"""


def _timed(executor: sw.Executor, tasks: Sequence[sw.Task], warm: Sequence[sw.Task]) -> dict[str, Any]:
    seen: set[int] = set()
    for _ in range(20):  # warm up until every worker process has flown (and built its solver)
        seen |= {r["worker"] for r in executor.run(warm)}
        if len(seen) >= executor.workers:
            break
    t0 = time.perf_counter()
    rows = list(executor.run(tasks))
    wall = time.perf_counter() - t0
    runs = np.array([r["wall_s"] for r in rows])
    n = len(rows)
    workers = executor.workers
    return {
        "workers": workers, "draws": n, "wall_s": wall, "draws_per_s": n / wall,
        "run_s_p50": float(np.percentile(runs, 50)), "run_s_p95": float(np.percentile(runs, 95)),
        "overhead_per_draw_ms": 1e3 * (workers * wall - float(np.sum(runs))) / n,
        "ok": sum(r["status"] == "ok" for r in rows),
        "rows": {(r["case"], r["variant"]): {k: v for k, v in r.items() if k not in sw.TIMING_KEYS}
                 for r in rows},
    }


def _dask_cluster(d: Path) -> tuple[str, list[subprocess.Popen[bytes]]]:
    sched_file = d / "scheduler.json"
    cmd = [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
           "--scheduler-file", str(sched_file)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    deadline = time.monotonic() + 60
    while not sched_file.exists() or not sched_file.read_text().strip():
        if time.monotonic() > deadline or procs[0].poll() is not None:
            raise RuntimeError("the Dask scheduler did not start")
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    for i in range(2):
        cmd = [sys.executable, "-m", "dask", "worker", address, "--nworkers", "1", "--nthreads", "1",
               "--no-dashboard", "--local-directory", str(d / f"w{i}")]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    from distributed import Client

    with Client(address, timeout="30s") as c:
        c.wait_for_workers(2, timeout=60)
    return address, procs


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``python -m mavguide.app.sweep_bench``)."""
    ap = argparse.ArgumentParser(prog="python -m mavguide.app.sweep_bench",
                                 description="Scaling benchmark of mavguide sweep (not a test).")
    ap.add_argument("--draws", type=int, default=24)
    ap.add_argument("--no-dask", action="store_true", help="skip the loopback Dask cluster")
    ap.add_argument("--json", default=None, help="write every number to this file")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        (d / "w.toml").write_text(WORKLOAD.format(draws=a.draws + 4))
        spec = sw.load_sweep(d / "w.toml")
        all_tasks = sw.tasks_of(spec)
        warm, tasks = all_tasks[:4], all_tasks[4:]
        results: dict[str, dict[str, Any]] = {}
        for w in (1, 2):
            ex = sw.LocalExecutor(w)
            try:
                results[f"local x{w}"] = _timed(ex, tasks, warm[: 2 * w])
            finally:
                ex.close()
            print(f"  done local x{w}", file=sys.stderr)
        if not a.no_dask:
            address, procs = _dask_cluster(d)
            try:
                dex = sw.DaskExecutor(address)
                try:
                    results["dask 2 workers"] = _timed(dex, tasks, warm)
                finally:
                    dex.close()
            finally:
                for p in reversed(procs):
                    p.terminate()
                    p.wait(timeout=20)
            print("  done dask", file=sys.stderr)
    ref = results["local x1"]
    same = all(r["rows"] == ref["rows"] for r in results.values())
    print(f"sweep scaling: {a.draws} draws of circle (40 s, NMPC N = 7), {se.usable_cores()} usable cores, "
          f"load average {load0:.2f} at start, {os.getloadavg()[0]:.2f} at end")
    print(f"{'configuration':<16} {'wall s':>8} {'draws/s':>8} {'speed-up':>9} {'run p50 s':>10} "
          f"{'run p95 s':>10} {'overhead/draw ms':>17}")
    for k, r in results.items():
        speedup = r["draws_per_s"] / ref["draws_per_s"]
        print(f"{k:<16} {r['wall_s']:>8.2f} {r['draws_per_s']:>8.2f} {speedup:>8.2f}x "
              f"{r['run_s_p50']:>10.3f} {r['run_s_p95']:>10.3f} {r['overhead_per_draw_ms']:>17.1f}")
    print(f"identical rows (timings excepted) in every configuration: {same}")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "draws": a.draws, "cores_usable": se.usable_cores(), "loadavg_start": load0,
            "loadavg_end": os.getloadavg()[0], "identical_rows": same,
            "results": {k: {kk: vv for kk, vv in r.items() if kk != "rows"} for k, r in results.items()},
        }, indent=2) + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
