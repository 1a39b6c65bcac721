"""Issue 9's done-when check, end to end on loopback (real daemon, real mavguide-sim subprocesses).

1. The identification flight (``mavguide identify --udp``) against a simulator whose hidden truth
   is K = [1.25, 0.8, 1.4, 0.9], τ = [0.65, 0.4, 0.3, 0.25] s, telemetry noise on, and extra
   simulator keys (``--set truth.actuation_delay_s=0.04``: the truth model's pure delay);
2. the offline form on the flight's own ``flight.tlog``;
3. the circle of the shipped ``configs/default.toml`` (or ``--circle``) flown by the daemon with
   that file's placeholder model and with the file the identification wrote (identified
   ``[model]`` and ``compensation.actuation_delay_s``), each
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


def daemon_config(path: Path, base_text: str, circle: dict[str, Any] | None) -> Path:
    """A daemon config: ``base_text`` (the shipped configs/default.toml, or it after the
    identification's --write-config), optionally with these ``[reference]`` keys replaced."""
    from mavguide.app.identify import merge_keys

    text = base_text
    if circle:
        text = merge_keys(text, {"reference": circle})
    path.write_text(text)
    return path


def circle_keys(a: argparse.Namespace) -> tuple[dict[str, Any] | None, str]:
    """(``[reference]`` keys replacing configs/default.toml's circle, a description of the circle)."""
    if a.paper_circle:
        import tomllib

        from mavguide.config import shipped_configs

        r = tomllib.loads((shipped_configs() / "circle.toml").read_text())["reference"]
        keys = {k: r[k] for k in ("center_m", "radius_m", "z_cos_m", "speed", "duration_s")}
        return keys, (f"the paper's section-5.2 circle (configs/circle.toml: r = {r['radius_m'][0]:g} m, "
                      f"z = {r['center_m'][2]:g} {r['z_cos_m']:+g}·cos θ m, θ = {r['speed']:.4f}·t, "
                      f"{r['duration_s']:g} s, from the engage point)")
    if a.circle:
        rr, speed, zc = a.circle
        return ({"radius_m": [rr, rr], "speed": speed, "z_cos_m": zc},
                f"configs/default.toml's circle with r = {rr:g} m, θ = {speed:g}·t, z_cos = {zc:g} m "
                f"({rr * speed:.2f} m/s horizontally; chosen with --circle, neither the shipped circle "
                f"nor the paper's)")
    return None, "configs/default.toml's circle (r = 1 m, 0.2 m/s, flat, 35 s)"


def true_track(log_dir: Path, uplink_delay_s: float) -> dict[str, Any]:
    """The guided ticks of the second half of a circle flight, with the simulator's truth.

    Returns arrays over those ticks: ``t_ref`` (s, the reference time of ``ref``), ``ref``,
    ``logged`` (the daemon's logged state: the latest telemetry sample at the tick), ``true`` (the
    simulator's true position at the instant ``ref`` is for) and ``belief`` (true + the autopilot
    estimator's own error, truth.csv ``est_err_*``: what LOCAL_POSITION_NED reports before the
    telemetry's white noise), all (n, 3) ENU m in the log's path frame, and ``belief_at_sample``
    (the belief when the logged sample was taken); ``telemetry_age_s``, how much older than the
    tick the logged state is (s, fitted on the positions).

    The daemon logs ``x_ref`` at the reference time the logged state describes (guidance.csv
    ``t_x_s``, its estimate of the sample's time), ``t_ref_s − t_x_s`` before the tick; ``true`` is
    the truth at that same instant (:func:`mavguide_sim.scenarios.true_errors`, the sweeps'
    definition), so true and reference are at one instant whatever the daemon's estimate of the
    age.  A log without ``t_x_s`` (before it existed) has ``x_ref`` at the tick: age 0.

    Clocks: that instant is on the daemon's clock; truth.csv's is the simulator's.  The offset is
    fitted on the positions at that instant: the logged state against the autopilot's belief
    (truth + truth.csv ``est_err_*``) there, once over the flight, then per block of 50 ticks (a
    simulator stall shifts its clock); the frames differ by a constant origin offset (the median
    of logged − belief).  (This used to be fitted on the commands: a setpoint logged at a tick
    acts ``solve_wait_ms`` + ``uplink_delay_s`` later.  ArduCopter's GUIDED shapes the command it
    applies (acceleration and jerk limits), which that fit took for ~0.1 s of clock: a true RMSE
    of 0.024 m for a flight whose true error, on one clock, is 0.001 m.  The command fit remains
    for ``telemetry_age_s`` only.)"""
    import numpy as np

    from mavguide_sim.scenarios import true_errors

    g = np.genfromtxt(log_dir / "guidance.csv", delimiter=",", names=True, dtype=None, encoding=None)
    tr = np.genfromtxt(log_dir / "truth.csv", delimiter=",", names=True, dtype=None, encoding=None)
    tw = np.asarray(g["t_wall_s"], float)
    meas = np.column_stack([np.asarray(g[k], float) for k in ("x", "y", "z")])
    u_log = np.column_stack([np.asarray(g[k], float) for k in ("u_x", "u_y", "u_z", "u_psi")])
    wait = np.nan_to_num(np.asarray(g["solve_wait_ms"], float) / 1e3)
    # guided ticks only: the daemon logs positions in its path frame, re-anchored at engage
    ok = np.all(np.isfinite(meas), axis=1) & (np.asarray(g["action"]) == "guide")
    sent = ok & np.all(np.isfinite(u_log), axis=1)
    tt = np.asarray(tr["t_s"], float)
    pos = np.column_stack([np.asarray(tr[k], float) for k in ("x_m", "y_m", "z_m")])
    u_true = np.column_stack([np.asarray(tr[k], float) for k in ("ux_m_s", "uy_m_s", "uz_m_s", "upsi_rad_s")])
    names = tr.dtype.names or ()
    est = (np.column_stack([np.asarray(tr[k], float) for k in ("est_err_x_m", "est_err_y_m", "est_err_z_m")])
           if "est_err_x_m" in names else np.zeros_like(pos))
    bel_src = pos + est

    def at(t: Any, src: Any) -> Any:
        return np.column_stack([np.interp(t, tt, src[:, i]) for i in range(src.shape[1])])

    def pos_cost(c: float) -> float:
        d = at(tw[ok] + c, bel_src) - meas[ok]
        return float(np.sum((d - np.median(d, axis=0)) ** 2))  # the estimator's origin is not the truth's

    subs = np.arange(0.005, 0.1, 0.01)  # a setpoint holds for one tick (δ = 0.1 s)

    def cmd_cost(c: float, rows: Any) -> float:
        t_act = tw[rows] + wait[rows] + c
        return float(sum(np.sum((at(t_act + s, u_true) - u_log[rows]) ** 2) for s in subs))

    grid = np.arange(tt[0] - tw[ok][0] - 5.0, tt[-1] - tw[ok][0], 0.05)
    c_meas = float(grid[int(np.argmin([pos_cost(c) for c in grid]))])
    fine = np.arange(c_meas - 0.3, c_meas + 0.3, 0.001)
    c_meas = float(fine[int(np.argmin([pos_cost(c) for c in fine]))])
    origin = np.median(meas[ok] - at(tw[ok] + c_meas, bel_src), axis=0)
    all_sent = np.flatnonzero(sent)
    fine = np.arange(c_meas - 0.2, c_meas + 0.4, 0.001)
    c_cmd = float(fine[int(np.argmin([cmd_cost(c, all_sent) for c in fine]))])
    guided = np.asarray(g["action"]) == "guide"
    t_ref = np.asarray(g["t_ref_s"], float)
    names_g = g.dtype.names or ()
    t_x = np.asarray(g["t_x_s"], float) if "t_x_s" in names_g else t_ref
    age = np.nan_to_num(t_ref - t_x)  # how long before the tick x and x_ref are (s)
    sel = sent & (t_ref >= 0.5 * np.nanmax(np.where(guided, t_ref, np.nan)))
    ref = np.column_stack([np.asarray(g[k], float) for k in ("x_ref", "y_ref", "z_ref")])
    idx = np.flatnonzero(sel)
    t_inst = tw - age  # the instant each logged state describes (and its x_ref is for), daemon clock

    def inst_cost(c: float, rows: Any, org: Any = None) -> float:
        d = at(t_inst[rows] + c, bel_src) - meas[rows]
        return float(np.sum((d - (np.median(d, axis=0) if org is None else -org)) ** 2))

    okr = np.flatnonzero(ok)
    c0 = c_meas + float(np.median(age[ok]))  # the tick fit moved to the instants: the start
    fine = np.arange(c0 - 0.3, c0 + 0.3, 0.001)
    c_inst = float(fine[int(np.argmin([inst_cost(c, okr) for c in fine]))])
    origin = np.median(meas[ok] - at(t_inst[ok] + c_inst, bel_src), axis=0)
    true = np.empty((idx.size, 3))
    belief = np.empty((idx.size, 3))
    fine = np.arange(c_inst - 0.1, c_inst + 0.1, 0.001)
    for b in range(0, idx.size, 50):
        blk = idx[b:b + 50]
        c = float(fine[int(np.argmin([inst_cost(c, blk, origin) for c in fine]))])
        true[b:b + 50] = true_errors(t_inst[blk] + c, ref[blk], tt, pos + origin) + ref[blk]
        belief[b:b + 50] = at(t_inst[blk] + c, bel_src) + origin
    return {"t_ref": t_x[idx], "ref": ref[idx], "logged": meas[idx], "true": true, "belief": belief,
            "belief_at_sample": at(tw[idx] + c_meas, bel_src) + origin,
            "telemetry_age_s": c_cmd - uplink_delay_s - c_meas}


def rms(v: Any) -> float:
    """RMS of the norms of the rows of ``v`` (m)."""
    import numpy as np

    return float(np.sqrt(np.mean(np.sum(np.asarray(v) ** 2, axis=1))))


def error_budget(trk: dict[str, Any]) -> dict[str, Any]:
    """Where the tracking error of one circle flight goes (m, s), from :func:`true_track`.

    ``rmse_true`` (the vehicle's true position vs the reference), ``rmse_logged`` (the logged state,
    the same ticks), ``rmse_belief`` (the autopilot's noise-free estimate vs the reference: what
    the controller and its model can act on), ``est_err_rms`` (the estimate's own error, true vs
    believed: a floor of ``rmse_true`` no controller removes), ``telemetry_noise_rms`` (logged −
    belief at the sample's time: the white noise); per axis the RMS and mean of true − reference;
    along-track mean and RMS (+: ahead), the lag it means (s, +: behind) at the mean reference
    speed, cross-track RMS."""
    import numpy as np

    ref, true = trk["ref"], trk["true"]
    e = true - ref
    d = np.gradient(ref, trk["t_ref"], axis=0)
    speed = np.linalg.norm(d, axis=1)
    tangent = d / np.maximum(speed, 1e-9)[:, None]
    along = np.sum(e * tangent, axis=1)
    cross = e - along[:, None] * tangent
    return {
        "ticks": len(ref),
        "rmse_true": rms(e), "rmse_logged": rms(trk["logged"] - ref), "rmse_belief": rms(trk["belief"] - ref),
        "est_err_rms": rms(trk["belief"] - true),
        "telemetry_noise_rms": rms(trk["logged"] - trk["belief_at_sample"]),
        "true_rms_xyz": [float(np.sqrt(np.mean(e[:, i] ** 2))) for i in range(3)],
        "true_mean_xyz": [float(np.mean(e[:, i])) for i in range(3)],
        "along_mean": float(np.mean(along)), "along_rms": float(np.sqrt(np.mean(along**2))),
        "lag_s": float(-np.mean(along) / max(float(np.mean(speed)), 1e-9)),
        "cross_rms": rms(cross), "ref_speed_m_s": float(np.mean(speed)),
        "telemetry_age_s": float(trk["telemetry_age_s"]),
    }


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
    ap.add_argument("--paper-circle", action="store_true",
                    help="fly the paper's section-5.2 circle (configs/circle.toml's [reference]) instead")
    ap.add_argument("--identified-from", type=Path, default=None, metavar="DIR",
                    help="skip the identification flight: reuse DIR's vehicle.toml and reports (exploration "
                         "only: not the done-when's one run)")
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
    circle, circle_text = circle_keys(a)
    from mavguide.config import SimConfig

    uplink = float(keys.get("sim.uplink_delay_s", SimConfig().uplink_delay_s))
    rc = 0
    if a.identified_from is not None:
        reuse: Path = a.identified_from
        ident_cfg = out / "vehicle.toml"
        ident_cfg.write_text((reuse / "vehicle.toml").read_text())
        flight = json.loads((reuse / "flight" / "identify.json").read_text())
        offline = json.loads((reuse / "offline" / "identify.json").read_text())
    else:
        ident_cfg = daemon_config(out / "vehicle.toml", default_text, None)
        # 1. the identification flight (merges the identified model into vehicle.toml)
        port = free_port()
        rc = run_pair([py, "-m", "mavguide", "identify", "--udp", f"127.0.0.1:{port}", "--config",
                       str(ident_cfg), "--out", str(out / "flight"), "--engage", "auto", "--write-config",
                       str(ident_cfg), "--system-id", str(SYSTEM_ID)],
                      sim_cfg, out / "flight", port, 300.0)
        flight = json.loads((out / "flight" / "identify.json").read_text())
        # 2. the offline form on the flight's tlog
        subprocess.run([py, "-m", "mavguide", "identify", str(out / "flight" / "flight.tlog"), "--out",
                        str(out / "offline"), "--no-plots", "--system-id", str(SYSTEM_ID)], check=False,
                       capture_output=True)
        offline = json.loads((out / "offline" / "identify.json").read_text())
    # 3. the circle with each model
    # --write-config merged [model] and compensation.actuation_delay_s
    identified_text = ident_cfg.read_text()
    from mavguide.config import load

    used = load(daemon_config(out / "circle-identified.toml", identified_text, circle))
    fitted = [flight["axes"][ax]["gain"] for ax in AXES], [flight["axes"][ax]["tau_s"] for ax in AXES]
    in_effect = {"gain": list(used.model.gain), "tau_s": list(used.model.tau_s),
                 "actuation_delay_s": used.compensation.actuation_delay_s,
                 "link_latency_s": used.compensation.link_latency_s,
                 "matches_flight": bool(max(abs(a - b) for a, b in zip(used.model.gain + used.model.tau_s,
                                                                       fitted[0] + fitted[1], strict=True))
                                        < 1e-3)}
    rmse: dict[str, float] = {}
    budget: dict[str, dict[str, Any]] = {}
    stalls: dict[str, int] = {}
    for label, text in (("placeholder", default_text), ("identified", identified_text)):
        cfg = daemon_config(out / f"circle-{label}.toml", text, circle)
        port = free_port()
        d = out / f"circle-{label}"
        run_pair([py, "-m", "mavguide", "--udp", f"127.0.0.1:{port}", "--config", str(cfg), "--engage",
                  "auto", "--log-dir", str(d), "--exit-after-finish", "1", "--system-id", str(SYSTEM_ID)],
                 sim_cfg, d, port, 150.0)
        rmse[label] = json.loads((d / "summary.json").read_text())["runs"][0]["rmse_pos_m"]
        budget[label] = error_budget(true_track(d, uplink))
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
    rmse_true = {k: b["rmse_true"] for k, b in budget.items()}
    ratio_true = rmse_true["placeholder"] / rmse_true["identified"]
    ratio_belief = budget["placeholder"]["rmse_belief"] / budget["identified"]["rmse_belief"]
    one_run = a.identified_from is None
    met = ratio_true >= 2.0 and one_run
    ok &= met and bool(in_effect["matches_flight"])
    mismatch = {k: b["telemetry_noise_rms"] for k, b in budget.items()}
    result = {"truth": {"K": TRUTH_K, "tau_s": TRUTH_TAU, "keys": keys}, "identify_rc": rc, "rows": rows,
              "circle_rmse_pos_m_logged": rmse, "rmse_ratio_logged": ratio,
              "circle_rmse_pos_m_true": rmse_true, "rmse_ratio_true": ratio_true,
              "rmse_ratio_belief": ratio_belief, "error_budget": budget, "noise": list(a.noise),
              "circle": circle, "circle_text": circle_text, "identified_from": str(a.identified_from or ""),
              "done_when_circle_2x": met, "identified_in_effect": in_effect, "pass": ok,
              "simulator_stalls": stalls,
              "flight": flight.get("flight")}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(f"{'axis':<5}{'src':<9}{'K':>8}{'err':>8}{'τ':>8}{'err':>8}{'delay':>8}{'R²':>7}")
    for r in rows:
        print(f"{r['axis']:<5}{r['source']:<9}{r['K']:8.4f}{r['K_err']:8.1%}{r['tau_s']:8.4f}{r['tau_err']:8.1%}"
              f"{r['delay_s']:8.3f}{r['r2']:7.3f}{'' if r['pass'] else '  FAIL'}")
    print(f"identified file in effect for the second circle: K {in_effect['gain']}, τ {in_effect['tau_s']} s,"
          " "
          f"compensation.actuation_delay_s {in_effect['actuation_delay_s']}"
          f"{'' if in_effect['matches_flight'] else ' (DOES NOT MATCH the flight fit)'}")
    print(f"circle: {circle_text}")
    print("error budget over the second half (m; lag s, +: behind the reference):")
    print(f"{'model':<12}{'true':>8}{'logged':>8}{'belief':>8}{'est.err':>8}{'tel.noise':>10}"
          f"{'x':>8}{'y':>8}{'z':>8}{'along':>8}{'lag':>7}{'cross':>8}{'age':>7}")
    for label, b in budget.items():
        x, y, z = b["true_rms_xyz"]
        print(f"{label:<12}{b['rmse_true']:8.4f}{b['rmse_logged']:8.4f}{b['rmse_belief']:8.4f}"
              f"{b['est_err_rms']:8.4f}{b['telemetry_noise_rms']:10.4f}{x:8.4f}{y:8.4f}{z:8.4f}"
              f"{b['along_mean']:+8.4f}{b['lag_s']:+7.3f}{b['cross_rms']:8.4f}{b['telemetry_age_s']:7.3f}")
    print("  true = the simulator's true position vs the reference; logged = the daemon's logged state;")
    print("  belief = the autopilot's estimate before telemetry noise; est.err = true vs belief (a floor")
    print("  of 'true' no controller removes); tel.noise = logged vs belief at the sample's time;")
    print("  x, y, z, along, cross: of true; at the instant the logged state describes (the truth's")
    print("  clock fitted on the positions there);")
    print("  age = how old the logged state is at the tick")
    print(f"circle RMSE of the logged state: placeholder {rmse['placeholder']:.4f} m, identified "
          f"{rmse['identified']:.4f} m, ratio {ratio:.2f}")
    print(f"circle RMSE of the true state:   placeholder {rmse_true['placeholder']:.4f} m, identified "
          f"{rmse_true['identified']:.4f} m, ratio {ratio_true:.2f} (need >= 2)")
    print(f"done-when (issue 9: the circle with the identified model >= 2x better RMSE, measured in one "
          f"run): {'MET' if met else 'NOT MET'}: true-position RMSE ratio {ratio_true:.2f} "
          f"({rmse_true['placeholder']:.4f} -> {rmse_true['identified']:.4f} m; logged-state ratio "
          f"{ratio:.2f}, belief ratio {ratio_belief:.2f}) on {circle_text}"
          + ("" if one_run else f"; identification reused from {a.identified_from}, not one run"))
    if any(v > 3.0 * a.noise[0] * math.sqrt(3.0) + 0.02 for v in mismatch.values()):
        ok = False
        print(f"INVALID: the logged positions do not match the simulator's truth {mismatch}")
    if any(stalls.values()):
        print(f"WARNING: the simulator stalled and skipped ahead {stalls} (machine load): rerun")
    print("PASS" if ok else "FAIL", f"-> {out / 'result.json'}")
    return 0 if ok else 1

if __name__ == "__main__":
    sys.exit(main())
