"""The paper's section-5 scenarios, and every in-process run: through the one loop on a virtual clock.

Each scenario is a TOML file in ``configs/`` whose ``[[scenario.runs]]`` list the controllers
to compare.  A run is one :class:`mavguide_sim.flight.VirtualFlight`: the daemon's own loop
(:class:`mavguide.link.loop.GuidanceLoop`, ``--engage auto``) against the simulator's own vehicle
(:class:`mavguide_sim.simulation.Simulation`: the true parameters, gusts, noise of ``[truth]``, the
autopilot and link of ``[sim]``), the solve's time on the virtual clock from ``[virtual]``.  The
run's metrics are the daemon's own summary of its records (:func:`mavguide.app.recorder.summarize`
over the guided ticks: the measured state against the reference at the time it describes).

A scenario's path and obstacles are in the truth frame (``reference.origin = "absolute"``): the
simulated EKF's origin is put at the truth's origin and the ground at z = 0 for it
(:func:`flight_config`; the other realism keys of ``[sim]`` stay as configured), and a vehicle
whose ``truth.initial_state`` is above the ground starts airborne (``sim.start_on_ground = false``).

Outputs in ``out_dir``: ``summary.json`` (per run, under ``"runs"``: rmse_pos_m over the second
half, rmse_yaw_rad, final_pos_err_m, max_abs_u, min_obstacle_clearance_m, fallback_steps,
slack_max, solve_ms_p50, solve_ms_p99, horizon_min, horizon_max, steps — other tools read these
names), ``trace.csv`` (the guided ticks of every run), PNG figures like the paper's, and per run
the daemon's own logs in a folder named after it (``flight.tlog``, ``guidance.csv``,
``summary.json``, ``truth.csv``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import re
from collections.abc import Hashable, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide import config as cfgmod
from mavguide.config import Config, RunConfig
from mavguide.control.guidance import Guidance
from mavguide.control.metrics import SUMMARY_KEYS, certificate_summary
from mavguide.control.metrics import summarize as summarize_arrays
from mavguide.link.loop import TickRecord
from mavguide_sim.flight import FlightResult, VirtualFlight
from mavguide_sim.simulation import TruthRow

log = logging.getLogger(__name__)

__all__ = [
    "SUMMARY_KEYS", "RunTrace", "flight_config", "format_table", "run_config", "run_loaded", "run_scenario",
    "run_variant", "summarize", "trace_from_flight", "true_errors",
]


@dataclass(slots=True)
class RunTrace:
    """The guided ticks of one run as arrays (one row per guided tick, from its records).

    ``t_s`` the tick's time since the engage (s, the loop clock); ``t_ref_s`` its reference time
    (the same under ``timing = "clock"``, τ under progress); ``state`` (n, 8) the measured state
    the tick flew from and ``ref`` (n, 8) the reference at the time it describes (ENU/FLU, the
    records' ``x`` and ``x_ref``); ``command`` (n, 4) the command sent (FLU); ``solve_ms`` the tick's
    solve wait (virtual ms); ``wind`` (n, 3) the truth's wind at the tick (ENU m/s; NaN without
    truth rows); ``progress_s`` θ/v_t and ``rate`` dθ/dt / v_t; ``summary`` the run's summary.json
    entry (the daemon's own metrics of the same records); ``flight`` what the flight left.
    """

    label: str
    t_s: NDArray[np.float64]
    t_ref_s: NDArray[np.float64]
    state: NDArray[np.float64]
    ref: NDArray[np.float64]
    command: NDArray[np.float64]
    horizon: NDArray[np.int64]
    solve_ms: NDArray[np.float64]
    fallback: NDArray[np.bool_]
    slack: NDArray[np.float64]
    lyapunov: NDArray[np.float64]
    clearance_m: NDArray[np.float64]
    wind: NDArray[np.float64]
    status: list[str]
    cert_bound: NDArray[np.float64]
    cert_scale: NDArray[np.float64]
    cert_v1: NDArray[np.float64]
    progress_s: NDArray[np.float64]
    rate: NDArray[np.float64]
    contouring_m: NDArray[np.float64]
    lag_m: NDArray[np.float64]
    timing: str
    speed: float
    summary: dict[str, Any]
    flight: FlightResult | None = None


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "run"


def _run_overrides(cfg: Config, run: RunConfig) -> Config:
    """The configuration of one ``[[scenario.runs]]`` entry (its overrides applied)."""
    ref = cfg.reference if run.speed is None else dataclasses.replace(cfg.reference, speed=run.speed)
    ctrl = cfg.controller if run.horizon is None else dataclasses.replace(cfg.controller, horizon=run.horizon)
    if run.r_rate_diag is not None:
        ctrl = dataclasses.replace(ctrl, r_rate_diag=run.r_rate_diag)
    hz = cfg.horizon
    if run.horizon is not None:
        hz = dataclasses.replace(hz, adaptive=False, n_min=min(hz.n_min, run.horizon),
                                 n_max=max(hz.n_max, run.horizon))
    return dataclasses.replace(cfg, reference=ref, controller=ctrl, horizon=hz)


def run_variant(cfg: Config, run: RunConfig, *, cache: MutableMapping[Hashable, Guidance] | None = None
                ) -> tuple[Config, Guidance]:
    """The configuration of one run (overrides applied) and its guidance law (the worker's).

    With ``cache`` a guidance law (and its built CasADi solvers) is reused for every run whose
    controller side (model, controller, horizon, reference, obstacles, the run's switches) is
    equal; only the true vehicle may differ between such runs (``Guidance.step`` keeps no state
    between calls: the warm start and N are the loop's).
    """
    c = _run_overrides(cfg, run)
    key = (c.model, c.controller, c.horizon, c.reference, c.obstacles, run.controller,
           run.stability, run.obstacle_penalty)
    g = cache.get(key) if cache is not None else None
    if g is None:
        g = Guidance(c, controller=run.controller, stability=run.stability,
                     obstacle_penalty=run.obstacle_penalty)
        if cache is not None:
            cache[key] = g
    return c, g


def flight_config(cfg: Config, duration_s: float | None = None) -> Config:
    """``cfg`` as an in-process run flies it: ``reference.duration_s`` = ``duration_s`` when
    given; ``reference.origin = "absolute"``: the simulated EKF's origin at the truth's origin and
    the ground at z = 0 (``sim.ground_z_m``; ``sim.origin_offset_m`` is where the true start
    appears, (north, east) = the start's (y, x)), so the path and obstacles are where the truth
    is; airborne start when ``truth.initial_state`` is above the ground."""
    ref = cfg.reference if duration_s is None else dataclasses.replace(cfg.reference, duration_s=duration_s)
    sim = cfg.sim
    if ref.origin == "absolute":
        x0, y0 = cfg.truth.initial_state[0:2]
        sim = dataclasses.replace(sim, origin_offset_m=(float(y0), float(x0)), ground_z_m=0.0)
    if cfg.truth.initial_state[2] > 0.05:
        sim = dataclasses.replace(sim, start_on_ground=False)
    return dataclasses.replace(cfg, reference=ref, sim=sim)


def run_config(cfg: Config, run: RunConfig, duration_s: float | None = None, *,
               cache: MutableMapping[Hashable, Guidance] | None = None,
               out_dir: str | Path | None = None, keep_truth: bool = True) -> RunTrace:
    """Fly one run of a scenario through the one loop and return its trace.

    ``duration_s``: the reference's duration instead of ``reference.duration_s``; ``cache`` see
    :func:`run_variant`; ``out_dir``: write the daemon's logs there.  ``run.controller = "lbsc"``
    flies ``controller.law = "lbsc"`` (h(x) on the loop, no solves).
    """
    c, g = run_variant(cfg, run, cache=cache)
    c = flight_config(c, duration_s)
    if run.controller == "lbsc":
        c = dataclasses.replace(c, controller=dataclasses.replace(c.controller, law="lbsc"))
    result = VirtualFlight(c, controller=g, label=run.label, out_dir=out_dir, keep_truth=keep_truth).run()
    return trace_from_flight(result, c, run.label)


def _estimate_floor(g: Sequence[TickRecord], truth: Sequence[TruthRow], cfg: Config,
                    engaged_s: float, *, measured: bool = False) -> float | None:
    """``rmse_estimate_pos_m``: the RMS distance (m) between the daemon's own position estimate at
    each guided tick (its record's ``est_pos_m``: the filter's, at the filter's own time
    ``t_est_s``; without the filter the measured position) and the truth at the instant it
    describes (after the engage, truth rows interpolated), over the second half (t_ref ≥ t_last/2,
    as ``rmse_pos_m``): the estimator-error floor of the tracking error (what a controller that
    tracked its estimate perfectly would still be off: the simulated EKF's correlated error and
    the noise the filter lets through).  ``measured``: ``rmse_telemetry_pos_m`` instead, the
    measured position each tick flew from (its record's ``x`` at ``t_x_s``: the telemetry's error,
    white noise included, which the filter averages down).  None without truth rows, under
    progress timing (the times are then τ, not times) or with ``reference.origin = "engage"``
    (the records are in the path frame, not the truth's)."""
    if not g or len(truth) < 2 or cfg.reference.timing != "clock" or cfg.reference.origin != "absolute":
        return None
    t_rows = np.array([r.t_s for r in truth])
    pos = np.array([r.state[0:3] for r in truth])
    t_last = g[-1].t_ref_s
    errs = []
    for r in g:
        t_r, p_r = (r.t_x_s, r.x[0:3]) if measured else (r.t_est_s, np.asarray(r.est_pos_m, float))
        if r.t_ref_s < 0.5 * t_last or not math.isfinite(t_r):
            continue
        t = engaged_s + t_r
        p = np.array([np.interp(t, t_rows, pos[:, i]) for i in range(3)])
        errs.append(float(np.sum((p_r - p) ** 2)))
    return float(math.sqrt(sum(errs) / len(errs))) if errs else None


def true_errors(t_s: ArrayLike, ref_m: ArrayLike, t_rows_s: ArrayLike,
                pos_m: ArrayLike) -> NDArray[np.float64]:
    """True position minus reference (n, 3) m: the truth (``pos_m`` (k, 3) at ``t_rows_s`` (k,),
    linearly interpolated) at each instant ``t_s`` (n,) against the reference ``ref_m`` (n, 3) logged
    for that instant, all on one clock and in one frame.  The one definition of the "true" tracking
    error: the sweeps' (:func:`_true_rmse`, instants = engage + ``t_x_s``) and the real-time
    benchmarks' (``benchmarks/identify_done_when.py`` ``true_track``, instants = the logged state's
    instant with the daemon -> simulator clock offset fitted) both call it."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    tr = np.asarray(t_rows_s, dtype=float).reshape(-1)
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    p = np.column_stack([np.interp(t, tr, pos[:, i]) for i in range(3)])
    return np.asarray(p - np.asarray(ref_m, dtype=float).reshape(-1, 3), dtype=float)


def _true_rmse(g: Sequence[TickRecord], truth: Sequence[TruthRow], cfg: Config) -> float | None:
    """``rmse_true_pos_m``: the RMS distance (m) between the reference each guided tick logged (its
    record's ``x_ref``: the reference at ``t_x_s``, the instant its measured state describes) and
    the true position at that same instant (the truth rows interpolated at ``t_x_s`` after the
    engage, as :func:`_estimate_floor`), over the second half (t_ref ≥ t_last/2, as
    ``rmse_pos_m``, which measures the recorded, measured position instead).  Under
    ``reference.timing = "progress"`` (``t_x_s`` is then τ, not a time) the truth is read at the
    tick (``t_wall_s``), later than ``x_ref``'s instant by the telemetry's age.  None without truth
    rows or with ``reference.origin = "engage"`` (the records are in the path frame, not the
    truth's)."""
    if not g or len(truth) < 2 or cfg.reference.origin != "absolute":
        return None
    t_rows = np.array([r.t_s for r in truth])
    pos = np.array([r.state[0:3] for r in truth])
    t_last = g[-1].t_ref_s
    clock = cfg.reference.timing == "clock"
    engaged = g[0].t_wall_s - g[0].t_ref_s
    sel = [r for r in g if r.t_ref_s >= 0.5 * t_last]
    if not sel:
        return None
    t = [engaged + r.t_x_s if clock and math.isfinite(r.t_x_s) else r.t_wall_s for r in sel]
    e = true_errors(t, [r.x_ref[0:3] for r in sel], t_rows, pos)
    return float(math.sqrt(float(np.mean(np.sum(e**2, axis=1)))))


def trace_from_flight(result: FlightResult, cfg: Config, label: str) -> RunTrace:
    """The guided ticks of a flight as a :class:`RunTrace` (its summary the flight's own)."""
    g: list[TickRecord] = [r for r in result.records if r.action == "guide"]

    def arr(vals: Sequence[Any], width: int | None = None) -> NDArray[np.float64]:
        a = np.asarray(vals, dtype=float)
        return a.reshape(-1, width) if width else a.reshape(-1)

    speed = cfg.reference.speed
    # the engage on the loop clock: under the clock the first guided tick's t_ref_s is its time
    # since the engage; under progress τ starts at rest there (τ ≈ 0)
    engaged = g[0].t_wall_s - g[0].t_ref_s if g else 0.0
    wind = np.full((len(g), 3), math.nan)
    if result.truth:
        rows: list[TruthRow] = result.truth
        dt = rows[0].t_s if rows[0].t_s > 0 else 1.0
        for k, r in enumerate(g):
            i = min(max(round(r.t_wall_s / dt) - 1, 0), len(rows) - 1)
            wind[k] = rows[i].wind_enu_m_s
    theta = arr([r.theta for r in g])
    v_theta = arr([r.v_theta for r in g])
    run = dict(result.run)
    lyap, bound = arr([r.lyapunov for r in g]), arr([r.cert_bound for r in g])
    run.update(certificate_summary(arr([r.t_ref_s for r in g]), lyap, bound, arr([r.cert_v1 for r in g]),
                                   arr([r.cert_scale for r in g])))
    run["rmse_estimate_pos_m"] = _estimate_floor(g, result.truth, cfg, engaged)
    run["rmse_telemetry_pos_m"] = _estimate_floor(g, result.truth, cfg, engaged, measured=True)
    run["rmse_true_pos_m"] = _true_rmse(g, result.truth, cfg)
    run["controller"] = cfg.controller.law
    run["timing"] = cfg.reference.timing
    run["exit_reason"] = result.exit_reason
    return RunTrace(
        label=label, t_s=arr([r.t_wall_s - engaged for r in g]), t_ref_s=arr([r.t_ref_s for r in g]),
        state=arr([r.x for r in g], 8),
        ref=arr([r.x_ref for r in g], 8), command=arr([r.u for r in g], 4),
        horizon=np.asarray([r.horizon for r in g], dtype=np.int64),
        solve_ms=arr([r.solve_wait_ms for r in g]), fallback=np.asarray([r.fallback for r in g], dtype=bool),
        slack=arr([r.slack if math.isfinite(r.slack) else 0.0 for r in g]),
        lyapunov=arr([r.lyapunov for r in g]),
        clearance_m=arr([math.nan if r.clearance_m is None else r.clearance_m for r in g]), wind=wind,
        status=[r.status for r in g], cert_bound=arr([r.cert_bound for r in g]),
        cert_scale=arr([r.cert_scale for r in g]), cert_v1=arr([r.cert_v1 for r in g]),
        progress_s=theta / speed, rate=v_theta / speed,
        contouring_m=arr([r.contouring_m for r in g]), lag_m=arr([r.lag_m for r in g]),
        timing=cfg.reference.timing, speed=speed, summary=run, flight=result)


def summarize(tr: RunTrace) -> dict[str, Any]:
    """The summary.json entry of one run: the daemon's own summary of its guided ticks
    (:func:`mavguide.app.recorder.summarize`: :data:`SUMMARY_KEYS` plus extras) with
    ``controller``, ``timing`` and ``exit_reason``.  ``fallback_steps`` counts NMPC ticks that flew
    h(x); a pure LBSC run reports 0."""
    out = dict(tr.summary)
    # the recorder's definition (mavguide.control.metrics.summarize) over the trace's arrays, which
    # are the guided records' own: the same numbers, and an edited trace is summarised as edited
    out.update(summarize_arrays(tr.t_ref_s, tr.state, tr.ref, tr.command, fallback=tr.fallback,
                                slack=tr.slack, clearance_m=tr.clearance_m, solve_ms=tr.solve_ms,
                                horizon=tr.horizon,
                                label=tr.label))
    if out.get("controller") == "lbsc":
        out["fallback_steps"] = 0
    return out


def write_trace(traces: Sequence[RunTrace], path: Path) -> None:
    """trace.csv: one row per guided tick and run."""
    names = ["x", "y", "z", "psi", "u", "v", "w", "r"]
    header = (["label", "t_s"] + [f"{n}" for n in names] + [f"{n}_ref" for n in names]
              + ["u_x", "u_y", "u_z", "u_psi", "horizon", "solve_ms", "fallback", "slack",
                 "lyapunov", "clearance_m", "wind_x", "wind_y", "wind_z", "status",
                 "cert_bound", "cert_scale"])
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
                       f"{tr.lyapunov[i]:.6g}", f"{tr.clearance_m[i]:.4g}"]
                    + [f"{v:.4g}" for v in tr.wind[i]] + [tr.status[i]]
                    + [f"{tr.cert_bound[i]:.6g}", f"{tr.cert_scale[i]:.4g}"]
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
        traces.append(run_config(cfg, run, duration_s, out_dir=out / _slug(run.label)))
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
