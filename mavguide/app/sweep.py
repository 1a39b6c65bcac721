"""``mavguide sweep``: many in-process scenario runs over drawn variations, on local cores or Dask.

A sweep file (TOML) names base scenario configs, what varies by dotted config key, and the
controller variants compared on the same draws::

    [sweep]
    name = "robustness"
    bases = ["circle", "sinusoid-wind"]   # shipped names or paths (relative to this file)
    draws = 50                            # random draws per base and grid point
    seed = 1
    duration_s = 20.0                     # optional: override reference.duration_s
    divergence_m = 2.0                    # a run whose second-half error exceeds this diverged
    converged_m = 0.15                    # optional: a final error at or above this is a failure

    [sweep.set]                           # optional: the same value in every draw
    "sim.uplink_delay_s" = 0.03           # e.g. fly over a 60 ms round trip (the [sim] link)

    [sweep.grid]                          # every combination (Cartesian product)
    "controller.horizon" = [3, 7]

    [sweep.random]                        # one value per draw
    "truth.gain_factor" = { dist = "uniform", low = 0.6, high = 1.4 }
    "truth.tau_s" = { dist = "uniform", low = 0.6, high = 1.4, scale = "model.tau_s" }  # per axis
    "truth.noise.pos_m" = { dist = "log-uniform", low = 0.001, high = 0.02 }
    "reference.speed" = { dist = "normal", mean = 0.2, std = 0.02 }
    "truth.gusts" = { dist = "choice", values = [[], [{ axis = "x", start_s = 5.0, peak_m_s = 0.3 }]] }

    [sweep.obstacles]                     # optional: obstacles beside each draw's reference
    count = [0, 3]                        # how many: an integer or [min, max] (inclusive)
    side_m = [0.45, 0.8]                  # centre this far left or right of the path (m)
    safe_radius_m = 0.3                   # r_s (m): a number or [low, high]
    along_s = [5.0, 20.0]                 # beside the reference point of a time in this range (s)
    margin_m = 0.1                        # the whole reference stays this far outside every r_s (m)
    end_clear_s = 5.0                     # optional: the reference's last 5 s stay ...
    end_clear_m = 1.2                     # ... this far from every centre (m)
    shape = "sphere"                      # or "cylinder"; weight, sharpness: λ, k of (6)

    [[sweep.variants]]                    # default: one variant "nmpc"
    name = "NMPC"
    set = { "controller.alpha1" = 0.45 }  # dotted-key overrides of this variant
    [[sweep.variants]]
    name = "LBSC"
    run = { controller = "lbsc" }         # a [[scenario.runs]] entry (without label)

Keys are the config's dotted keys; ``name[i]`` indexes an array (``controller.r_diag[0]``,
``obstacles[1].center_m``).  Distributions: ``uniform`` (low, high), ``normal`` (mean, std),
``log-uniform`` (low, high > 0), ``choice`` (values; the row records the index).  For an array
key, numeric parameters may be arrays (one per axis) and every axis is drawn independently;
``scale = "KEY"`` multiplies the draw by the base config's value of KEY (e.g. ±40 % of the
model's τ).  Draw i of a sweep uses the random generator seeded with (seed, i) for every base,
grid point and variant, and sets ``truth.seed`` (the noise) to a value derived from it unless
``truth.seed`` is varied itself: the same seeds give the same rows on any machine or cluster
(``wall_s`` excepted; with ``virtual.solve_time = "measured"`` the solve times, and with them
N under ``horizon.adaptive = true``, follow this machine's wall clock and are not reproducible:
the sweep warns).  Values apply in the order
``[sweep.set]``, grid, random (file order), then the variant's ``set``; a varied table (e.g.
``"reference" = { dist = "choice", values = [{ path = "line", … }, …] }``) replaces the whole
table.  ``[sweep.obstacles]`` is drawn with the generator seeded (seed, i, 2) on the draw's
reference after those values and before the variants' overrides, so every variant meets the same
obstacles (:mod:`mavguide.app.sweep_obstacles`: the whole reference stays ``margin_m`` outside
every r_s, a path without room keeps fewer); they follow the base's own ``[[obstacles]]`` in the
draw's config, and the row records ``obstacles.requested`` and ``obstacles.placed``.
Each run is one in-process scenario run (:func:`mavguide_sim.scenarios.run_config`, the one loop
of ``mavguide scenario``: the daemon's loop against the simulator over the ``[sim]`` link, on a
virtual clock, the solve's duration from ``[virtual]``).  Execution: a local process pool
(``--workers N``, default all usable cores) or a Dask distributed cluster (``--scheduler
tcp://HOST:PORT``, extra ``[cluster]``); a worker builds each CasADi solver once and reuses it
for every run with the same controller side.
Dask workers need the same mavguide installed; ``dask worker ADDRESS --nworkers N --nthreads 1``
(the Python around each solve holds the GIL: processes scale, threads would not).

Outputs in ``--out DIR``: ``rows.jsonl`` (appended as runs finish: what ``--resume`` reads),
``rows.csv`` and ``rows.parquet`` (one row per draw and variant: varied values, seed, every
summary key, status and failure reason), ``aggregate.csv`` / ``aggregate.md`` (per variant:
median, p5, p95, worst of the main metrics; success / collision / divergence / convergence / error rates; with
several bases also per base and variant, ``aggregate_by_base.csv``; with ``[sweep.obstacles]``
per number of obstacles placed, ``aggregate_by_obstacles.csv``),
``distributions.png``, ``influence.png`` (the metric against the varied key with the largest
|Spearman ρ| within each base and variant) and ``draws/ID.toml`` for every failed draw and the
worst draw of each variant — ``mavguide scenario --config DIR/draws/ID.toml`` reproduces it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mavguide.app.sweep_exec import (
    TIMING_KEYS,
    DaskExecutor,
    Executor,
    InlineExecutor,
    LocalExecutor,
    Progress,
    execute,
    make_executor,
    read_rows,
    run_task,
)
from mavguide.app.sweep_report import aggregate, format_aggregate, toml_text, write_outputs
from mavguide.app.sweep_spec import SweepSpec, Task, Variant, find_sweep, load_sweep, tasks_of
from mavguide.errors import MavguideError

# the command; the parts live in sweep_spec (the file, the tasks), sweep_exec (running them) and
# sweep_report (the outputs) and are re-exported here
__all__ = [
    "TIMING_KEYS", "DaskExecutor", "Executor", "InlineExecutor", "LocalExecutor", "Progress", "SweepSpec",
    "Task", "Variant", "aggregate", "execute", "find_sweep", "format_aggregate", "load_sweep", "main",
    "make_executor", "read_rows", "run_task", "sweep", "tasks_of", "toml_text", "write_outputs",
]


# --------------------------------------------------------------------------- the command


def _prepare_out(out: Path, spec: SweepSpec, resume: bool) -> list[dict[str, Any]]:
    """Check ``out`` against the sweep (fingerprint); the rows already there when resuming."""
    meta = out / "sweep.json"
    rows = read_rows(out)
    if rows and not resume:
        raise MavguideError(f"{out} already holds {len(rows)} rows of a sweep: "
                            "use --resume, or another --out")
    if resume and meta.exists():
        old = json.loads(meta.read_text()).get("fingerprint")
        if old != spec.fingerprint:
            raise MavguideError(f"{out} holds another sweep (or the file or a base changed since; only "
                                "sweep.draws / --draws may change): use a new --out")
    out.mkdir(parents=True, exist_ok=True)
    meta.write_text(json.dumps({"fingerprint": spec.fingerprint, "file": spec.path,
                                "name": spec.name}) + "\n")
    return rows


def sweep(spec: SweepSpec, out: Path, executor: Executor, *, resume: bool = False, plots: bool = True,
          progress_stream: Any = None) -> tuple[dict[str, Any], bool]:
    """Run (or finish) a sweep into ``out``; returns (summary, interrupted)."""
    done = _prepare_out(out, spec, resume)
    tasks = tasks_of(spec)
    have = {(r["case"], r["variant"]) for r in done}
    todo = [t for t in tasks if (t.case, t.variant) not in have]
    prog = Progress(len(tasks), len(tasks) - len(todo), stream=progress_stream)
    keys = {(t.case, t.variant) for t in tasks}
    try:
        _, interrupted = execute(todo, executor, out / "rows.jsonl", progress=prog)
    except MavguideError:
        write_outputs(out, spec, [r for r in read_rows(out) if (r["case"], r["variant"]) in keys], tasks,
                      plots=False)
        raise
    rows = list({(r["case"], r["variant"]): r for r in reversed(read_rows(out))
                 if (r["case"], r["variant"]) in keys}.values())  # one row per run (the first kept)
    return write_outputs(out, spec, rows, tasks, plots=plots), interrupted


def main(argv: Sequence[str] | None = None) -> int:
    """``mavguide sweep FILE --out DIR [--workers N] [--scheduler tcp://HOST:PORT] [--resume]``."""
    ap = argparse.ArgumentParser(
        prog="mavguide sweep",
        description="Run a sweep file: many in-process scenario runs, local or on Dask.")
    ap.add_argument("file", help="the sweep TOML (see configs/sweeps/)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: usable cores; 0: in this process)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT (extra [cluster])")
    ap.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument("--draws", type=int, default=None, help="override sweep.draws (e.g. a quick look)")
    a = ap.parse_args(argv)
    if a.workers is not None and a.workers < 0:
        ap.error("--workers must be >= 0")
    spec = load_sweep(find_sweep(a.file), draws=a.draws)
    for w in spec.warnings:
        print(f"warning: {w}", file=sys.stderr)
    out = Path(a.out)
    executor = make_executor(a.workers, a.scheduler)
    where = (f"Dask at {a.scheduler} ({executor.workers} worker threads)" if a.scheduler
             else f"{executor.workers} local worker(s)" if a.workers != 0 else "this process")
    n = len(tasks_of(spec))
    print(f"sweep {spec.name}: {n} runs ({spec.draws} draws x {len(spec.bases)} base(s) x "
          f"{len(spec.variants)} variant(s)) on {where}", file=sys.stderr)
    t0 = time.monotonic()
    try:
        summary, interrupted = sweep(spec, out, executor, resume=a.resume, plots=not a.no_plots)
    finally:
        executor.close()
    print(format_aggregate(summary["aggregate"]))
    for note in summary["notes"]:
        print(f"note: {note}")
    print(f"{summary['runs']} runs in {out} ({time.monotonic() - t0:.1f} s); most influential varied key: "
          f"{summary['influential_key']} (Spearman ρ = {summary['spearman_rho']:+.2f}); "
          f"{len(summary['reproduction_configs'])} reproduction config(s) in {out}/draws/")
    if interrupted:
        print(f"interrupted: {summary['runs']} of {n} runs kept; finish with --resume", file=sys.stderr)
        return 130
    return 0
