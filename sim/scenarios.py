"""The paper's section-5 scenarios, closed loop in-process (no sockets, as fast as the machine allows).

Each scenario is a TOML file in ``configs/`` whose ``[[scenario.runs]]`` list the controllers
to compare.  A run couples :class:`mavguide.control.guidance.Guidance` (the controller's nominal model)
with :class:`mavguide_sim.vehicle.TruthVehicle` (true parameters, RK4 sub-steps, gusts, noise) at the
sampling period δ, and records one trace row per step.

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
import dataclasses
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mavguide import config as cfgmod
from mavguide.config import Config, RunConfig
from mavguide.control.guidance import Guidance
from mavguide.control.horizon import HorizonPolicy
from mavguide.control.nmpc import Plan
from mavguide.control.obstacles import clearance
from mavguide.link.frames import wrap_angle
from mavguide_sim.vehicle import TruthVehicle

log = logging.getLogger(__name__)

__all__ = ["RunTrace", "format_table", "run_config", "run_scenario", "summarize"]

SUMMARY_KEYS = (
    "rmse_pos_m", "rmse_yaw_rad", "final_pos_err_m", "max_abs_u", "min_obstacle_clearance_m",
    "fallback_steps", "slack_max", "solve_ms_p50", "solve_ms_p99", "horizon_min", "horizon_max", "steps",
)


@dataclass(slots=True)
class RunTrace:
    """Arrays of one closed-loop run, one row per control step k (t = k·δ)."""

    label: str
    t_s: NDArray[np.float64]
    state: NDArray[np.float64]       # (n, 8) true state, ENU/FLU
    ref: NDArray[np.float64]         # (n, 8) reference, ψ_r unwrapped
    command: NDArray[np.float64]     # (n, 4) applied command
    horizon: NDArray[np.int64]
    solve_ms: NDArray[np.float64]    # wall time of the guidance step
    fallback: NDArray[np.bool_]
    slack: NDArray[np.float64]
    lyapunov: NDArray[np.float64]
    lyapunov_rate: NDArray[np.float64]
    clearance_m: NDArray[np.float64]  # NaN without obstacles
    wind: NDArray[np.float64]         # (n, 3)
    status: list[str]


def run_variant(cfg: Config, run: RunConfig) -> tuple[Config, Guidance]:
    """The configuration of one run (overrides applied) and its guidance law."""
    ref = cfg.reference if run.speed is None else dataclasses.replace(cfg.reference, speed=run.speed)
    ctrl = cfg.controller if run.horizon is None else dataclasses.replace(cfg.controller, horizon=run.horizon)
    if run.r_rate_diag is not None:
        ctrl = dataclasses.replace(ctrl, r_rate_diag=run.r_rate_diag)
    hz = cfg.horizon
    if run.horizon is not None:
        hz = dataclasses.replace(hz, adaptive=False, n_min=min(hz.n_min, run.horizon),
                                 n_max=max(hz.n_max, run.horizon))
    c = dataclasses.replace(cfg, reference=ref, controller=ctrl, horizon=hz)
    g = Guidance(c, controller=run.controller, stability_constraint=run.stability_constraint,
                 obstacle_penalty=run.obstacle_penalty, clock=time.perf_counter)
    return c, g


def run_config(cfg: Config, run: RunConfig, duration_s: float | None = None) -> RunTrace:
    """Fly one run of a scenario in-process and return its trace."""
    c, g = run_variant(cfg, run)
    dt = c.controller.dt_s
    steps = round((duration_s or c.reference.duration_s) / dt)
    tr = c.truth
    veh = TruthVehicle(tr.params(c.model), tr.initial_state, gusts=tr.gusts, noise=tr.noise,
                       seed=tr.seed, substeps=tr.substeps)
    policy = HorizonPolicy.from_config(c.horizon, dt)
    n = c.controller.horizon
    plan: Plan | None = None
    rows: dict[str, list[Any]] = {k: [] for k in (
        "t", "x", "u", "n", "ms", "fb", "slack", "v", "vdot", "clr", "wind", "status")}
    for k in range(steps + 1):
        t = k * dt
        x = veh.measure()
        t0 = time.perf_counter()
        res = g.step(x, t, plan, horizon=n)
        t_p = time.perf_counter() - t0
        plan = res.plan
        d = res.diag
        clr = clearance(veh.state[0:3], c.obstacles)
        rows["t"].append(t)
        rows["x"].append(veh.state)
        rows["u"].append(res.command)
        rows["n"].append(n if g.nmpc is not None else 0)
        rows["ms"].append(t_p * 1e3)
        rows["fb"].append(d.fallback)
        rows["slack"].append(d.slack if math.isfinite(d.slack) else 0.0)
        rows["v"].append(d.lyapunov)
        rows["vdot"].append(d.lyapunov_rate)
        rows["clr"].append(math.nan if clr is None else clr)
        rows["wind"].append(veh.wind())
        rows["status"].append(d.status)
        if g.nmpc is not None:
            n = policy.next_n(n, t_p)
        if k < steps:
            veh.step(res.command, dt)
    ts = np.asarray(rows["t"])
    ref, _ = g.reference.sample(ts)
    return RunTrace(
        label=run.label, t_s=ts, state=np.asarray(rows["x"]), ref=ref, command=np.asarray(rows["u"]),
        horizon=np.asarray(rows["n"], dtype=np.int64), solve_ms=np.asarray(rows["ms"]),
        fallback=np.asarray(rows["fb"], dtype=bool), slack=np.asarray(rows["slack"]),
        lyapunov=np.asarray(rows["v"]), lyapunov_rate=np.asarray(rows["vdot"]),
        clearance_m=np.asarray(rows["clr"]), wind=np.asarray(rows["wind"]), status=rows["status"],
    )


def summarize(tr: RunTrace) -> dict[str, Any]:
    """The summary.json entry of one run (keys of :data:`SUMMARY_KEYS` plus a few extras)."""
    pos_err = np.linalg.norm(tr.state[:, 0:3] - tr.ref[:, 0:3], axis=1)
    yaw_err = np.abs(np.asarray(wrap_angle(tr.state[:, 3] - tr.ref[:, 3])))
    half = tr.t_s >= 0.5 * tr.t_s[-1]
    nmpc = bool(np.any(tr.horizon > 0))
    clr = tr.clearance_m[np.isfinite(tr.clearance_m)]
    out: dict[str, Any] = {
        "label": tr.label,
        "rmse_pos_m": float(np.sqrt(np.mean(pos_err[half] ** 2))),
        "rmse_yaw_rad": float(np.sqrt(np.mean(yaw_err[half] ** 2))),
        "final_pos_err_m": float(pos_err[-1]),
        "max_abs_u": float(np.max(np.abs(tr.command))),
        "min_obstacle_clearance_m": float(np.min(clr)) if clr.size else None,
        "fallback_steps": int(np.sum(tr.fallback)) if nmpc else 0,
        "slack_max": float(np.max(tr.slack)),
        "solve_ms_p50": float(np.percentile(tr.solve_ms, 50)),
        "solve_ms_p99": float(np.percentile(tr.solve_ms, 99)),
        "horizon_min": int(np.min(tr.horizon)),
        "horizon_max": int(np.max(tr.horizon)),
        "steps": len(tr.t_s),
        # extras (not part of the fixed key set)
        "max_pos_err_second_half_m": float(np.max(pos_err[half])),
        "u_total_variation": float(np.sum(np.abs(np.diff(tr.command, axis=0)))),
        "entered_safety_region": bool(clr.size and np.min(clr) < 0.0),
        "controller": "nmpc" if nmpc else "lbsc",
    }
    return out


def write_trace(traces: Sequence[RunTrace], path: Path) -> None:
    """trace.csv: one row per step and run."""
    names = ["x", "y", "z", "psi", "u", "v", "w", "r"]
    header = (["label", "t_s"] + [f"{n}" for n in names] + [f"{n}_ref" for n in names]
              + ["u_x", "u_y", "u_z", "u_psi", "horizon", "solve_ms", "fallback", "slack",
                 "lyapunov", "lyapunov_rate", "clearance_m", "wind_x", "wind_y", "wind_z", "status"])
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
            else:
                cells.append(fmt.format(v))
        lines.append(" ".join(cells))
    return "\n".join(lines)
