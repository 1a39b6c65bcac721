"""Issue 11's noise/delay done-when item through the real daemon against the real simulator.

For the figure-8 (``configs/figure8-noise-delay.toml``) and the daemon's default circle
(``configs/default.toml``), each flown by ``mavguide --udp … --engage auto --exit-after-finish``
against a fresh ``mavguide-sim`` subprocess (PX4 flavour; ``--autopilot ardupilot``) with white
telemetry noise σ_pos 1 cm, σ_vel 2 cm/s, a 30 + 30 ms link (``[sim] uplink_delay_s`` /
``downlink_delay_s``) and the default 30 % gain error of the truth (``truth.gain_factor = 1.3``),
the variants:

- ``default``: the daemon default (NMPC, Kalman filter + delay compensation, link latency measured
  over TIMESYNC, nothing told about the delay);
- ``no-predict``: the same with the delay compensation off (``compensation.predict = false``);
- ``no-estimator``: filter and compensation off (``compensation.filter = predict = false``);
- ``lbsc``: the paper's baseline, ``controller.law = "lbsc"`` on the measured state (compensation off,
  as in ``mavguide evaluate noise-delay``): the denominator of the ratios;
- ``lbsc-estimator``: LBSC behind the daemon's filter + compensation.

Per flight: input total variation TV = Σ_k Σ_i |u_{k+1,i} − u_{k,i}| of the commands sent, over all
guided ticks (the climb from the engage point to the path start included, as in summary.json) and
over the second half (the RMSE window: steady tracking); position RMSE over the second half of the
logged state (summary.json) and of the simulator's true position at the instant each logged state
describes (truth.csv put on the daemon's clock through the positions, as
``benchmarks/identify_done_when.py`` ``true_track`` does, with its error budget); solve time t_p
percentiles of the NMPC commands flown; fallbacks.
The done-when: the default's TV ≤ 1.5 × LBSC's and RMSE ≤ 0.3 × LBSC's.

``--virtual`` flies the same two files (the daemon's config and the simulator's, merged) through
the one loop instead (:class:`mavguide_sim.flight.VirtualFlight`, ``--engage auto``,
``--exit-after-finish 1``, every solve as long as it took: ``[virtual] solve_time = "measured"``)
and writes the same logs and numbers: the daemon and the one loop on exactly one configuration.

Usage::

    python benchmarks/daemon_noise_delay.py --out out/daemon-noise-delay [--paths figure8,circle]
        [--variants default,no-predict,lbsc] [--seed 0] [--noise 0.01 0.02] [--link 0.03 0.03]
    python benchmarks/daemon_noise_delay.py --out out/daemon-noise-delay --reanalyse   (no flights)

Writes ``OUT/result.json``, ``OUT/table.md`` and one log directory (with flight.png) per flight.
About a minute of wall time per flight.  Timings depend on the machine's load: say so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from identify_done_when import SYSTEM_ID, error_budget, free_port, run_pair, toml_value, true_track

VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "default": {},
    "no-predict": {"compensation": {"predict": False}},
    "no-estimator": {"compensation": {"filter": False, "predict": False}},
    "lbsc": {"controller": {"law": "lbsc"}, "compensation": {"filter": False, "predict": False}},
    "lbsc-estimator": {"controller": {"law": "lbsc"}},
}
LABELS = {
    "default": "daemon default (filter + prediction)",
    "no-predict": "daemon default, delay compensation off",
    "no-estimator": "daemon default, filter and compensation off",
    "lbsc": "LBSC (measured state)",
    "lbsc-estimator": "LBSC behind the daemon's filter + compensation",
}
PATHS = {"figure8": "figure8-noise-delay.toml", "circle": "default.toml"}
TV_LIMIT, RMSE_LIMIT = 1.5, 0.3


def dump_toml(data: dict[str, Any]) -> str:
    """A config dict (sections of scalars/arrays, one level of sub-tables) as TOML."""
    out: list[str] = []

    def section(name: str, body: dict[str, Any]) -> None:
        out.append(f"[{name}]")
        subs = {k: v for k, v in body.items() if isinstance(v, dict)}
        out.extend(f"{k} = {toml_value(v)}" for k, v in body.items() if not isinstance(v, dict))
        for k, v in subs.items():
            section(f"{name}.{k}", v)

    for name, body in data.items():
        section(name, body)
    return "\n".join(out) + "\n"


def daemon_config(base: dict[str, Any], over: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The daemon's config: the shipped file's sections (without the simulator's) and a variant."""
    cfg = {k: dict(v) for k, v in base.items() if k not in ("truth", "sim")}
    for sec, keys in over.items():
        cfg.setdefault(sec, {}).update(keys)
    return cfg


def sim_config(base: dict[str, Any], a: argparse.Namespace) -> dict[str, Any]:
    """The simulator's config: the daemon file's [model] (the truth is it × gain factor), the noise,
    the link; no correlated EKF error unless ``--ekf-noise``."""
    return {
        "model": dict(base.get("model", {})),
        "truth": {"gain_factor": a.gain_factor, "seed": a.seed,
                  "noise": {"pos_m": a.noise[0], "vel_m_s": a.noise[1]}},
        "sim": {"autopilot": a.autopilot, "uplink_delay_s": a.link[0], "downlink_delay_s": a.link[1],
                "ekf_noise_pos_m": a.ekf_noise, "seed": a.seed},
    }


def virtual_config(daemon_toml: Path, sim_toml: Path) -> Any:
    """The one loop's :class:`mavguide.config.Config` of a daemon flight: the daemon's file, the
    simulator's ``[truth]`` and ``[sim]`` (its ``[model]`` is the daemon's), every solve on the
    virtual clock as long as it took (``[virtual] solve_time = "measured"``)."""
    from mavguide import config as cfgmod

    data = tomllib.loads(daemon_toml.read_text())
    sim = tomllib.loads(sim_toml.read_text())
    if sim.get("model", {}) != data.get("model", {}):
        raise ValueError(f"{sim_toml}'s [model] is not {daemon_toml}'s")
    data["truth"], data["sim"] = sim.get("truth", {}), sim.get("sim", {})
    data["virtual"] = {"solve_time": "measured"}
    return cfgmod.from_dict(data, source=f"{daemon_toml} + {sim_toml}")


def fly_virtual(daemon_toml: Path, sim_toml: Path, log_dir: Path) -> int:
    """One flight of the daemon's config through the one loop, logs into ``log_dir``; 0 if it
    ended as ``--exit-after-finish`` ends it, 1 otherwise."""
    from mavguide_sim.flight import VirtualFlight

    res = VirtualFlight(virtual_config(daemon_toml, sim_toml), out_dir=log_dir, engage="auto",
                        exit_after_finish_s=1.0, keep_truth=False).run()
    return 0 if res.exit_reason == "flight finished" else 1


def flight_numbers(d: Path, uplink_delay_s: float) -> dict[str, Any]:
    """TV, RMSE (logged, true), solve-time percentiles and counts of one flight's logs."""
    summary = json.loads((d / "summary.json").read_text())
    run = summary["runs"][0]
    g = np.genfromtxt(d / "guidance.csv", delimiter=",", names=True, dtype=None, encoding=None)
    guided = np.asarray(g["action"]) == "guide"
    u = np.column_stack([np.asarray(g[k], float) for k in ("u_x", "u_y", "u_z", "u_psi")])[guided]
    t_ref = np.asarray(g["t_ref_s"], float)[guided]
    ok = np.all(np.isfinite(u), axis=1)  # a takeover tick logs NaN (nothing sent)
    u, t_ref = u[ok], t_ref[ok]
    half = t_ref >= 0.5 * np.max(t_ref)
    tv_all = float(np.sum(np.abs(np.diff(u, axis=0))))
    tv_half = float(np.sum(np.abs(np.diff(u[half], axis=0))))
    budget = error_budget(true_track(d, uplink_delay_s))
    t_p = np.asarray(g["t_p_ms"], float)[guided]
    t_p = t_p[np.isfinite(t_p)]
    wait = np.asarray(g["solve_wait_ms"], float)[guided]
    wait = wait[np.isfinite(wait)]

    def pct(x: Any) -> dict[str, float] | None:
        return None if x.size == 0 else {f"p{q}": float(np.percentile(x, q)) for q in (50, 90, 99)} | {
            "max": float(np.max(x))}

    status = np.asarray(g["status"])[guided]
    return {
        "guided_ticks": int(np.sum(guided)), "tv": tv_all, "tv_second_half": tv_half,
        "rmse_logged_m": run["rmse_pos_m"], "rmse_true_m": budget["rmse_true"], "error_budget": budget,
        "fallback_steps": run["fallback_steps"], "t_p_ms": pct(t_p), "solve_wait_ms": pct(wait),
        "statuses": {str(s): int(np.sum(status == s)) for s in sorted(set(status.tolist()))},
        "horizon_max": run.get("horizon_max"), "law": summary.get("law"),
        "timesync": summary.get("timesync"), "final_phase": summary.get("final_phase"),
        "late_solves": summary.get("link", {}).get("late_solves"),
        "simulator_stalls": ((d / "sim.log").read_text().count("behind real time")
                             if (d / "sim.log").exists() else 0),  # none in a --virtual flight
    }


def fmt(v: Any, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/daemon-noise-delay"))
    ap.add_argument("--paths", default="figure8,circle", help=f"comma list of {', '.join(PATHS)}")
    ap.add_argument("--variants", default="default,no-predict,no-estimator,lbsc,lbsc-estimator",
                    help=f"comma list of {', '.join(VARIANTS)} (lbsc is the denominator)")
    ap.add_argument("--seed", type=int, default=0, help="simulator noise and link seed")
    ap.add_argument("--noise", type=float, nargs=2, default=(0.01, 0.02), metavar=("POS_M", "VEL_M_S"))
    ap.add_argument("--link", type=float, nargs=2, default=(0.03, 0.03), metavar=("UP_S", "DOWN_S"),
                    help="one-way link delays (s); each also gets the simulator's default 1 ms jitter")
    ap.add_argument("--gain-factor", type=float, default=1.3, help="true K = factor × the model's K")
    ap.add_argument("--ekf-noise", type=float, default=0.0,
                    help="σ (m) of the simulator's correlated EKF position error on top of the noise")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                    help="the simulator's flavour (ArduCopter: the daemon takes off to service.takeoff_alt_m "
                         "first)")
    ap.add_argument("--reanalyse", action="store_true",
                    help="fly nothing: recompute the numbers from the logs already in --out")
    ap.add_argument("--duration", type=float, default=None, help="override reference.duration_s (s)")
    ap.add_argument("--virtual", action="store_true",
                    help="fly the same configs through the one loop (VirtualFlight, solve times "
                         "measured) instead of the daemon against mavguide-sim")
    ap.add_argument("--config-dir", type=Path, default=None, help="where the path configs are "
                    "(default: the installed mavguide.configs)")
    a = ap.parse_args(argv)
    from mavguide.config import shipped_configs

    cdir = a.config_dir or shipped_configs()
    paths = [p for p in a.paths.split(",") if p]
    variants = [v for v in a.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r}")
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    results: dict[str, dict[str, Any]] = {}
    old: dict[str, Any] = {}
    if a.reanalyse and (out / "result.json").exists():
        prev = json.loads((out / "result.json").read_text())
        old = prev.get("flights", {})
        a.seed, a.noise, a.link = prev["setup"]["seed"], prev["setup"]["noise"], prev["setup"]["link_s"]
        a.gain_factor, a.ekf_noise = prev["setup"]["gain_factor"], prev["setup"]["ekf_noise_pos_m"]
        a.autopilot = prev["setup"].get("autopilot", "px4")
    for path in paths:
        base = tomllib.loads((Path(cdir) / PATHS[path]).read_text())
        if a.duration is not None:
            base.setdefault("reference", {})["duration_s"] = a.duration
        sim_cfg = out / f"sim-{path}.toml"
        sim_cfg.write_text(dump_toml(sim_config(base, a)))
        results[path] = {}
        for var in variants:
            d = out / f"{path}-{var}"
            cfg_path = out / f"{path}-{var}.toml"
            cfg_path.write_text(dump_toml(daemon_config(base, VARIANTS[var])))
            port = free_port()
            duration = float(base.get("reference", {}).get("duration_s", 35.0))
            if a.reanalyse:
                if not (d / "summary.json").exists():
                    continue
                rc = int(old.get(path, {}).get(var, {}).get("rc", 0))
            elif a.virtual:
                rc = fly_virtual(cfg_path, sim_cfg, d)
            else:
                rc = run_pair([py, "-m", "mavguide", "--udp", f"127.0.0.1:{port}", "--config", str(cfg_path),
                               "--engage", "auto", "--log-dir", str(d), "--exit-after-finish", "1",
                               "--system-id", str(SYSTEM_ID)], sim_cfg, d, port, duration + 90.0)
            try:
                res = flight_numbers(d, a.link[0])
            except (OSError, ValueError, KeyError) as exc:
                res = {"error": f"{type(exc).__name__}: {exc}"}
            res["rc"] = rc
            results[path][var] = res
            print(f"{path:8s} {var:15s} rc {rc}  TV {fmt(res.get('tv'), 1)}"
                  f"  TV½ {fmt(res.get('tv_second_half'), 1)}  RMSE {fmt(res.get('rmse_logged_m'))}"
                  f" (true {fmt(res.get('rmse_true_m'))})", flush=True)
    # ratios to LBSC and the verdict
    verdict: dict[str, Any] = {}
    for path, runs in results.items():
        lb = runs.get("lbsc")
        for r in runs.values():
            if lb is None or "tv" not in r or "tv" not in lb:
                continue
            r["ratio"] = {"tv": r["tv"] / lb["tv"],
                          "tv_second_half": r["tv_second_half"] / lb["tv_second_half"],
                          "rmse_logged": r["rmse_logged_m"] / lb["rmse_logged_m"],
                          "rmse_true": r["rmse_true_m"] / lb["rmse_true_m"]}
        dflt = runs.get("default", {}).get("ratio")
        if dflt is not None:
            verdict[path] = {
                "tv_ok": dflt["tv"] <= TV_LIMIT, "tv_second_half_ok": dflt["tv_second_half"] <= TV_LIMIT,
                "rmse_logged_ok": dflt["rmse_logged"] <= RMSE_LIMIT,
                "rmse_true_ok": dflt["rmse_true"] <= RMSE_LIMIT}
    setup = {"loop": "virtual" if a.virtual else "daemon", "autopilot": a.autopilot,
             "noise": list(a.noise), "link_s": list(a.link),
             "gain_factor": a.gain_factor, "seed": a.seed,
             "ekf_noise_pos_m": a.ekf_noise, "limits": {"tv": TV_LIMIT, "rmse": RMSE_LIMIT}}
    (out / "result.json").write_text(json.dumps({"setup": setup, "flights": results, "verdict": verdict},
                                                indent=2))
    lines = ["| path | variant | TV | TV 2nd half | RMSE logged [m] | RMSE true [m] | TV / LBSC | "
             "TV½ / LBSC | RMSE / LBSC (logged, true) | t_p p50 / p99 [ms] | fallbacks |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for path, runs in results.items():
        for var, r in runs.items():
            if "tv" not in r:
                lines.append(f"| {path} | {LABELS[var]} | {r.get('error')} (rc {r.get('rc')}) |||||||||")
                continue
            q = r.get("ratio", {})
            tp = r["t_p_ms"]
            tps = "–" if tp is None else f"{tp['p50']:.2f} / {tp['p99']:.2f}"
            lines.append(
                f"| {path} | {LABELS[var]} | {r['tv']:.1f} | {r['tv_second_half']:.1f} | "
                f"{r['rmse_logged_m']:.3f} | "
                f"{r['rmse_true_m']:.3f} | {fmt(q.get('tv'), 2)} | {fmt(q.get('tv_second_half'), 2)} | "
                f"{fmt(q.get('rmse_logged'), 2)}, {fmt(q.get('rmse_true'), 2)} | "
                f"{tps} | {r['fallback_steps']} |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(table)
    for path, v in verdict.items():
        print(f"{path}: TV ≤ {TV_LIMIT}× LBSC {'yes' if v['tv_ok'] else 'NO'} (second half "
              f"{'yes' if v['tv_second_half_ok'] else 'NO'}), RMSE ≤ {RMSE_LIMIT}× LBSC logged "
              f"{'yes' if v['rmse_logged_ok'] else 'NO'}, true {'yes' if v['rmse_true_ok'] else 'NO'}")
    stalls = {f"{p}-{v}": r.get("simulator_stalls") for p, runs in results.items() for v, r in runs.items()
              if r.get("simulator_stalls")}
    if stalls:
        print(f"WARNING: the simulator stalled and skipped ahead {stalls} (machine load)")
    print(f"-> {out / 'result.json'}")
    return 0 if verdict and all(all(v.values()) for v in verdict.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
