"""Solve-time benchmark of the guidance step on the circle scenario (issue 2, "Benchmark").

A closed loop of ``--steps`` guided control ticks (default 600, δ = 0.1 s: 60 s of flight) on
``configs/circle.toml`` (without gusts or noise) through the one loop
(:class:`mavguide_sim.flight.VirtualFlight`: the daemon's loop against the simulator on a virtual
clock) with a fixed horizon N; the controller is the worker's
(:class:`mavguide.control.guidance.Guidance` with the solver of the key, or do-mpc behind the same
contract); every solve takes the same fixed virtual time (``virtual.solve_time = "fixed"``), so
the solvers' tracking is compared on one timing, and its wall time is what the table reports.
The time of the FULL worker job (``run_job``: ``g.step(x, t, plan, horizon=N, ...)``, Python
overhead, warm start, diagnostics included) is taken with :func:`time.perf_counter`; the first
ticks of each flight are a warm-up, excluded.

Solvers (``--solvers``):

- ``rti``    the default: one Gauss–Newton SQP iteration per tick with hpipm;
- ``sqp``    the same SQP iterated (``controller.max_iter``);
- ``ipopt``  the exact-Hessian interior-point reference;
- ``do-mpc`` do-mpc on the same problem (same cost with wrapped yaw error, same input box,
  same forward-Euler model, x_r(t) as time-varying parameters, N steps, δ) but without the
  first-stage contraction constraint (7e), which do-mpc cannot express directly; it is
  reported as "do-mpc (no (7e))" and compared like-for-like with ``rti-no7e`` (our rti with
  ``stability="off"``), which is added automatically when do-mpc runs.

Printed per (solver, N): p50 / p95 / p99 / max step time (ms), the position RMSE over the
second half (m, to show the tracking is the same), fallback/failed steps, mean iterations,
and the ratios p50/p50(rti), p99/p99(rti); then the target line for rti at N = 20 and the
machine facts.  ``--json FILE`` writes every number::

    mavguide bench            # full run (~80 s on 2 cores)
    mavguide bench --quick    # smoke run: 100 steps, N = 7 and 20

``main(argv)`` is the entry point for ``mavguide bench``.  This is a benchmark, not a test:
nothing here asserts a timing.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import gc
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

import mavguide.configs
from mavguide import config as cfgmod
from mavguide.config import Config, StabilityMode
from mavguide.control.guidance import Diagnostics, Guidance, StepResult
from mavguide.control.model import NU, NX, dynamics
from mavguide.control.reference import Reference, build_reference
from mavguide.link.loop import Controller
from mavguide_sim.flight import VirtualFlight
from mavguide_sim.scenarios import flight_config

__all__ = ["RunResult", "main", "run_benchmark"]

CIRCLE = Path(mavguide.configs.__file__).resolve().parent / "circle.toml"
SOLVERS = ("rti", "fastrti", "rti-paper", "fastrti-paper", "sqp", "ipopt", "do-mpc", "rti-no7e",
           "fastrti-no7e")
DEFAULT_SOLVERS = ("rti", "fastrti", "rti-paper", "fastrti-paper", "sqp", "ipopt", "do-mpc")
LABELS = {
    "rti": "rti",
    "fastrti": "fastrti",
    "rti-paper": "rti (paper (7e))",
    "fastrti-paper": "fastrti (paper (7e))",
    "fastrti-no7e": "fastrti (no (7e))",
    "sqp": "sqp",
    "ipopt": "ipopt",
    "do-mpc": "do-mpc (no (7e))",
    "rti-no7e": "rti (no (7e))",
}
SLOW = ("ipopt", "do-mpc")  # run --slow-steps steps
BIG_N = 50  # above this N only the rti/fastrti keys run (sqp, ipopt, do-mpc take seconds per step)
TARGET_BIG_N = 100
TARGET_BIG_P99_MS = 3.0
WARMUP_STEPS = 10
TARGET_N = 20
TARGET_P50_MS = 1.0
TARGET_P99_MS = 3.0
TARGET_CORES = 2
NO_7E_NOTE = (
    "do-mpc cannot express the first-stage contraction constraint (7e) directly: its nonlinear "
    "constraints (set_nl_cons) hold at every stage, (7e) only on û₀ (a 0/1 stage mask as a "
    "time-varying parameter and a per-stage slack would be needed). do-mpc therefore solves (8) "
    "without (7e), reported as \"do-mpc (no (7e))\"; the like-for-like ratio is against "
    "\"rti (no (7e))\" (our rti with stability=\"off\")."
)


# --------------------------------------------------------------------------- controllers


@dataclass(slots=True)
class BenchController:
    """One controller of the benchmark: the worker's controller (the loop's
    :class:`~mavguide.link.loop.Controller` contract), its label, its build time (s) and the
    configuration it flies (its solver, its fixed N)."""

    key: str
    label: str
    controller: Controller
    cfg: Config
    build_s: float


def guidance_controller(cfg: Config, solver: str, horizon: int, *, stability: StabilityMode | None,
                        key: str) -> BenchController:
    """mavguide's ``Guidance`` with ``solver`` at the fixed horizon ``horizon``, its solver built
    (and cached) outside the timing."""
    c = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, solver=solver,  # type: ignore[arg-type]
                                                                horizon=horizon),
                            horizon=dataclasses.replace(cfg.horizon, adaptive=False,
                                                        n_min=min(cfg.horizon.n_min, horizon),
                                                        n_max=max(cfg.horizon.n_max, horizon)))
    t0 = time.perf_counter()
    g = Guidance(c, stability=stability)
    assert g.nmpc is not None
    g.nmpc.built(horizon)
    return BenchController(key, LABELS[key], g, c, time.perf_counter() - t0)


def import_do_mpc() -> Any | None:
    """``do_mpc`` if it imports (its optional-feature warnings silenced), else None."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            import do_mpc
        except Exception:  # any import failure means "not available" for a benchmark
            return None
    return do_mpc


class DoMpcController:
    """do-mpc on the problem (8) without (7e): same cost, box, Euler model, reference, N, δ.

    Cost Σ_{k=0}^{N−1} (‖x_k − x_r,k‖²_Q + ‖u_k‖²_R)·δ + ‖x_N − x_r,N‖²_Q·δ (yaw error wrapped with
    atan2(sin, cos)); x_r(t_k + kδ) from :meth:`Reference.at` as time-varying parameters; the
    discrete model x⁺ = x + δ f(x, u) with :func:`mavguide.control.model.dynamics`.  IPOPT with the
    options of our ``ipopt`` path (tol 1e-8, ``controller.max_iter``, wall-time cap 0.8·δ).
    """

    def __init__(self, cfg: Config, horizon: int, reference: Reference, do_mpc: Any) -> None:
        t0 = time.perf_counter()
        c = cfg.controller
        dt = c.dt_s
        self.label = LABELS["do-mpc"]
        self.horizon = horizon
        self.reference = reference
        self._t_now = 0.0
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable(var_type="_x", var_name="x", shape=(NX, 1))
        u = model.set_variable(var_type="_u", var_name="u", shape=(NU, 1))
        model.set_variable(var_type="_tvp", var_name="xr", shape=(NX, 1))
        model.set_rhs("x", x + dt * dynamics(x, u, cfg.model, ca))
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = horizon
        mpc.settings.t_step = dt
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {
            "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
            "ipopt.tol": 1e-8, "ipopt.max_iter": c.max_iter,  # = our ipopt path's tol
            "ipopt.max_wall_time": c.time_limit_s or 0.8 * dt,
        }
        xs, xrs, us = model.x["x"], model.tvp["xr"], model.u["u"]
        err = xs - xrs
        err = ca.vertcat(err[0:3], ca.atan2(ca.sin(err[3]), ca.cos(err[3])), err[4:8])
        q = ca.DM(np.asarray(c.q_diag, float))
        r = ca.DM(np.asarray(c.r_diag, float))
        state_cost = dt * ca.sum1(q * err**2)
        mpc.set_objective(lterm=state_cost + dt * ca.sum1(r * us**2), mterm=state_cost)
        mpc.set_rterm(u=0.0)  # no input-rate weight (our r_rate_diag is 0 on the circle)
        mpc.bounds["lower", "_u", "u"] = -c.u_max * np.ones(NU)
        mpc.bounds["upper", "_u", "u"] = c.u_max * np.ones(NU)
        tvp = mpc.get_tvp_template()

        def tvp_fun(_t_do_mpc: Any) -> Any:
            # the reference time is the loop's t (do-mpc's own clock would agree: t0 + k·t_step)
            for k in range(horizon + 1):
                tvp["_tvp", k, "xr"] = reference.at(self._t_now + k * dt)[0]
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        with warnings.catch_warnings():
            # do-mpc's own bound check calls numpy on casadi values (a casadi FutureWarning)
            warnings.simplefilter("ignore", FutureWarning)
            mpc.setup()
        self.mpc = mpc
        self._fresh = True  # reset on the first step of a flight
        self.build_s = time.perf_counter() - t0

    def reset(self, x0: NDArray[np.float64]) -> None:
        """Clear do-mpc's history and warm start: guess x = x0, u = 0 over the horizon."""
        self.mpc.reset_history()
        self.mpc.x0 = x0.reshape(NX, 1)
        self.mpc.u0 = np.zeros((NU, 1))
        self.mpc.set_initial_guess()
        self._fresh = False

    def step(self, x: Any, t_s: float, previous: Any = None, *, horizon: int | None = None,
             u_prev: Any = None, params: Any = None) -> StepResult:
        """``mpc.make_step(x)`` as the worker's job (the loop's contract; do-mpc keeps its own
        warm start: ``previous``, ``u_prev`` and ``params`` are not used); a failed solve is the
        loop's fallback (h(x))."""
        xm = np.asarray(x, float).reshape(NX)
        if self._fresh:
            self.reset(xm)
        self._t_now = t_s
        u = self.mpc.make_step(xm.reshape(NX, 1))
        stats = self.mpc.solver_stats
        status = str(stats.get("return_status", ""))
        ok = bool(stats.get("success")) or status in (
            "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
        u = np.asarray(u, float).reshape(NU)
        if not np.all(np.isfinite(u)):
            u, ok = np.zeros(NU), False
        nan = math.nan
        return StepResult(u, None, Diagnostics(
            t_s=t_s, status=status, fallback=not ok, horizon=self.horizon,
            iterations=int(stats.get("iter_count", 0)), t_p_s=nan, slack=nan, lyapunov=nan,
            lyapunov_rate=nan, contraction=nan, clearance_m=None, reason="" if ok else f"do-mpc {status}"))

    def fallback(self, x: Any, t_s: float, *, status: str = "lbsc", reason: str = "", horizon: int = 0,
                 params: Any = None) -> StepResult:
        """Not used: the loop flies its own h(x)."""
        raise NotImplementedError


# --------------------------------------------------------------------------- the loop


@dataclass(slots=True)
class RunResult:
    """Timing and tracking of one (solver, N) closed-loop run."""

    key: str
    label: str
    horizon: int
    steps: int
    warmup_steps: int
    build_s: float
    step_ms: NDArray[np.float64]
    rmse_pos_m: float
    failed_steps: int
    mean_iterations: float
    notes: list[str] = field(default_factory=list)
    repeat: int = 0

    def percentiles(self) -> dict[str, float]:
        """p50, p95, p99, max and mean of the step time (ms)."""
        p50, p95, p99 = np.percentile(self.step_ms, [50, 95, 99])
        return {"p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99),
                "max_ms": float(np.max(self.step_ms)), "mean_ms": float(np.mean(self.step_ms))}


def bench_config(cfg: Config, steps: int) -> Config:
    """The benchmark's flight: ``cfg`` without gusts or noise (the benchmark times the controller),
    ``steps`` guided ticks (the reference's duration), every solve the same fixed virtual time (the
    solvers fly one timing; their wall times are measured beside it)."""
    truth = dataclasses.replace(cfg.truth, gusts=(), noise=cfgmod.NoiseSpec())
    ref = dataclasses.replace(cfg.reference, duration_s=steps * cfg.controller.dt_s)
    virtual = dataclasses.replace(cfg.virtual, solve_time="fixed")
    return flight_config(dataclasses.replace(cfg, truth=truth, reference=ref, virtual=virtual))


def closed_loop(ctrl: BenchController, steps: int,
                warmup_steps: int = WARMUP_STEPS) -> tuple[NDArray[np.float64], float, int, float]:
    """Fly ``warmup_steps + steps`` guided ticks through the one loop; the first ``warmup_steps``
    solves are not timed results.

    Returns (the timed solves' wall times in ms, position RMSE over the second half in m, guided
    ticks that flew h(x), mean iterations of the timed solves).
    """
    c = bench_config(ctrl.cfg, steps + warmup_steps)
    if isinstance(ctrl.controller, DoMpcController):
        ctrl.controller._fresh = True
    gc.collect()
    flight = VirtualFlight(c, controller=ctrl.controller, label=ctrl.label, keep_truth=False,
                           keep_solves=True)
    res = flight.run()
    log = flight.solve_log[warmup_steps:]
    ms = np.array([w * 1e3 for w, _ in log]) if log else np.array([math.nan])
    iters = float(np.mean([i for _, i in log])) if log else math.nan
    return ms, float(res.run["rmse_pos_m"] or math.nan), int(res.run["fallback_steps"] or 0), iters


def make_controller(key: str, cfg: Config, horizon: int, reference: Reference,
                    do_mpc: Any) -> BenchController:
    """The controller of a solver key (see :data:`SOLVERS`)."""
    if key == "do-mpc":
        c = dataclasses.replace(cfg, horizon=dataclasses.replace(cfg.horizon, adaptive=False),
                                controller=dataclasses.replace(cfg.controller, horizon=horizon))
        d = DoMpcController(c, horizon, reference, do_mpc)
        return BenchController(key, d.label, d, c, d.build_s)
    if key in ("rti-no7e", "fastrti-no7e"):
        return guidance_controller(cfg, key.removesuffix("-no7e"), horizon, stability="off", key=key)
    if key in ("rti-paper", "fastrti-paper"):
        return guidance_controller(cfg, key.removesuffix("-paper"), horizon, stability="paper", key=key)
    return guidance_controller(cfg, key, horizon, stability=None, key=key)


def run_benchmark(cfg: Config, solvers: Sequence[str], horizons: Sequence[int], steps: int, *,
                  slow_steps: int, run_cap_s: float, repeats: int = 1, acados: AcadosAnchor | None = None,
                  log: Any = print) -> tuple[list[RunResult], list[dict[str, Any]], list[str]]:
    """Every (solver, N) run, ``repeats`` times, interleaved: each repeat runs every N, at each N
    every solver and then (when given) the acados anchor, so slow drifts of the machine's load hit
    all of them alike.  Every controller is built once, before any timing.

    Returns our runs (one per solver, N and repeat), the anchor's rows and the notes.
    """
    notes: list[str] = []
    do_mpc = None
    if "do-mpc" in solvers:
        do_mpc = import_do_mpc()
        if do_mpc is None:
            notes.append("do-mpc does not import: its rows are skipped (pip install 'mavguide[bench]').")
            log("note: " + notes[-1])
            solvers = [s for s in solvers if s != "do-mpc"]
        else:
            notes.append(NO_7E_NOTE)
    reference = build_reference(cfg.reference)
    plan: list[tuple[int, str, BenchController, int, list[str]]] = []
    big = any(n > BIG_N for n in horizons)
    skipped = sorted({k for k in solvers if k in (*SLOW, "sqp")} if big else set())
    if skipped:
        notes.append(f"N > {BIG_N}: only the rti/fastrti rows ({', '.join(skipped)} skipped there)")
        log("note: " + notes[-1])
    for n in horizons:
        for key in solvers:
            if n > BIG_N and key in skipped:
                continue
            ctrl = make_controller(key, cfg, n, reference, do_mpc)
            n_steps = steps if key not in SLOW else min(steps, slow_steps)
            run_notes = []
            if n_steps < steps:
                run_notes.append(f"{ctrl.label} N = {n}: {n_steps} steps instead of {steps} (--slow-steps)")
            # a rough guard on the total time: estimate from a few untimed steps
            probe = _probe_ms(ctrl)
            if probe * 1e-3 * n_steps > run_cap_s:
                capped = max(100, int(run_cap_s / (probe * 1e-3)))
                if capped < n_steps:
                    run_notes.append(f"{ctrl.label} N = {n}: {capped} steps instead of {n_steps} "
                                     f"(~{probe:.1f} ms/step, --run-cap-s {run_cap_s:g})")
                    n_steps = capped
            for m in run_notes:
                log("note: " + m)
            notes.extend(run_notes)
            plan.append((n, key, ctrl, n_steps, run_notes))
    results: list[RunResult] = []
    anchor_rows: list[dict[str, Any]] = []
    for rep in range(repeats):
        for n in horizons:
            for n_, key, ctrl, n_steps, run_notes in plan:
                if n_ != n:
                    continue
                ms, rmse, failed, iters = closed_loop(ctrl, n_steps)
                res = RunResult(key=key, label=ctrl.label, horizon=n, steps=n_steps,
                                warmup_steps=WARMUP_STEPS, build_s=ctrl.build_s, step_ms=ms,
                                rmse_pos_m=rmse, failed_steps=failed,
                                mean_iterations=iters, notes=run_notes, repeat=rep)
                pc = res.percentiles()
                log(f"  done {res.label:<20} N = {n:>3}: p50 {pc['p50_ms']:.3f} ms, "
                    f"p99 {pc['p99_ms']:.3f} ms "
                    f"({n_steps} steps, repeat {rep + 1}/{repeats})")
                results.append(res)
            if acados is not None and n <= BIG_N:
                rows, err = acados.run(n, steps)
                if err:
                    notes.append(f"acados anchor at N = {n}: {err}")
                    log("note: " + notes[-1])
                for row in rows:
                    row["repeat"] = rep
                    log(f"  done {row['label']:<20} N = {n:>3}: p50 {row['p50_ms']:.3f} ms, "
                        f"p99 {row['p99_ms']:.3f} ms (repeat {rep + 1}/{repeats})")
                anchor_rows.extend(rows)
    return results, anchor_rows, notes


class AcadosAnchor:
    """The acados anchor of ``../shared/bench/acados`` (its README): acados SQP_RTI + HPIPM on the
    same circle problem in its own scratch venv, run as a subprocess per N so its runs interleave
    with ours.  Only run when it has been set up (its scratch venv exists) or when asked."""

    QPS = "pcond,fcond"
    VARIANTS = "7e,7e0"

    def __init__(self, script: Path) -> None:
        self.script = script

    @staticmethod
    def scratch() -> Path:
        """The anchor's scratch folder (``$ANCHOR_SCRATCH``, else <temp dir>/acados-anchor)."""
        env = os.environ.get("ANCHOR_SCRATCH")
        return Path(env) if env else Path(tempfile.gettempdir()) / "acados-anchor"

    @classmethod
    def ready(cls) -> bool:
        """Whether run.sh has set the scratch venv up."""
        return (cls.scratch() / "venv" / ".anchor-ready").exists()

    @staticmethod
    def find(explicit: Path | None) -> Path | None:
        """run.sh: ``explicit``, ``$MAVGUIDE_ACADOS_ANCHOR``, or ``shared/bench/acados/run.sh`` next to
        (or one above) the project's folder."""
        env = os.environ.get("MAVGUIDE_ACADOS_ANCHOR")
        root = Path(__file__).resolve().parents[2]
        for cand in (explicit, Path(env) if env else None, root.parent / "shared/bench/acados/run.sh",
                     root.parent.parent / "shared/bench/acados/run.sh"):
            if cand is not None and cand.is_file():
                return cand
        return None

    def run(self, n: int, steps: int) -> tuple[list[dict[str, Any]], str]:
        """The anchor's rows at horizon ``n`` (one per QP and variant), or ([], why not)."""
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "acados.json"
            cmd = ["bash", str(self.script), "--horizons", str(n), "--steps", str(steps), "--qp", self.QPS,
                   "--variants", self.VARIANTS, "--json", str(out)]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, check=False)
            except (OSError, subprocess.SubprocessError) as exc:
                return [], f"could not run {self.script}: {exc}"
            if proc.returncode != 0 or not out.exists():
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
                return [], f"{self.script} failed (exit {proc.returncode}): {tail[0]}"
            data = json.loads(out.read_text())
        rows = []
        for r in data.get("rows", []):
            if "error" in r:
                continue
            st = r["step_ms"]
            rows.append({"solver": f"acados-{r['qp']}-{r['variant']}",
                         "label": f"acados {r['qp']} ({r['variant']})", "horizon": int(r["N"]),
                         "steps": steps, "p50_ms": float(st["p50"]), "p95_ms": float(st["p95"]),
                         "p99_ms": float(st["p99"]), "max_ms": float(st["max"]),
                         "rmse_pos_m": float(r["rmse_pos_m"]), "failed_steps": int(r["failed"]),
                         "mean_iterations": float(r["mean_qp_iter"]), "build_s": float(r["build_s"]),
                         "load_1min": data.get("facts", {}).get("loadavg_1min")})
        return rows, ""


def _probe_ms(ctrl: BenchController, k: int = 3) -> float:
    """Median wall time (ms) of the first ``k`` solves of a short flight (also a first warm-up)."""
    flight = VirtualFlight(bench_config(ctrl.cfg, k), controller=ctrl.controller, keep_truth=False,
                           keep_solves=True)
    if isinstance(ctrl.controller, DoMpcController):
        ctrl.controller._fresh = True
    flight.run()
    return float(np.median([w * 1e3 for w, _ in flight.solve_log])) if flight.solve_log else math.nan


# --------------------------------------------------------------------------- report


def machine_facts() -> dict[str, Any]:
    """CPU model, cores, versions, load average."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    do_mpc = import_do_mpc()
    return {
        "cpu_model": cpu,
        "cores_logical": os.cpu_count(),
        "cores_usable": usable,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "casadi": getattr(ca, "__version__", None),
        "numpy": np.__version__,
        "do_mpc": getattr(do_mpc, "__version__", None) if do_mpc else None,
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def _ratio(a: float, b: float | None) -> float | None:
    return a / b if b else None


def _fmt_ratio(r: float | None) -> str:
    return f"{r:>8.2f}" if r is not None and math.isfinite(r) else f"{'-':>8}"


def _median_runs(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """One entry per (solver, N): every percentile the median over the repeats (the order of
    first appearance is kept)."""
    groups: dict[tuple[str, int], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.key, r.horizon), []).append(r)
    out = []
    for (key, n), rs in groups.items():
        pcs = [r.percentiles() for r in rs]
        med = {k: float(np.median([pc[k] for pc in pcs])) for k in pcs[0]}
        first = rs[0]
        out.append({"solver": key, "label": first.label, "horizon": n, "steps": first.steps,
                    "warmup_steps": first.warmup_steps, "build_s": first.build_s, "repeats": len(rs), **med,
                    "rmse_pos_m": first.rmse_pos_m, "failed_steps": max(r.failed_steps for r in rs),
                    "mean_iterations": float(np.mean([r.mean_iterations for r in rs])), "notes": first.notes,
                    "per_repeat": [{"p50_ms": pc["p50_ms"], "p99_ms": pc["p99_ms"]} for pc in pcs]})
    return out


def _median_anchor(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["solver"], r["horizon"]), []).append(r)
    out = []
    for rs in groups.values():
        e = dict(rs[0])
        for k in ("p50_ms", "p95_ms", "p99_ms", "max_ms"):
            e[k] = float(np.median([r[k] for r in rs]))
        e["repeats"] = len(rs)
        e["failed_steps"] = max(r["failed_steps"] for r in rs)
        e["per_repeat"] = [{"p50_ms": r["p50_ms"], "p99_ms": r["p99_ms"]} for r in rs]
        e.pop("repeat", None)
        out.append(e)
    return out


def report(results: Sequence[RunResult], facts: dict[str, Any], notes: Sequence[str],
           settings: dict[str, Any], anchor_rows: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """All numbers as a JSON-ready dict (runs as medians over the repeats, ratios to rti and to the
    acados anchor, RMSE against ipopt, like-for-like, targets, machine)."""
    runs = _median_runs(results)
    anchor = _median_anchor(anchor_rows)
    by = {(r["solver"], r["horizon"]): r for r in runs}
    for r in runs:
        base = by.get(("rti", r["horizon"]))
        ip = by.get(("ipopt", r["horizon"]))
        r["p50_over_rti"] = _ratio(r["p50_ms"], base["p50_ms"] if base else None)
        r["p99_over_rti"] = _ratio(r["p99_ms"], base["p99_ms"] if base else None)
        # the RMSE is over the second half of the run: comparable only for runs of equal length
        same = ip is not None and ip["steps"] == r["steps"]
        r["rmse_over_ipopt"] = _ratio(r["rmse_pos_m"], ip["rmse_pos_m"] if same and ip else None)
    like = []
    for r in runs:
        if r["solver"] != "do-mpc":
            continue
        b = by.get(("rti-no7e", r["horizon"]))
        if b is not None:
            like.append({"horizon": r["horizon"], "p50_over_rti_no7e": r["p50_ms"] / b["p50_ms"],
                         "p99_over_rti_no7e": r["p99_ms"] / b["p99_ms"]})
    versus = []
    for n in sorted({a["horizon"] for a in anchor}):
        rows = [a for a in anchor if a["horizon"] == n]
        best50 = min(rows, key=lambda a: a["p50_ms"])
        best99 = min(rows, key=lambda a: a["p99_ms"])
        for key in ("fastrti-paper", "fastrti", "rti-paper", "rti"):
            ours = by.get((key, n))
            if ours is None:
                continue
            ok = bool(ours["p50_ms"] <= best50["p50_ms"] and ours["p99_ms"] <= best99["p99_ms"])
            versus.append({"horizon": n, "solver": key, "label": ours["label"], "p50_ms": ours["p50_ms"],
                           "p99_ms": ours["p99_ms"], "acados_best_p50_ms": best50["p50_ms"],
                           "acados_best_p50": best50["label"], "acados_best_p99_ms": best99["p99_ms"],
                           "acados_best_p99": best99["label"],
                           "p50_over_acados": ours["p50_ms"] / best50["p50_ms"],
                           "p99_over_acados": ours["p99_ms"] / best99["p99_ms"], "at_or_below": ok})
    tgt = by.get(("rti", TARGET_N))
    target: dict[str, Any] = {"horizon": TARGET_N, "p50_max_ms": TARGET_P50_MS, "p99_max_ms": TARGET_P99_MS,
                              "cores": TARGET_CORES, "measured": tgt is not None}
    if tgt is not None:
        p50_ok = bool(tgt["p50_ms"] <= TARGET_P50_MS)
        p99_ok = bool(tgt["p99_ms"] <= TARGET_P99_MS)
        target.update(p50_ms=tgt["p50_ms"], p99_ms=tgt["p99_ms"], met=p50_ok and p99_ok,
                      p50_met=p50_ok, p99_met=p99_ok)
    big = {k: by[(k, TARGET_BIG_N)]["p99_ms"] for k in ("fastrti", "fastrti-paper")
           if (k, TARGET_BIG_N) in by}
    target_big = {"horizon": TARGET_BIG_N, "p99_max_ms": TARGET_BIG_P99_MS, "p99_ms": big,
                  "met": {k: bool(v <= TARGET_BIG_P99_MS) for k, v in big.items()}}
    return {"benchmark": "solve_time", "scenario": CIRCLE.name, "settings": settings,
            "machine": facts, "runs": runs, "acados": anchor, "versus_acados": versus,
            "like_for_like_no_7e": like, "target": target, "target_big_n": target_big, "notes": list(notes)}


def format_report(summary: dict[str, Any]) -> str:
    """The printed table, ratios to rti and to acados, like-for-like ratios, targets, machine."""
    s = summary["settings"]
    rows = summary["runs"] + summary.get("acados", [])
    lw = max([17] + [len(r["label"]) for r in rows])
    head = (f"{'solver':<{lw}} {'N':>3} {'steps':>5} {'p50_ms':>8} {'p95_ms':>8} {'p99_ms':>8} {'max_ms':>8} "
            f"{'rmse_pos_m':>10} {'rmse/ip':>7} {'fail':>4} {'iters':>5} {'p50/rti':>8} {'p99/rti':>8}")
    lines = [
        f"solve-time benchmark: circle scenario ({summary['scenario']}), closed loop, δ = {s['dt_s']:g} s, "
        f"{s['steps']} steps per run after {s['warmup_steps']} warm-up steps (excluded); "
        f"{s.get('repeats', 1)} interleaved repeat(s), every percentile the median over them;",
        "time = full guidance step g.step(x, t, plan, horizon=N) with time.perf_counter "
        "(do-mpc: mpc.make_step(x); acados: the anchor's whole step); rmse_pos_m over the second half, "
        "rmse/ip = over ipopt's at that N (runs of equal length only); "
        "fail = fallback to h(x) (do-mpc: unsuccessful solve)",
        "rti/fastrti use the config's stability mode (controller.stability); '(paper (7e))' the paper's "
        "(7e), which is what the acados anchor solves (7e: its row at every stage, 7e0: stage 0 only)",
        "",
        head,
        "-" * len(head),
    ]
    for r in sorted(rows, key=lambda r: (r["horizon"], 0 if r in summary["runs"] else 1)):
        lines.append(
            f"{r['label']:<{lw}} {r['horizon']:>3} {r['steps']:>5} {r['p50_ms']:>8.3f} {r['p95_ms']:>8.3f} "
            f"{r['p99_ms']:>8.3f} {r['max_ms']:>8.3f} {r['rmse_pos_m']:>10.4f} "
            f"{_fmt_ratio(r.get('rmse_over_ipopt'))[1:]} {r['failed_steps']:>4} "
            f"{r['mean_iterations']:>5.1f} {_fmt_ratio(r.get('p50_over_rti'))} "
            f"{_fmt_ratio(r.get('p99_over_rti'))}")
    if summary.get("versus_acados"):
        lines += ["", "against acados (its best configuration per percentile at that N; "
                  "ratio = ours / acados):"]
        for v in summary["versus_acados"]:
            verdict = "at or below" if v["at_or_below"] else "ABOVE"
            lines.append(
                f"  N = {v['horizon']:>2} {v['label']:<22} p50 {v['p50_ms']:.3f} / "
                f"{v['acados_best_p50_ms']:.3f} ms "
                f"= {v['p50_over_acados']:.2f}x ({v['acados_best_p50']}), p99 {v['p99_ms']:.3f} / "
                f"{v['acados_best_p99_ms']:.3f} ms = {v['p99_over_acados']:.2f}x ({v['acados_best_p99']}): "
                f"{verdict}")
    if summary["like_for_like_no_7e"]:
        lines += ["", "like-for-like (both without (7e)): do-mpc (no (7e)) / rti (no (7e))"]
        for e in summary["like_for_like_no_7e"]:
            lines.append(f"  N = {e['horizon']:>2}: p50 ratio {e['p50_over_rti_no7e']:.2f}, "
                         f"p99 ratio {e['p99_over_rti_no7e']:.2f}")
    t = summary["target"]
    m = summary["machine"]
    head_t = (f"target for rti at N = {t['horizon']}: p50 ≤ {t['p50_max_ms']:g} ms, "
              f"p99 ≤ {t['p99_max_ms']:g} ms on {t['cores']} cores: ")
    if t["measured"]:
        verdict = "met" if t["met"] else "NOT met"
        over50 = "" if t["p50_met"] else f" > {t['p50_max_ms']:g} ms"
        over99 = "" if t["p99_met"] else f" > {t['p99_max_ms']:g} ms"
        lines += ["", head_t + f"{verdict} (measured p50 = {t['p50_ms']:.3f} ms{over50}, "
                  f"p99 = {t['p99_ms']:.3f} ms{over99}, on {m['cores_usable']} usable cores)"]
    else:
        lines += ["", head_t + "not measured (run rti with N = 20)"]
    tb = summary.get("target_big_n", {})
    for k, v in tb.get("p99_ms", {}).items():
        lines.append(f"target for {k} at N = {tb['horizon']}: p99 ≤ {tb['p99_max_ms']:g} ms: "
                     f"{'met' if tb['met'][k] else 'NOT met'} (measured p99 = {v:.3f} ms)")
    if summary["notes"]:
        lines += ["", "notes:"] + [f"  - {n}" for n in summary["notes"]]
    load_end = m.get("loadavg_1min_end")
    lines += [
        "",
        f"machine: {m['cpu_model']}, {m['cores_logical']} logical cores ({m['cores_usable']} usable), "
        f"load average (1 min) at start {m['loadavg_1min']:.2f}"
        + (f", at end {load_end:.2f}" if load_end is not None else "") if m["loadavg_1min"] is not None else
        f"machine: {m['cpu_model']}, {m['cores_logical']} logical cores ({m['cores_usable']} usable)",
        "timings on a loaded machine spread by ±30–50 % and more in p99: compare ratios within one run",
        f"versions: python {m['python']}, casadi {m['casadi']}, numpy {m['numpy']}, do-mpc {m['do_mpc']}; "
        f"{m['platform']}",
        f"wall time of the whole benchmark: {s['wall_s']:.1f} s",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- Algorithm 1 in the daemon


DAEMON_DT_S = 0.05
DAEMON_N_MAX = 50


def daemon_config_text(solver: str, dt_s: float = DAEMON_DT_S, n_max: int = DAEMON_N_MAX) -> str:
    """configs/circle.toml with δ = ``dt_s``, Algorithm 1 on (N from 7 up to ``n_max``) and ``solver``."""
    text = CIRCLE.read_text()
    subs = [(r"(?m)^dt_s = .*$", f"dt_s = {dt_s!r}"), (r"(?m)^solver = .*$", f'solver = "{solver}"'),
            (r"(?m)^adaptive = .*$", f"adaptive = true\nn_min = 2\nn_max = {n_max}"),
            # the simulator's estimator origin is not the path's (as on a real vehicle): fly the path
            # from where the vehicle is at engage, as the daemon's default config does
            (r"(?m)^path = .*$", 'origin = "engage"\n\\g<0>')]
    for pat, rep in subs:
        text, k = re.subn(pat, rep, text, count=1)
        if k != 1:
            raise RuntimeError(f"{CIRCLE}: no line matching {pat!r} to set")
    return text


def run_daemon_horizon(solver: str, duration_s: float, log: Any = print) -> dict[str, Any]:
    """Fly ``mavguide demo`` (the daemon against the bundled simulator over loopback UDP) with the
    config of :func:`daemon_config_text` and read what Algorithm 1 did from its guidance.csv: the
    largest N, when N first reached n_max, the share of guided ticks at n_max after that, the
    fallbacks, and t_p percentiles (ms)."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / f"circle-{solver}-dt{DAEMON_DT_S:g}.toml"
        cfg_path.write_text(daemon_config_text(solver))
        c = cfgmod.load(cfg_path)
        if not (c.controller.dt_s == DAEMON_DT_S and c.horizon.adaptive and c.horizon.n_max == DAEMON_N_MAX
                and c.reference.origin == "engage"):
            raise RuntimeError(f"{cfg_path}: the δ / Algorithm 1 settings did not take")
        out = Path(tmp) / "out"
        cmd = [sys.executable, "-m", "mavguide", "demo", "--scenario", str(cfg_path), "--duration",
               f"{duration_s:g}", "--out", str(out)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 600, check=False)
        wall = time.perf_counter() - t0
        csvs = sorted(out.rglob("guidance.csv"))
        if proc.returncode != 0 or not csvs:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            return {"solver": solver, "error": f"demo exit {proc.returncode}: {' | '.join(tail)}"}
        with csvs[0].open() as fh:
            rows = [r for r in csv.DictReader(fh) if r.get("action") == "guide"]
    if not rows:
        return {"solver": solver, "error": "no guided ticks in guidance.csv"}
    t = np.array([float(r["t_ref_s"]) for r in rows])
    n = np.array([int(r["horizon"]) for r in rows])
    fb = np.array([r["fallback"].strip().lower() in ("1", "true", "yes") for r in rows])
    tp = np.array([float(r["t_p_ms"]) for r in rows if r["t_p_ms"] not in ("", "nan")])
    why = collections.Counter(f"{r['status']}: {r['reason']}"[:90]
                              for r, f in zip(rows, fb, strict=True) if f)
    at_max = np.nonzero(n >= DAEMON_N_MAX)[0]
    first = int(at_max[0]) if at_max.size else None
    res: dict[str, Any] = {
        "solver": solver, "dt_s": DAEMON_DT_S, "n_max": DAEMON_N_MAX, "guided_ticks": len(rows),
        "max_horizon": int(n.max()), "fallbacks": int(fb.sum()),
        "reached_n_max_at_t_ref_s": float(t[first]) if first is not None else None,
        "share_at_n_max_after": float(np.mean(n[first:] >= DAEMON_N_MAX)) if first is not None else 0.0,
        "t_p_p50_ms": float(np.percentile(tp, 50)) if tp.size else math.nan,
        "t_p_p99_ms": float(np.percentile(tp, 99)) if tp.size else math.nan,
        "wall_s": wall, "fallback_reasons": dict(why.most_common(3)),
    }
    log(f"  daemon {solver}: N max {res['max_horizon']}, fallbacks {res['fallbacks']} of {len(rows)} ticks")
    return res


def format_daemon(rows: Sequence[dict[str, Any]]) -> str:
    """One line per solver of the Algorithm 1 run in the daemon."""
    lines = [f"Algorithm 1 in the daemon (mavguide demo against the simulator over loopback UDP, circle, "
             f"δ = {DAEMON_DT_S:g} s, N from 7, n_max = {DAEMON_N_MAX}):"]
    for r in rows:
        if "error" in r:
            lines.append(f"  {r['solver']}: {r['error']}")
            continue
        if r["reached_n_max_at_t_ref_s"] is not None:
            reach = (f"reached n_max = {r['n_max']} at t = {r['reached_n_max_at_t_ref_s']:.2f} s, then "
                     f"{100 * r['share_at_n_max_after']:.1f} % of the ticks at it")
        else:
            reach = f"did NOT reach n_max (max N {r['max_horizon']})"
        lines.append(f"  {r['solver']:<8} {reach}; fallbacks {r['fallbacks']} of {r['guided_ticks']} "
                     f"guided ticks; t_p p50 {r['t_p_p50_ms']:.2f} ms, p99 {r['t_p_p99_ms']:.2f} ms")
        for why, k in r.get("fallback_reasons", {}).items():
            lines.append(f"           {k} x {why}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def _int_list(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not out or any(v < 1 for v in out):
        raise argparse.ArgumentTypeError(f"horizons must be integers ≥ 1, got {text!r}")
    return out


def _solver_list(text: str) -> list[str]:
    out = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in out if v not in SOLVERS]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"unknown solver(s) {bad}; choose from {', '.join(SOLVERS)}")
    return out


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by ``mavguide bench``)."""
    p = argparse.ArgumentParser(prog="mavguide bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=600, help="timed closed-loop steps per run (default 600)")
    p.add_argument("--horizons", type=_int_list, default=[7, 20, 50, 100],
                   help=f"comma-separated N (default 7,20,50,100; above {BIG_N} only rti/fastrti rows)")
    p.add_argument("--solvers", type=_solver_list, default=list(DEFAULT_SOLVERS),
                   help=f"comma-separated from {','.join(SOLVERS)} (default {','.join(DEFAULT_SOLVERS)}; "
                        "rti-no7e is added when do-mpc runs; -paper: the paper's (7e), -no7e: none)")
    p.add_argument("--repeats", type=int, default=1,
                   help="interleaved repeats (every N: every solver, then acados); medians (default 1)")
    p.add_argument("--acados", choices=["auto", "on", "off"], default="auto",
                   help="the acados anchor (../shared/bench/acados, see its README): auto = when it has been "
                        "set up (its scratch venv exists), on = always (run.sh sets it up), off")
    p.add_argument("--acados-script", type=Path, default=None,
                   help="the anchor's run.sh (default $MAVGUIDE_ACADOS_ANCHOR or shared/bench/acados/run.sh "
                        "next to the project)")
    p.add_argument("--slow-steps", type=int, default=None,
                   help="steps for ipopt and do-mpc (default: --steps)")
    p.add_argument("--run-cap-s", type=float, default=60.0,
                   help="shorten a run (printed note, ≥ 100 steps) whose estimated time exceeds this (s)")
    p.add_argument("--config", type=Path, default=CIRCLE,
                   help="scenario config (default configs/circle.toml)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write all numbers to FILE")
    p.add_argument("--quick", action="store_true", help="smoke run: 100 steps, N = 7 and 20 only")
    p.add_argument("--daemon-cpu", type=float, default=0.0, metavar="SECONDS",
                   help="what the daemon costs a companion computer (mavguide.app.bench_daemon): fly the "
                        "shipped default against mavguide-sim for SECONDS per case and report its CPU time, "
                        "RSS, tick profile, telemetry-to-setpoint latency, N and late setpoints; 0 = off")
    p.add_argument("--daemon-cases", default="50hz,10hz",
                   help="cases of --daemon-cpu: 50hz (δ = 0.02 s, N = 50, telemetry 100 Hz), 10hz (the "
                        "shipped default) (default 50hz,10hz)")
    p.add_argument("--cpu-quota", type=float, default=None, metavar="CORES",
                   help="--daemon-cpu also flies each case with the daemon in a CPU cgroup limited to CORES "
                        "of one core (e.g. 0.25), beside full speed")
    p.add_argument("--daemon-out", type=Path, default=None, metavar="DIR",
                   help="keep the --daemon-cpu flights' logs in DIR")
    p.add_argument("--daemon-code", type=Path, default=None, metavar="DIR",
                   help="--daemon-cpu flies the daemon from this source tree instead (its mavguide package "
                        "first on PYTHONPATH; the simulator stays this one): before/after comparisons")
    p.add_argument("--no-solve", action="store_true",
                   help="skip the solve-time benchmark (e.g. only --daemon-cpu)")
    p.add_argument("--daemon", type=float, default=0.0, metavar="SECONDS",
                   help=f"also fly Algorithm 1 in the daemon (mavguide demo, δ = {DAEMON_DT_S:g} s, "
                        f"n_max = {DAEMON_N_MAX}) for SECONDS with rti and fastrti; 0 = off (default)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the report; return the exit status (0, or 2 on bad arguments)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help or an argparse error: a status, not an exception
        return exc.code if isinstance(exc.code, int) else 2
    if args.quick:
        args.steps = min(args.steps, 100)
        args.horizons = [n for n in args.horizons if n in (7, 20)] or [7, 20]
    if args.steps < 2:
        print("--steps must be ≥ 2", file=sys.stderr)
        return 2
    solvers = list(dict.fromkeys(args.solvers))
    if "do-mpc" in solvers and "rti-no7e" not in solvers:
        solvers.append("rti-no7e")
    cfg = cfgmod.load(args.config)
    slow_steps = args.slow_steps or args.steps
    facts = machine_facts()
    if not args.no_solve:
        print(f"solve_time: solvers {','.join(solvers)}, N = {','.join(map(str, args.horizons))}, "
              f"{args.steps} steps (ipopt/do-mpc {min(slow_steps, args.steps)}), config {args.config}")
    anchor = None
    pre_notes = []
    if args.acados != "off" and not args.no_solve and args.config.resolve() == CIRCLE.resolve():
        script = AcadosAnchor.find(args.acados_script)
        if script is None:
            pre_notes.append("acados anchor: run.sh not found (--acados-script or $MAVGUIDE_ACADOS_ANCHOR)")
        elif args.acados == "on" or AcadosAnchor.ready():
            anchor = AcadosAnchor(script)
        else:
            pre_notes.append(f"acados anchor not set up (run `bash {script}` once, or --acados on): its rows "
                             "are skipped")
    elif args.acados != "off" and not args.no_solve:
        pre_notes.append("acados anchor: only for the circle scenario (it writes out configs/circle.toml)")
    for m in pre_notes:
        print("note: " + m)
    t0 = time.perf_counter()
    results: list[RunResult] = []
    anchor_rows: list[dict[str, Any]] = []
    notes: list[str] = []
    if not args.no_solve:
        results, anchor_rows, notes = run_benchmark(
            cfg, solvers, args.horizons, args.steps, slow_steps=slow_steps, run_cap_s=args.run_cap_s,
            repeats=max(1, args.repeats), acados=anchor)
    daemon_rows = []
    if args.daemon > 0:
        for solver in ("rti", "fastrti"):
            daemon_rows.append(run_daemon_horizon(solver, args.daemon))
    facts["loadavg_1min_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    settings = {"steps": args.steps, "slow_steps": min(slow_steps, args.steps), "horizons": args.horizons,
                "solvers": solvers, "warmup_steps": WARMUP_STEPS, "dt_s": cfg.controller.dt_s,
                "repeats": max(1, args.repeats), "acados": anchor is not None,
                "quick": bool(args.quick), "config": str(args.config), "wall_s": time.perf_counter() - t0}
    summary: dict[str, Any] = (report(results, facts, [*pre_notes, *notes], settings, anchor_rows) if results
                               else {"machine": facts, "settings": settings})
    summary["daemon_algorithm1"] = daemon_rows
    if args.daemon_cpu > 0:
        from mavguide.app.bench_daemon import format_daemon_cpu, run_daemon_cpu

        cases = [c.strip() for c in args.daemon_cases.split(",") if c.strip()]
        quotas = [None] if args.cpu_quota is None else [None, args.cpu_quota]
        cpu_rows = run_daemon_cpu(args.daemon_cpu, cases, quotas, keep=args.daemon_out, code=args.daemon_code)
        summary["daemon_cpu"] = cpu_rows
    else:
        cpu_rows = []
    if results:
        print()
        print(format_report(summary))
    if daemon_rows:
        print()
        print(format_daemon(daemon_rows))
    if args.daemon_cpu > 0:
        print()
        print(f"the daemon on a companion computer (mavguide demo's pair, {args.daemon_cpu:g} s of reference "
              f"per case; CPU time from the kernel, not wall time; load average "
              f"{facts.get('loadavg_1min')} at the start):")
        print(format_daemon_cpu(cpu_rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
