"""Issue 9's done-when check, end to end on loopback (real daemon, real mavguide-sim subprocesses).

1. The identification flight (``mavguide identify --udp``) against a simulator whose hidden truth
   is K = [1.25, 0.8, 1.4, 0.9], τ = [0.65, 0.4, 0.3, 0.25] s, telemetry noise on, and extra
   simulator keys (``--set truth.actuation_delay_s=0.04``: the truth model's pure delay);
2. the offline form on the flight's own ``flight.tlog``;
3. the circle of the shipped ``configs/default.toml`` (or ``--circle``) flown by the daemon with
   that file's placeholder model and with the file the identification wrote (identified
   ``[model]`` and ``estimator.actuation_delay_s``), each
   against a fresh simulator with the same truth; position RMSE over the second half, both of the
   logged (noisy) state (summary.json) and of the simulator's true state (truth.csv, aligned to
   the daemon's clock by least squares on the logged positions).

Usage::

    python benchmarks/identify_done_when.py --out out/identify-check [--set truth.actuation_delay_s=0.04]
        [--noise 0.02 0.03]

Writes ``OUT/result.json`` and prints a table.  Takes about 4 minutes of wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

TRUTH_K = (1.25, 0.8, 1.4, 0.9)
TRUTH_TAU = (0.65, 0.4, 0.3, 0.25)
AXES = ("x", "y", "z", "yaw")
SYSTEM_ID = 42


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def sim_config(path: Path, keys: dict[str, Any], seed: int, noise: tuple[float, float]) -> Path:
    """The simulator's config: the hidden truth, noise (position σ m, velocity σ m/s), extra keys."""
    truth = {k.split(".", 1)[1]: v for k, v in keys.items() if k.startswith("truth.")}
    sim = {k.split(".", 1)[1]: v for k, v in keys.items() if k.startswith("sim.")}
    lines = ["[model]  # the simulator derives its truth from [model] × truth.gain_factor",
             f"gain = {toml_value(TRUTH_K)}", f"tau_s = {toml_value(TRUTH_TAU)}",
             "[truth]", "gain_factor = 1.0", f"tau_s = {toml_value(TRUTH_TAU)}", f"seed = {seed}"]
    lines += [f"{k} = {toml_value(v)}" for k, v in truth.items()]
    lines += ["[truth.noise]", f"pos_m = {noise[0]}", f"vel_m_s = {noise[1]}", f"yaw_rad = {noise[0] / 4}",
              f"yaw_rate_rad_s = {noise[1]}"]
    if sim:
        lines.append("[sim]")
        lines += [f"{k} = {toml_value(v)}" for k, v in sim.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def daemon_config(path: Path, base_text: str, circle: tuple[float, float, float] | None) -> Path:
    """A daemon config: ``base_text`` (the shipped configs/default.toml, or it after the
    identification's --write-config), optionally with its circle replaced (radius m, speed rad/s,
    z_cos m)."""
    from mavguide.app.identify import merge_keys

    text = base_text
    if circle is not None:
        r, speed, zc = circle
        text = merge_keys(text, {"reference": {"radius_m": [r, r], "speed": speed, "z_cos_m": zc}})
    path.write_text(text)
    return path


def true_rmse(log_dir: Path) -> tuple[float, float]:
    """(RMSE (m) of the simulator's true position vs the reference over the second half of the guided
    ticks; truth.csv's clock is aligned to guidance.csv's by least squares on the logged positions
    (per block of 50 ticks: a simulator stall shifts its clock); RMS (m) of logged − true position
    (≈ the noise; far more: the log is not of this simulator))."""
    import numpy as np

    g = np.genfromtxt(log_dir / "guidance.csv", delimiter=",", names=True, dtype=None, encoding=None)
    tr = np.genfromtxt(log_dir / "truth.csv", delimiter=",", names=True, dtype=None, encoding=None)
    tw = np.asarray(g["t_wall_s"], float)
    meas = np.column_stack([np.asarray(g[k], float) for k in ("x", "y", "z")])
    # guided ticks only: the daemon logs positions in its path frame, re-anchored at engage
    ok = np.all(np.isfinite(meas), axis=1) & (np.asarray(g["action"]) == "guide")
    tt = np.asarray(tr["t_s"], float)
    pos = np.column_stack([np.asarray(tr[k], float) for k in ("x_m", "y_m", "z_m")])

    def at(t: Any) -> Any:
        return np.column_stack([np.interp(t, tt, pos[:, i]) for i in range(3)])

    def cost(c: float) -> float:
        d = at(tw[ok] + c) - meas[ok]
        return float(np.sum((d - np.median(d, axis=0)) ** 2))  # the estimator's origin is not the truth's

    grid = np.arange(tt[0] - tw[ok][0] - 5.0, tt[-1] - tw[ok][0], 0.05)
    c0 = float(grid[int(np.argmin([cost(c) for c in grid]))])
    guided = np.asarray(g["action"]) == "guide"
    t_ref = np.asarray(g["t_ref_s"], float)
    sel = guided & ok & (t_ref >= 0.5 * np.nanmax(np.where(guided, t_ref, np.nan)))
    ref = np.column_stack([np.asarray(g[k], float) for k in ("x_ref", "y_ref", "z_ref")])
    # the simulator's t_s is steps·dt: a stall it skipped ahead from shifts its clock, so the clock
    # offset is fitted per block of 50 ticks (±1 s around the global one, 2 ms steps)
    idx = np.flatnonzero(sel)
    err = np.empty(idx.size)
    fine = np.arange(c0 - 1.0, c0 + 1.0, 0.002)
    # truth (simulator frame) -> the estimator's local frame of the log: a constant origin offset
    origin = np.median(meas[ok] - at(tw[ok] + c0), axis=0)
    for b in range(0, idx.size, 50):
        blk = idx[b:b + 50]
        costs = [float(np.sum((at(tw[blk] + c) + origin - meas[blk]) ** 2)) for c in fine]
        c = float(fine[int(np.argmin(costs))])
        err[b:b + 50] = np.linalg.norm(at(tw[blk] + c) + origin - ref[blk], axis=1)
    mism = float(np.sqrt(np.mean(np.sum((at(tw[ok] + c0) + origin - meas[ok]) ** 2, axis=1))))
    return float(np.sqrt(np.mean(err**2))), mism


def run_pair(cmd: list[str], sim_cfg: Path, out: Path, port: int, timeout_s: float) -> int:
    """Start the daemon-side command listening on ``port``, then the simulator; wait for the first."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "cmd.log").open("w") as log, (out / "sim.log").open("w") as slog:
        daemon = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        time.sleep(0.5)
        # a distinctive system id: on a shared machine another simulator may stream to a reused port
        sim = subprocess.Popen([sys.executable, "-m", "mavguide_sim", "--udp", f"127.0.0.1:{port}",
                                "--system-id", str(SYSTEM_ID), "--config", str(sim_cfg),
                                "--log", str(out / "truth.csv")],
                               stdout=slog, stderr=subprocess.STDOUT)
        try:
            rc = daemon.wait(timeout=timeout_s)
        finally:
            if daemon.poll() is None:
                daemon.terminate()
                daemon.wait(10)
            sim.terminate()
            sim.wait(10)
    return rc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/identify-check"))
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="extra [truth] or [sim] key of the simulator, e.g. truth.actuation_delay_s=0.04")
    ap.add_argument("--noise", type=float, nargs=2, default=(0.02, 0.03), metavar=("POS_M", "VEL_M_S"),
                    help="telemetry noise σ of position (m) and velocity (m/s); yaw σ = POS/4, "
                         "yaw rate σ = VEL")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--circle", type=float, nargs=3, default=None,
                    metavar=("R_M", "SPEED", "ZCOS_M"),
                    help="replace the default config's circle: radius (m), speed (rad/s), z cosine (m)")
    a = ap.parse_args(argv)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    keys: dict[str, Any] = {}
    for kv in a.set:
        k, _, v = kv.partition("=")
        keys[k.strip()] = json.loads(v) if v.strip()[:1] in "[{\"tf0123456789-." else v
    sim_cfg = sim_config(out / "sim.toml", keys, a.seed, tuple(a.noise))
    py = sys.executable
    from mavguide.config import shipped_configs

    default_text = (shipped_configs() / "default.toml").read_text()  # the placeholder model
    circle = tuple(a.circle) if a.circle else None
    ident_cfg = daemon_config(out / "vehicle.toml", default_text, circle)

    # 1. the identification flight (merges the identified model into vehicle.toml)
    port = free_port()
    rc = run_pair([py, "-m", "mavguide", "identify", "--udp", f"127.0.0.1:{port}", "--config", str(ident_cfg),
                   "--out", str(out / "flight"), "--engage", "auto", "--write-config", str(ident_cfg),
                   "--system-id", str(SYSTEM_ID)],
                  sim_cfg, out / "flight", port, 300.0)
    flight = json.loads((out / "flight" / "identify.json").read_text())
    # 2. the offline form on the flight's tlog
    subprocess.run([py, "-m", "mavguide", "identify", str(out / "flight" / "flight.tlog"), "--out",
                    str(out / "offline"), "--no-plots", "--system-id", str(SYSTEM_ID)], check=False,
                   capture_output=True)
    offline = json.loads((out / "offline" / "identify.json").read_text())
    # 3. the circle with each model
    identified_text = ident_cfg.read_text()  # --write-config merged [model] and estimator.actuation_delay_s
    rmse: dict[str, float] = {}
    rmse_true: dict[str, float] = {}
    stalls: dict[str, int] = {}
    mismatch: dict[str, float] = {}
    for label, text in (("placeholder", default_text), ("identified", identified_text)):
        cfg = daemon_config(out / f"circle-{label}.toml", text, circle)
        port = free_port()
        d = out / f"circle-{label}"
        run_pair([py, "-m", "mavguide", "--udp", f"127.0.0.1:{port}", "--config", str(cfg), "--engage",
                  "auto", "--log-dir", str(d), "--exit-after-finish", "1", "--system-id", str(SYSTEM_ID)],
                 sim_cfg, d, port, 120.0)
        rmse[label] = json.loads((d / "summary.json").read_text())["runs"][0]["rmse_pos_m"]
        rmse_true[label], mismatch[label] = true_rmse(d)
        stalls[label] = (d / "sim.log").read_text().count("behind real time")

    rows = []
    ok = True
    for i, ax in enumerate(AXES):
        for src, rep in (("flight", flight), ("offline", offline)):
            f = rep["axes"][ax]
            ek = f["gain"] / TRUTH_K[i] - 1.0
            et = f["tau_s"] / TRUTH_TAU[i] - 1.0
            good = abs(ek) <= 0.05 and abs(et) <= 0.10
            ok &= good
            rows.append({"axis": ax, "source": src, "K": f["gain"], "K_err": ek, "tau_s": f["tau_s"],
                         "tau_err": et, "delay_s": f["delay_s"], "r2": f["r2"], "pass": good})
    ratio = rmse["placeholder"] / rmse["identified"]
    ratio_true = rmse_true["placeholder"] / rmse_true["identified"]
    ok &= ratio_true >= 2.0
    result = {"truth": {"K": TRUTH_K, "tau_s": TRUTH_TAU, "keys": keys}, "identify_rc": rc, "rows": rows,
              "circle_rmse_pos_m_logged": rmse, "rmse_ratio_logged": ratio,
              "circle_rmse_pos_m_true": rmse_true, "rmse_ratio_true": ratio_true, "noise": list(a.noise),
              "circle": a.circle, "pass": ok,
              "simulator_stalls": stalls, "logged_minus_true_rms_m": mismatch,
              "flight": flight.get("flight")}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(f"{'axis':<5}{'src':<9}{'K':>8}{'err':>8}{'τ':>8}{'err':>8}{'delay':>8}{'R²':>7}")
    for r in rows:
        print(f"{r['axis']:<5}{r['source']:<9}{r['K']:8.4f}{r['K_err']:8.1%}{r['tau_s']:8.4f}{r['tau_err']:8.1%}"
              f"{r['delay_s']:8.3f}{r['r2']:7.3f}{'' if r['pass'] else '  FAIL'}")
    print(f"circle RMSE of the logged state: placeholder {rmse['placeholder']:.4f} m, identified "
          f"{rmse['identified']:.4f} m, ratio {ratio:.2f}")
    print(f"circle RMSE of the true state:   placeholder {rmse_true['placeholder']:.4f} m, identified "
          f"{rmse_true['identified']:.4f} m, ratio {ratio_true:.2f} (need >= 2)")
    if any(v > 3.0 * a.noise[0] * math.sqrt(3.0) + 0.02 for v in mismatch.values()):
        ok = False
        print(f"INVALID: the logged positions do not match the simulator's truth {mismatch}")
    if any(stalls.values()):
        print(f"WARNING: the simulator stalled and skipped ahead {stalls} (machine load): rerun")
    print("PASS" if ok else "FAIL", f"-> {out / 'result.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
