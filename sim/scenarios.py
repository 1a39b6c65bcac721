"""The paper's section-5 scenarios, closed loop in-process (no sockets, as fast as the machine allows).

Each scenario is a TOML file in ``configs/`` whose ``[[scenario.runs]]`` list the controllers
to compare.  A run couples :class:`mavguide.control.guidance.Guidance` (the controller's nominal model)
with :class:`mavguide_sim.vehicle.TruthVehicle` (true parameters, RK4 sub-steps, gusts, noise) at the
sampling period δ through the one closed loop :func:`mavguide_sim.runner.fly`, and records one
trace row per step; :func:`summarize` is :func:`mavguide_sim.runner.summarize`.

Outputs in ``out_dir``: ``summary.json`` (per run, under ``"runs"``: rmse_pos_m over the second
half, rmse_yaw_rad, final_pos_err_m, max_abs_u, min_obstacle_clearance_m, fallback_steps,
slack_max, solve_ms_p50, solve_ms_p99, horizon_min, horizon_max, steps — other tools read these
names), ``trace.csv`` and PNG figures like the paper's.

The solve time here is the wall-clock time of the whole guidance step (Python included); it
feeds Algorithm 1 when a run leaves the horizon adaptive.  Scenario configs fix N as the paper
does, so their tracking numbers do not depend on the machine.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Hashable, MutableMapping, Sequence
from pathlib import Path
from typing import Any

from mavguide import config as cfgmod
from mavguide.config import Config, RunConfig
from mavguide.control.guidance import Guidance
from mavguide.control.metrics import SUMMARY_KEYS
from mavguide_sim import runner
from mavguide_sim.runner import RunTrace, run_variant, summarize

log = logging.getLogger(__name__)

__all__ = [
    "SUMMARY_KEYS", "RunTrace", "format_table", "run_config", "run_loaded", "run_scenario", "run_variant",
    "summarize",
]


def run_config(cfg: Config, run: RunConfig, duration_s: float | None = None, *,
               cache: MutableMapping[Hashable, Guidance] | None = None) -> RunTrace:
    """Fly one run of a scenario in-process and return its trace; each step is timed with
    :func:`time.perf_counter` (solve_ms, Algorithm 1).  See :func:`mavguide_sim.runner.run_config`."""
    return runner.run_config(cfg, run, duration_s, clock=time.perf_counter, cache=cache)


def write_trace(traces: Sequence[RunTrace], path: Path) -> None:
    """trace.csv: one row per step and run."""
    names = ["x", "y", "z", "psi", "u", "v", "w", "r"]
    header = (["label", "t_s"] + [f"{n}" for n in names] + [f"{n}_ref" for n in names]
              + ["u_x", "u_y", "u_z", "u_psi", "horizon", "solve_ms", "fallback", "slack",
                 "lyapunov", "lyapunov_rate", "clearance_m", "wind_x", "wind_y", "wind_z", "status",
                 "cert_bound", "cert_v1", "cert_scale"])
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for tr in traces:
            for i in range(len(tr.t_s)):
                w.writerow(
                    [tr.label, f"{tr.t_s[i]:.3f}"]
                    + [f"{v:.6g}" for v in tr.state[i]] + [f"{v:.6g}" for v in tr.ref[i]]
                    + [f"{v:.6g}" for v in tr.command[i]]
                    + [int(tr.horizon[i]), f"{tr.solve_ms[i]:.4f}", int(tr.fallback[i]), f"{tr.slack[i]:.4g}",
                       f"{tr.lyapunov[i]:.6g}", f"{tr.lyapunov_rate[i]:.6g}", f"{tr.clearance_m[i]:.4g}"]
                    + [f"{v:.4g}" for v in tr.wind[i]] + [tr.status[i]]
                    + ([f"{tr.cert_bound[i]:.6g}", f"{tr.cert_v1[i]:.6g}", f"{tr.cert_scale[i]:.4g}"]
                       if tr.cert_bound.size == tr.t_s.size else ["", "", ""])
                )


def run_scenario(path: str | Path, out_dir: str | Path, *, duration_s: float | None = None,
                 plots: bool = True) -> dict[str, Any]:
    """Run every ``[[scenario.runs]]`` of a config file; write summary.json, trace.csv, PNGs."""
    cfg = cfgmod.load(path)
    return run_loaded(cfg, out_dir, duration_s=duration_s, plots=plots)


def run_loaded(cfg: Config, out_dir: str | Path, *, duration_s: float | None = None,
               plots: bool = True) -> dict[str, Any]:
    """:func:`run_scenario` for an already loaded configuration."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = cfg.scenario.runs or (RunConfig(label="nmpc"), RunConfig(label="lbsc", controller="lbsc"))
    traces = []
    for run in runs:
        log.info("scenario %s: run %s", cfg.scenario.name, run.label)
        traces.append(run_config(cfg, run, duration_s))
    summary = {
        "scenario": cfg.scenario.name,
        "config": cfg.source,
        "dt_s": cfg.controller.dt_s,
        "duration_s": duration_s or cfg.reference.duration_s,
        "runs": [summarize(tr) for tr in traces],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_trace(traces, out / "trace.csv")
    if plots:
        from mavguide_sim.plots import plot_scenario

        plot_scenario(cfg, traces, out)
    return summary


def format_table(summary: dict[str, Any]) -> str:
    """A short fixed-width table of the runs of a summary."""
    lw = max([22] + [len(r["label"]) for r in summary["runs"]])
    cols = [("label", f"{{:<{lw}}}", lw), ("rmse_pos_m", "{:>10.4f}", 10),
            ("final_pos_err_m", "{:>10.4f}", 10),
            ("max_abs_u", "{:>7.3f}", 7), ("min_obstacle_clearance_m", "{:>9}", 9),
            ("fallback_steps", "{:>6d}", 6), ("slack_max", "{:>9.2e}", 9),
            ("solve_ms_p50", "{:>7.2f}", 7), ("solve_ms_p99", "{:>7.2f}", 7)]
    heads = ["run", "rmse_pos", "final_err", "max|u|", "min_clr", "fallbk", "slack_max", "ms_p50", "ms_p99"]
    lines = [f"scenario {summary['scenario']} ({summary['duration_s']:g} s, δ = {summary['dt_s']:g} s)",
             " ".join(f"{h:>{w}}" if i else f"{h:<{w}}" for i, (h, (_, _, w)) in enumerate(zip(heads, cols,
                                                                                               strict=True)))]
    for r in summary["runs"]:
        cells = []
        for key, fmt, width in cols:
            v = r[key]
            if key == "min_obstacle_clearance_m":
                cells.append(f"{'-':>{width}}" if v is None else f"{v:>{width}.3f}")
            elif v is None:  # e.g. solve times of a run over the simulated link (not timed)
                cells.append(f"{'-':>{width}}")
            else:
                cells.append(fmt.format(v))
        lines.append(" ".join(cells))
    return "\n".join(lines)
