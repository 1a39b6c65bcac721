"""``mavguide tune``: choose controller keys by minimising a sweep objective with Optuna.

The sweep file's ``[tune]`` table says what to tune and how a trial is scored::

    [tune]
    variant = "NMPC"                  # the variant whose keys are tuned (default: the first)
    metric = "rmse_pos_m"             # any numeric summary key of the rows
    statistic = "p95"                 # median | mean | p95 | worst (max) over the trial's runs
    trials = 30
    bases = ["circle", "obstacle"]    # optional: the sweep's bases the trials fly (default: all)
    max_collision_rate = 0.0          # constraints (rates over the trial's runs)
    max_divergence_rate = 0.0
    max_error_rate = 0.0
    max_u_total_variation_p95 = 60.0  # optional cap on the p95 of u's total variation

    [tune.params]                     # dotted config keys (``name[i]`` for an array element)
    "controller.alpha1" = { low = 0.1, high = 2.0, log = true }
    "controller.q_diag[4]" = { low = 10.0, high = 1000.0, log = true }
    "controller.horizon" = { low = 3, high = 12, int = true }

Each trial is the whole sweep (every base, grid point and draw — the same draws for every
trial) with the tuned variant's overrides plus the trial's values, run through the same
execution as ``mavguide sweep`` (local pool or ``--scheduler``; trials one after the other, the
runs of a trial in parallel).  Optuna's TPE sampler (seeded) proposes the values; a trial that
breaks a constraint is infeasible (``Trial.set_constraint``) and never chosen as best.

Outputs in ``--out DIR``: ``trials.csv`` (values, objective, rates, feasible), ``rows.jsonl``
(every run with its ``trial``), ``best.json`` and ``best-BASE.toml`` per base: a scenario config
with the best values that ``mavguide scenario --config`` and the daemon read.

``metric = "grid"`` tunes on the quality grid's goal (:mod:`mavguide.app.evaluate_grid`; a sweep
like ``configs/sweeps/grid.toml`` with the variants ``reference`` (default ``"LBSC"``) and
``paper`` (default ``"paper"``) beside the tuned one).  The cells are split into tuning and
hold-out cells before the first trial (:func:`mavguide.app.evaluate_grid.split`); a trial flies the
tuned variant on the tuning cells only and scores

    objective = (tuning cells that miss a goal) + m / (1 + m),

m the mean over the tuning cells of each cell's worse ratio, max(RMSE / allowed, TV / allowed):
fewer failing cells always wins, and between equal counts the cells nearer their goals
(m / (1 + m) < 1).  The reference rows (LBSC on every cell, the paper's settings on the clean
cells) are flown once, before the first trial, with the variants' own overrides, or read from a
grid run's rows (``--reference-rows DIR``, e.g. an ``evaluate grid --out DIR``); so the tuned keys
must not change them: only ``controller.*`` and ``horizon.*`` keys (the front end, ``compensation``,
is the one LBSC flies from).  The best trial is then flown on the hold-out cells, reported apart in
``best.json`` (``grid``: the tuning and hold-out summaries and tables) and never used to choose.
``statistic`` is not used.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavguide import config as cfgmod
from mavguide.app import sweep as sw
from mavguide.app import sweep_exec as se
from mavguide.app import sweep_report as sr
from mavguide.app import sweep_spec as ss
from mavguide.errors import ConfigError, MavguideError

__all__ = ["TuneSpec", "grid_objective", "load_tune", "main", "tune"]

STATISTICS = ("median", "mean", "p95", "worst")
CONSTRAINTS = ("max_collision_rate", "max_divergence_rate", "max_error_rate", "max_u_total_variation_p95")


@dataclass(frozen=True, slots=True)
class Param:
    """One tuned key: a float (``log`` scale optional) or an integer range."""

    key: str
    low: float
    high: float
    log: bool = False
    integer: bool = False


@dataclass(frozen=True, slots=True)
class TuneSpec:
    """The validated ``[tune]`` table of a sweep file."""

    variant: sw.Variant
    metric: str
    statistic: str
    trials: int
    params: tuple[Param, ...]
    limits: Mapping[str, float]
    bases: tuple[str, ...] = ()   # the sweep's bases the trials fly (empty: all)
    reference: str = "LBSC"       # metric = "grid": the reference variant (LBSC) and the paper's settings
    paper: str = "paper"


def load_tune(spec: sw.SweepSpec) -> TuneSpec:
    """Validate ``spec.tune``; errors name the file, the key and the allowed values."""
    f = spec.path
    t = spec.tune
    if not t:
        ss.fail(f, "tune", "the sweep file has no [tune] table")
    ss.check_keys(t, ("variant", "metric", "statistic", "trials", "bases", "params", "reference", "paper",
                      *CONSTRAINTS), f, "tune")
    all_bases = [b.name for b in spec.bases]
    bases = t.get("bases", all_bases)
    if (not isinstance(bases, list) or not bases or len(set(bases)) != len(bases)
            or any(b not in all_bases for b in bases)):
        ss.fail(f, "tune.bases", f"expected distinct names of sweep bases, got {bases!r}; "
                                  f"allowed: {', '.join(map(repr, all_bases))}")
    names = [v.name for v in spec.variants]
    vname = t.get("variant", names[0])
    if vname not in names:
        ss.fail(f, "tune.variant", f"value {vname!r} not allowed; allowed: {', '.join(map(repr, names))}")
    metric = t.get("metric", "rmse_pos_m")
    allowed_metrics = ("rmse_pos_m", "rmse_yaw_rad", "final_pos_err_m", "max_pos_err_second_half_m",
                       "u_total_variation", "max_abs_u", "fallback_steps", "slack_max", "grid")
    if metric not in allowed_metrics:
        ss.fail(f, "tune.metric",
                 f"value {metric!r} not allowed; allowed: {', '.join(map(repr, allowed_metrics))}")
    stat = t.get("statistic", "p95")
    if stat not in STATISTICS:
        ss.fail(f, "tune.statistic",
                 f"value {stat!r} not allowed; allowed: {', '.join(map(repr, STATISTICS))}")
    trials = t.get("trials", 20)
    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 100_000:
        ss.fail(f, "tune.trials", f"expected an integer, got {trials!r}; allowed: >= 1 and <= 100000")
    limits = {"max_collision_rate": 0.0, "max_divergence_rate": 0.0, "max_error_rate": 0.0}
    for k in CONSTRAINTS:
        if k in t:
            v = t[k]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                ss.fail(f, f"tune.{k}", f"expected a number, got {v!r}; allowed: >= 0")
            limits[k] = float(v)
    ptab = ss.expect_table(t.get("params"), f, "tune.params")
    if not ptab:
        ss.fail(f, "tune.params", "give at least one key to tune")
    params = []
    for key, p in ptab.items():
        where = f"tune.params.{key}"
        pt = ss.expect_table(p, f, where)
        ss.check_keys(pt, ("low", "high", "log", "int"), f, where)
        for b in ("low", "high"):
            if b not in pt:
                ss.fail(f, f"{where}.{b}", "required key is missing")
            if isinstance(pt[b], bool) or not isinstance(pt[b], int | float) or not math.isfinite(pt[b]):
                ss.fail(f, f"{where}.{b}", f"expected a number, got {pt[b]!r}")
        lo, hi = float(pt["low"]), float(pt["high"])
        if lo >= hi:
            ss.fail(f, f"{where}.low", f"low {lo:g} must be < high {hi:g}")
        log, integer = pt.get("log", False), pt.get("int", False)
        if not isinstance(log, bool) or not isinstance(integer, bool):
            ss.fail(f, where, "log and int are true or false")
        if log and lo <= 0:
            ss.fail(f, f"{where}.low", f"value {lo:g} out of range; allowed with log = true: > 0")
        try:
            ss.parse_key(key)
        except ValueError as exc:
            ss.fail(f, where, str(exc))
        params.append(Param(key, lo, hi, log, integer))
    reference, paper = t.get("reference", "LBSC"), t.get("paper", "paper")
    if metric == "grid":
        for key, name in (("reference", reference), ("paper", paper)):
            if name not in names or name == vname:
                ss.fail(f, f"tune.{key}", f"metric = 'grid' needs the variant {name!r} beside the tuned "
                                          f"{vname!r}; the sweep's variants: {', '.join(map(repr, names))}")
        for prm in params:
            if not prm.key.startswith(("controller.", "horizon.")):
                ss.fail(f, f"tune.params.{prm.key}",
                        "metric = 'grid' tunes controller.* and horizon.* keys only (the reference rows "
                        "are flown once, from the same front end)")
    variant = next(v for v in spec.variants if v.name == vname)
    # every key must be a config key that takes the range's ends (the config's own messages)
    for prm in params:
        for end in (prm.low, prm.high):
            value: Any = int(end) if prm.integer else end
            for base in spec.bases:
                try:
                    data = ss.apply_values(base, {}, {**variant.overrides, prm.key: value},
                                           spec.duration_s, f,
                                     f"tune.params.{prm.key}")
                    cfgmod.from_dict(data, source=f"{f} ({base.name}, tune.params.{prm.key} = {value!r})")
                except ConfigError as exc:
                    raise ConfigError(str(exc)) from None
    return TuneSpec(variant=variant, metric=metric, statistic=stat, trials=trials, params=tuple(params),
                    limits=limits, bases=tuple(bases), reference=str(reference), paper=str(paper))


def _statistic(a: np.ndarray, stat: str) -> float:
    if stat == "median":
        return float(np.median(a))
    if stat == "mean":
        return float(np.mean(a))
    if stat == "p95":
        return float(np.percentile(a, 95))
    return float(np.max(a))


def grid_objective(table: Sequence[Mapping[str, Any]]) -> float:
    """The grid objective of judged cells (:func:`mavguide.app.evaluate_grid.cells` rows): the cells
    that miss a goal plus m / (1 + m), m the mean of max(RMSE / allowed, TV / allowed); inf
    without cells or when a ratio is not finite (a run missing)."""
    ratios = [(float(c["rmse_vs_allowed"]), float(c["tv_vs_allowed"])) for c in table]
    if not ratios or not all(math.isfinite(a) and math.isfinite(b) for a, b in ratios):
        return math.inf
    worst = [max(a, b) for a, b in ratios]
    m = float(np.mean(worst))
    return sum(not c["ok"] for c in table) + m / (1.0 + m)


class _Grid:
    """metric = "grid": the split, the reference rows and the judging of a trial's rows."""

    def __init__(self, spec: sw.SweepSpec, ts: TuneSpec) -> None:
        from mavguide.app import evaluate_grid as eg

        self.spec, self.ts, self.eg = spec, ts, eg
        labels = eg._labels(spec)
        self.sets = eg.split(labels)
        noise_min = min(lab["noise_pos_cm"] for lab in labels)
        self.clean = {gi for gi, lab in enumerate(labels) if lab["noise_pos_cm"] == noise_min
                      and lab["link_ms"] == 0.0}
        self.reference_rows: list[dict[str, Any]] = []

    def cells_of(self, which: str) -> set[int]:
        """The grid indices of the "tune" or "holdout" cells."""
        return {gi for gi, s in enumerate(self.sets) if s == which}

    def reference_tasks(self) -> list[sw.Task]:
        """LBSC on every cell, the paper's settings on the clean cells."""
        by = {v.name: v for v in self.spec.variants}
        return [t for t in sw.tasks_of(self.spec, [by[self.ts.reference], by[self.ts.paper]])
                if t.variant == self.ts.reference or t.grid in self.clean]

    def use_reference_rows(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Take the reference rows from a grid run (every reference task must be there, ok)."""
        want = {(t.grid, t.variant) for t in self.reference_tasks()}
        got = {(int(r["grid"]), str(r["variant"])): dict(r) for r in rows
               if r.get("status") == "ok" and (int(r["grid"]), str(r["variant"])) in want}
        missing = sorted(want - set(got))
        if missing:
            raise MavguideError(f"--reference-rows lacks {len(missing)} of the reference runs "
                                f"(grid, variant), e.g. {missing[:3]}")
        self.reference_rows = list(got.values())

    def judge(self, rows: Sequence[Mapping[str, Any]], which: str) -> list[dict[str, Any]]:
        """The judged cells of ``which`` ("tune" / "holdout") from the tuned variant's ``rows``."""
        table = self.eg.cells(self.spec, [*self.reference_rows, *rows], evaluated=self.ts.variant.name,
                              reference=self.ts.reference, paper=self.ts.paper, holdout=True)
        return [c for c in table if c["set"] == which]


def score(rows: Sequence[Mapping[str, Any]], ts: TuneSpec,
          table: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Objective, rates and constraint margins (≤ 0: satisfied) of one trial's rows; with
    metric = "grid" the objective is :func:`grid_objective` of the judged ``table``."""
    n = len(rows)
    vals = sr.finite_values(r.get(ts.metric) for r in rows if r.get("status") == "ok")
    tv = sr.finite_values(r.get("u_total_variation") for r in rows if r.get("status") == "ok")
    rates = {
        "collision_rate": sum(bool(r.get("collision")) for r in rows) / n,
        "divergence_rate": sum(bool(r.get("diverged")) for r in rows) / n,
        "error_rate": sum(r.get("status") != "ok" for r in rows) / n,
    }
    if ts.metric == "grid":
        objective = grid_objective(table or [])
    else:
        objective = _statistic(vals, ts.statistic) if vals.size else math.inf
    tv95 = float(np.percentile(tv, 95)) if tv.size else math.inf
    margins = {"collision_rate": rates["collision_rate"] - ts.limits["max_collision_rate"],
               "divergence_rate": rates["divergence_rate"] - ts.limits["max_divergence_rate"],
               "error_rate": rates["error_rate"] - ts.limits["max_error_rate"],
               "objective_finite": 0.0 if math.isfinite(objective) else 1.0}
    if "max_u_total_variation_p95" in ts.limits:
        tv_margin = tv95 - ts.limits["max_u_total_variation_p95"]
        margins["u_total_variation_p95"] = tv_margin if math.isfinite(tv_margin) else 1e12
    return {"objective": objective, "u_total_variation_p95": tv95, **rates, "margins": margins,
            "feasible": all(m <= 0 for m in margins.values())}


def tune(spec: sw.SweepSpec, ts: TuneSpec, out: Path, executor: sw.Executor, *, trials: int | None = None,
         seed: int = 0, log: Any = print,
         reference_rows: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Run the study; write trials.csv, rows.jsonl, best.json, best-BASE.toml; returns best.json's
    content.  ``reference_rows``: metric = "grid", the reference variants' rows of a grid run
    (flown here otherwise)."""
    try:
        import optuna
    except ImportError:
        raise MavguideError("mavguide tune needs Optuna: pip install 'mavguide[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if ts.bases:
        spec = dataclasses.replace(spec, bases=tuple(b for b in spec.bases if b.name in ts.bases))
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "rows.jsonl"
    rows_path.write_text("")
    sampler = optuna.samplers.TPESampler(seed=seed)  # constraints: Trial.set_constraint (Optuna >= 5)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    records: list[dict[str, Any]] = []
    n_trials = trials or ts.trials
    grid = _Grid(spec, ts) if ts.metric == "grid" else None
    tables: dict[int, list[dict[str, Any]]] = {}
    if grid is not None:
        if reference_rows is not None:
            grid.use_reference_rows(reference_rows)
        else:
            ref_tasks = grid.reference_tasks()
            log(f"grid: {len(grid.cells_of('tune'))} tuning and {len(grid.cells_of('holdout'))} hold-out "
                f"cells; flying the {len(ref_tasks)} reference runs once")
            grid.reference_rows, interrupted = sw.execute(ref_tasks, executor, out / "reference-rows.jsonl")
            if interrupted:
                raise MavguideError("interrupted while flying the reference rows")
    for i in range(n_trials):
        trial = study.ask()
        values: dict[str, Any] = {}
        for p in ts.params:
            if p.integer:
                values[p.key] = trial.suggest_int(p.key, int(p.low), int(p.high), log=p.log)
            else:
                values[p.key] = trial.suggest_float(p.key, p.low, p.high, log=p.log)
        v = sw.Variant(name=ts.variant.name, run=ts.variant.run, overrides={**ts.variant.overrides, **values})
        tasks = sw.tasks_of(spec, [v])
        if grid is not None:
            keep = grid.cells_of("tune")
            tasks = [t for t in tasks if t.grid in keep]
        t0 = time.monotonic()
        def tag(row: dict[str, Any], trial_no: int = i) -> None:
            row["trial"] = trial_no

        rows, interrupted = sw.execute(tasks, executor, rows_path, on_row=tag)
        if interrupted:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            log(f"interrupted during trial {i}")
            break
        table = grid.judge(rows, "tune") if grid is not None else None
        if table is not None:
            tables[i] = table
        sc = score(rows, ts, table)
        for name, margin in sc["margins"].items():
            trial.set_constraint(name, margin)
        study.tell(trial, sc["objective"] if math.isfinite(sc["objective"]) else 1e12)
        rec = {"trial": i, **values, "objective": sc["objective"], "feasible": sc["feasible"],
               "collision_rate": sc["collision_rate"], "divergence_rate": sc["divergence_rate"],
               "error_rate": sc["error_rate"], "u_total_variation_p95": sc["u_total_variation_p95"],
               "runs": len(rows), "wall_s": time.monotonic() - t0}
        if table is not None:
            rec["grid_cells_ok"] = sum(bool(c["ok"]) for c in table)
            rec["grid_cells"] = len(table)
        records.append(rec)
        what = (f"grid objective ({rec['grid_cells_ok']}/{rec['grid_cells']} tuning cells meet every goal)"
                if table is not None else f"{ts.statistic} {ts.metric}")
        log(f"trial {i:>3}: {what} = {sc['objective']:.5g}"
            f"{'' if sc['feasible'] else ' (infeasible)'}  "
            + "  ".join(f"{k} = {val:.4g}" for k, val in values.items()))
    if records:
        with (out / "trials.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(records[0]))
            w.writeheader()
            w.writerows(records)
    feasible = [r for r in records if r["feasible"]]
    best = min(feasible, key=lambda r: r["objective"]) if feasible else None
    result: dict[str, Any] = {"metric": ts.metric, "statistic": ts.statistic, "trials": len(records),
                              "feasible_trials": len(feasible), "best": best, "configs": []}
    if best is not None:
        values = {p.key: best[p.key] for p in ts.params}
        if grid is not None:  # the hold-out cells: flown once, with the best values, after choosing
            v = sw.Variant(name=ts.variant.name, run=ts.variant.run,
                           overrides={**ts.variant.overrides, **values})
            keep = grid.cells_of("holdout")
            hold_rows, _ = sw.execute([t for t in sw.tasks_of(spec, [v]) if t.grid in keep], executor,
                                      out / "holdout-rows.jsonl")
            hold = grid.judge(hold_rows, "holdout")
            tuned = tables[int(best["trial"])]
            result["grid"] = {"tune": grid.eg.summary_lines(tuned), "holdout": grid.eg.summary_lines(hold),
                              "tune_cells": tuned, "holdout_cells": hold}
            for line in (*result["grid"]["tune"], *result["grid"]["holdout"]):
                log(line)
        for base in spec.bases:
            data = ss.apply_values(base, {}, {**ts.variant.overrides, **values}, None, spec.path, "tune")
            data["scenario"] = {"name": f"{base.name}-tuned",
                                "runs": [{"label": f"{ts.variant.name} (tuned)", **ts.variant.run}]}
            cfgmod.from_dict(data, source=f"best-{base.name}.toml")  # it must load
            path = out / f"best-{base.name}.toml"
            path.write_text(sw.toml_text(data, f"# mavguide tune: best of {len(records)} trials by "
                                            f"{ts.statistic} {ts.metric} = {best['objective']:.6g} "
                                            f"(trial {best['trial']}), from {spec.path}\n# tuned: "
                                            + json.dumps(values)))
            result["configs"].append(str(path))
    (out / "best.json").write_text(json.dumps(result, indent=2, default=se.json_default) + "\n")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """``mavguide tune FILE --out DIR [--trials N] [--workers N] [--scheduler tcp://H:P] [--seed S]
    [--reference-rows DIR]``."""
    ap = argparse.ArgumentParser(
        prog="mavguide tune", description="Tune controller keys over a sweep with Optuna (extra [tune]).")
    ap.add_argument("file", help="a sweep TOML with a [tune] table")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--trials", type=int, default=None, help="override tune.trials")
    ap.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: usable cores; 0: in this process)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT (extra [cluster])")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's seed")
    ap.add_argument("--draws", type=int, default=None, help="override sweep.draws (runs per trial)")
    ap.add_argument("--reference-rows", default=None, metavar="DIR",
                    help="metric = 'grid': the reference rows of a grid run in DIR (else flown first)")
    a = ap.parse_args(argv)
    if a.trials is not None and a.trials < 1:
        ap.error("--trials must be >= 1")
    spec = sw.load_sweep(sw.find_sweep(a.file), draws=a.draws)
    ts = load_tune(spec)
    executor = sw.make_executor(a.workers, a.scheduler)
    try:
        ref = se.read_rows(Path(a.reference_rows)) if a.reference_rows else None
        res = tune(spec, ts, Path(a.out), executor, trials=a.trials, seed=a.seed, reference_rows=ref)
    finally:
        executor.close()
    if res["best"] is None:
        print(f"no feasible trial in {res['trials']}: see {a.out}/trials.csv", file=sys.stderr)
        return 1
    what = "grid objective" if res["metric"] == "grid" else f"{res['statistic']} {res['metric']}"
    print(f"best (trial {res['best']['trial']}): {what} = "
          f"{res['best']['objective']:.6g}; configs: {', '.join(res['configs'])}")
    return 0
