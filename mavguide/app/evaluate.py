"""``mavguide evaluate``: flight-quality evaluations in-process, over a simulated link.

Three commands (seeded, so every number repeats exactly):

- ``mavguide evaluate noise-delay``: figure-8 and circle with truth noise (σ_pos 1 cm, σ_vel
  2 cm/s by default) and a round-trip link delay (60 ms), LBSC vs NMPC with the paper's weights vs
  the daemon default (``configs/default.toml``'s controller and compensation), with delay
  compensation on and off side by side.
- ``mavguide evaluate stability [--baseline DIR|FILE] [--solver S]``: every NMPC run of the
  section-5 scenarios under each contraction mode (discrete, paper, off): TV, RMSE, clearance,
  certificate counts, the measured excess of V over the certified bound.
- ``mavguide evaluate random``: a front over ``mavguide sweep random`` (the shipped
  ``configs/sweeps/random.toml``: 200 draws with K, τ each ±40 %, a gust, noise and 0–3 obstacles
  beside a safe reference over the same link; entries into r_s, convergence, TV and RMSE against
  LBSC).  There is one randomised evaluation, the sweep; this command only runs it.
- ``mavguide evaluate grid --out DIR``: the quality grid (the shipped ``configs/sweeps/grid.toml``:
  circle, figure-8 and a line with 90-degree turns at 0.2 / 0.5 / 0.8 m/s, telemetry noise 0.5 /
  1 / 2 cm, link 0 / 30 / 60 ms each way with 5 ms jitter, a 30 % gain error and a gust), the
  daemon default against LBSC and the paper's settings, and each cell judged against the goal
  (:mod:`mavguide.app.evaluate_grid`): a table and a heat map.

Every run is the one loop (:class:`mavguide_sim.flight.VirtualFlight`): the daemon's loop
against the simulator on a virtual clock, over the simulator's link with ``rtt/2`` each way
(``[sim]`` ``uplink_delay_s`` / ``downlink_delay_s``, no jitter), LOCAL_POSITION_NED at
``telemetry_hz``, every solve ``solve_s`` long on the virtual clock (``[virtual]``).
This is an evaluation harness (numbers for the README and the closing note), not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

import mavguide.configs
from mavguide import config as cfgmod
from mavguide.config import Config, ModelParams, NoiseSpec
from mavguide.control.reference import validate_config
from mavguide_sim import scenarios

__all__ = ["LinkSpec", "fly_linked", "main", "noise_delay_table", "over_link", "stability_table"]


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """The evaluation's link (s, Hz): a round trip ``rtt_s`` (half each way), telemetry at
    ``telemetry_hz``, every solve ``solve_s`` long (:func:`over_link` puts it into a config)."""

    rtt_s: float = 0.06
    telemetry_hz: float = 50.0
    solve_s: float = 0.005


DEFAULT_LINK = LinkSpec()  # 60 ms round trip, 50 Hz telemetry, 5 ms solve


def over_link(cfg: Config, link: LinkSpec) -> Config:
    """``cfg`` flown over ``link``: ``[sim]`` delays rtt/2 each way without jitter,
    LOCAL_POSITION_NED at ``telemetry_hz``, ``[virtual]`` fixed ``solve_s``."""
    half = 0.5 * link.rtt_s
    sim = dataclasses.replace(cfg.sim, uplink_delay_s=half, downlink_delay_s=half, uplink_jitter_s=0.0,
                              downlink_jitter_s=0.0, local_position_rate_hz=link.telemetry_hz)
    virtual = dataclasses.replace(cfg.virtual, solve_time="fixed", solve_time_s=link.solve_s)
    return dataclasses.replace(cfg, sim=sim, virtual=virtual)
CONVERGED_M = 0.15  # "converged": final position error below this (m)


def fly_linked(cfg: Config, *, controller: str = "nmpc", link: LinkSpec = DEFAULT_LINK, seed: int = 0,
               duration_s: float | None = None, true_params: ModelParams | None = None) -> dict[str, Any]:
    """Fly ``cfg`` (its ``[truth]`` vehicle, ``[compensation]`` front end) over ``link`` through
    the one loop; the run's summary (the daemon's own metrics of its guided ticks).

    ``controller`` "nmpc" or "lbsc".  ``seed`` seeds the truth's noise and the simulator
    (``truth.seed``, ``sim.seed``).  ``true_params`` overrides the vehicle's K, τ (default
    ``cfg.truth.params(cfg.model)``).
    """
    truth = dataclasses.replace(cfg.truth, seed=seed)
    if true_params is not None:
        truth = dataclasses.replace(truth, gain=true_params.gain, tau_s=true_params.tau_s)
    c = over_link(dataclasses.replace(cfg, truth=truth, sim=dataclasses.replace(cfg.sim, seed=seed)), link)
    run = cfgmod.RunConfig(label=controller, controller="lbsc" if controller == "lbsc" else "nmpc")
    return scenarios.summarize(scenarios.run_config(c, run, duration_s, keep_truth=False))


# --------------------------------------------------------------------------- noise and delay

def _shipped(name: str) -> Config:
    from importlib.resources import files

    return cfgmod.load(str(files(mavguide.configs) / f"{name}.toml"))


def _paths() -> dict[str, dict[str, Any]]:
    """The two paths of the noise/delay comparison (absolute, starting on the path at rest)."""
    return {
        "figure8": {"path": "figure8", "center_m": (0.0, 0.0, 1.5), "radius_m": (1.5, 1.5), "speed": 0.2,
                    "duration_s": 45.0, "origin": "absolute"},
        "circle": {"path": "circle", "center_m": (0.0, 0.0, 1.5), "radius_m": (1.0, 1.0), "speed": 0.2,
                   "duration_s": 45.0, "origin": "absolute"},
    }


def _with(cfg: Config, **sections: Any) -> Config:
    return dataclasses.replace(cfg, **sections)


def noise_delay_table(*, rtt_s: float = 0.06, pos_sigma_m: float = 0.01, vel_sigma_m_s: float = 0.02,
                      seed: int = 0) -> list[dict[str, Any]]:
    """Rows (path, variant, TV, RMSE, TV/LBSC, RMSE/LBSC) of the noise/delay comparison."""
    daemon = _shipped("default")
    paper = cfgmod.from_dict({"profile": "paper"}, source="profile paper")
    rows: list[dict[str, Any]] = []
    noise = NoiseSpec(pos_m=pos_sigma_m, vel_m_s=vel_sigma_m_s)
    for name, ref_kw in _paths().items():
        ref = dataclasses.replace(cfgmod.ReferenceConfig(), **ref_kw)
        ref_cfg = _with(paper, reference=ref)
        xr0, _ = validate_config(ref_cfg).at(0.0)
        x0 = tuple(float(v) for v in np.concatenate([xr0[0:4], np.zeros(4)]))
        truth = dataclasses.replace(paper.truth, noise=noise, initial_state=x0)  # type: ignore[arg-type]
        base = _with(paper, reference=ref, truth=truth)
        tuned = _with(base, model=daemon.model, controller=daemon.controller, horizon=daemon.horizon,
                      compensation=daemon.compensation)
        est = daemon.compensation
        variants: list[tuple[str, Config, str]] = [
            ("LBSC", base, "lbsc"),
            ("NMPC, paper weights", base, "nmpc"),
            ("daemon default, no compensation", _with(tuned, compensation=dataclasses.replace(
                est, filter=False, predict=False)), "nmpc"),
            ("daemon default, filter only",
             _with(tuned, compensation=dataclasses.replace(est, predict=False)), "nmpc"),
            ("daemon default (filter + prediction)", tuned, "nmpc"),
        ]
        link = LinkSpec(rtt_s=rtt_s)
        lbsc: dict[str, Any] | None = None
        for label, cfg, kind in variants:
            s = fly_linked(cfg, controller=kind, link=link, seed=seed)
            if lbsc is None:
                lbsc = s
            rows.append({
                "path": name, "variant": label, "tv": s["u_total_variation"], "rmse_m": s["rmse_pos_m"],
                "tv_vs_lbsc": s["u_total_variation"] / lbsc["u_total_variation"],
                "rmse_vs_lbsc": s["rmse_pos_m"] / lbsc["rmse_pos_m"], "fallback_steps": s["fallback_steps"],
            })
    return rows


# --------------------------------------------------------------------------- stability modes

SECTION5 = ("circle", "sinusoid-wind", "obstacle", "gap")


def _baseline_rows(baseline: str) -> dict[tuple[str, str, str], dict[str, Any]]:
    """The rows of an earlier ``mavguide evaluate stability --json FILE`` by (scenario, run, mode),
    renamed to the summary.json keys; {} if the file cannot be read."""
    try:
        with open(baseline) as fh:
            rows = json.load(fh)
        return {(r["scenario"], r["run"], r["mode"]): {
            "u_total_variation": r["tv"], "rmse_pos_m": r["rmse_m"],
            "min_obstacle_clearance_m": r["clearance_m"]} for r in rows}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


SolverName = Literal["rti", "fastrti", "sqp", "ipopt"]


def stability_table(baseline: str | None = None, solver: SolverName | None = None) -> list[dict[str, Any]]:
    """Every NMPC run of every section-5 scenario under each stability mode (discrete, paper,
    off): TV, RMSE, clearance, certificate counts and the largest measured excess of V over the
    previous tick's bound (``certificate_measured_excess_max``: the true plant is not the model).

    ``baseline``: a directory of ``NAME/summary.json`` (``mavguide scenario``; every run flew its
    file's setting, matched by label) or a file of an earlier ``--json`` output of this table
    (matched by scenario, run and mode); its numbers go next to them.  ``solver`` overrides
    ``controller.solver`` (rti, fastrti, sqp, ipopt) to compare the solvers on the same runs."""
    rows: list[dict[str, Any]] = []
    by_row = _baseline_rows(baseline) if baseline is not None and not os.path.isdir(baseline) else {}
    for name in SECTION5:
        cfg = _shipped(name)
        if solver is not None:
            cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, solver=solver))
        base: dict[str, dict[str, Any]] = {}
        if baseline is not None and os.path.isdir(baseline):
            try:
                with open(f"{baseline}/{name}/summary.json") as fh:
                    base = {r["label"]: r for r in json.load(fh)["runs"]}
            except (OSError, ValueError, KeyError):
                base = {}
        for run in cfg.scenario.runs:
            if run.controller != "nmpc" or run.stability is not None:
                continue  # the runs that fix their own mode are the modes below
            for mode in ("discrete", "paper", "off"):
                s = scenarios.summarize(scenarios.run_config(cfg, dataclasses.replace(run, stability=mode)))
                b = by_row.get((name, run.label, mode)) or base.get(run.label, {})
                rows.append({
                    "scenario": name, "run": run.label, "mode": mode, "tv": s["u_total_variation"],
                    "rmse_m": s["rmse_pos_m"], "clearance_m": s["min_obstacle_clearance_m"],
                    "fallback_steps": s["fallback_steps"],
                    "cert_violations": s.get("certificate_model_violations"),
                    "cert_projected": s.get("certificate_projected_steps"),
                    "v_increase_sum": s.get("v_increase_sum"),
                    "measured_excess_max": s.get("certificate_measured_excess_max"),
                    "baseline_tv": b.get("u_total_variation"), "baseline_rmse_m": b.get("rmse_pos_m"),
                    "baseline_clearance_m": b.get("min_obstacle_clearance_m"),
                })
    return rows


def _print_stability(rows: Sequence[dict[str, Any]]) -> None:
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    print(f"{'scenario':14s} {'run':22s} {'mode':9s} {'TV':>7s} {'RMSE m':>7s} {'clr m':>7s} {'fb':>3s} "
          f"{'viol':>4s} {'proj':>4s} {'ΣdV+':>6s} {'exc':>7s} | "
          f"{'base TV':>7s} {'base RMSE':>9s} {'base clr':>8s}")
    for r in rows:
        print(f"{r['scenario']:14s} {r['run'][:22]:22s} {r['mode']:9s} {r['tv']:7.2f} {r['rmse_m']:7.4f} "
              f"{f(r['clearance_m'], '7.3f'):>7s} {r['fallback_steps']:3d} "
              f"{f(r['cert_violations'], 'd'):>4s} {f(r['cert_projected'], 'd'):>4s} "
              f"{f(r['v_increase_sum'], '6.3f'):>6s} {f(r['measured_excess_max'], '7.4f'):>7s} | "
              f"{f(r['baseline_tv'], '7.2f'):>7s} {f(r['baseline_rmse_m'], '9.4f'):>9s} "
              f"{f(r['baseline_clearance_m'], '8.3f'):>8s}")


# --------------------------------------------------------------------------- CLI

def _print_noise_delay(rows: Sequence[dict[str, Any]]) -> None:
    print(f"{'path':8s} {'variant':40s} {'TV':>8s} {'RMSE m':>8s} {'TV/LBSC':>8s} {'RMSE/LBSC':>9s} "
          f"{'fb':>4s}")
    for r in rows:
        print(f"{r['path']:8s} {r['variant']:40s} {r['tv']:8.2f} {r['rmse_m']:8.4f} {r['tv_vs_lbsc']:8.2f} "
              f"{r['rmse_vs_lbsc']:9.2f} {r['fallback_steps']:4d}")


def main(argv: Sequence[str] | None = None) -> int:
    """``mavguide evaluate {noise-delay,stability,random,grid}``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["grid"]:
        from mavguide.app import evaluate_grid

        return evaluate_grid.main(args[1:])
    ap = argparse.ArgumentParser(prog="mavguide evaluate", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    nd = sub.add_parser("noise-delay", help="figure-8 and circle with noise and link delay")
    nd.add_argument("--rtt", type=float, default=0.06, help="round-trip link delay (s)")
    nd.add_argument("--seed", type=int, default=0)
    nd.add_argument("--json", help="also write the rows to this file")
    rd = sub.add_parser("random", help="mavguide sweep random: the randomised evaluation (K, τ ±40 %%, "
                        "gusts, noise, obstacles beside the path, 60 ms link), NMPC vs LBSC")
    rd.add_argument("--out", required=True, help="output directory of the sweep")
    rd.add_argument("--draws", type=int, default=None, help="override sweep.draws (default 200)")
    rd.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: usable cores; 0: in this process)")
    rd.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    rd.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    sub.add_parser("grid", help="the quality grid: paths x speeds x noise x link, the daemon default vs LBSC "
                   "per cell against the goal (mavguide evaluate grid --help)")
    st = sub.add_parser("stability", help="section-5 scenarios under each stability mode")
    st.add_argument("--baseline", help="to compare with: a directory of NAME/summary.json from before, or "
                    "the --json file of an earlier run of this table")
    st.add_argument("--solver", choices=("rti", "fastrti", "sqp", "ipopt"),
                    help="override controller.solver (default: the configs' own)")
    st.add_argument("--json", help="also write the rows to this file")
    a = ap.parse_args(args)
    if a.what == "random":
        from mavguide.app import sweep

        return sweep.main(["random", "--out", a.out, *(["--draws", str(a.draws)] if a.draws else []),
                           *(["--workers", str(a.workers)] if a.workers is not None else []),
                           *(["--resume"] if a.resume else []), *(["--no-plots"] if a.no_plots else [])])
    if a.what == "stability":
        rows = stability_table(a.baseline, a.solver)
        _print_stability(rows)
        out: Any = rows
    else:
        rows = noise_delay_table(rtt_s=a.rtt, seed=a.seed)
        _print_noise_delay(rows)
        out = rows
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0
