"""Issue 9's done-when check, end to end on loopback (real daemon, real mavguide-sim subprocesses).

1. The identification flight (``mavguide identify --udp``) against a simulator whose hidden truth
   is K = [1.25, 0.8, 1.4, 0.9], τ = [0.65, 0.4, 0.3, 0.25] s, telemetry noise on (and the
   simulator's link delay, when its ``[sim]`` has one: ``--sim-key KEY=VALUE``);
2. the offline form on the flight's own ``flight.tlog``;
3. the circle flown by the daemon with the placeholder model and with the identified one, each
   against a fresh simulator with the same truth; RMSE over the second half (summary.json).

Usage::

    python benchmarks/identify_done_when.py --out out/identify-check [--sim-key link_delay_s=0.04]

Writes ``OUT/result.json`` and prints a table.  Takes about 4 minutes of wall time.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

TRUTH_K = (1.25, 0.8, 1.4, 0.9)
TRUTH_TAU = (0.65, 0.4, 0.3, 0.25)
AXES = ("x", "y", "z", "yaw")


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


def sim_config(path: Path, sim_keys: dict[str, Any], seed: int) -> Path:
    lines = ["[model]  # the simulator derives its truth from [model] × truth.gain_factor",
             f"gain = {toml_value(TRUTH_K)}", f"tau_s = {toml_value(TRUTH_TAU)}",
             "[truth]", "gain_factor = 1.0", f"tau_s = {toml_value(TRUTH_TAU)}", f"seed = {seed}",
             "[truth.noise]", "pos_m = 0.02", "vel_m_s = 0.03", "yaw_rad = 0.005", "yaw_rate_rad_s = 0.02"]
    if sim_keys:
        lines.append("[sim]")
        lines += [f"{k} = {toml_value(v)}" for k, v in sim_keys.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def daemon_config(path: Path, gain: tuple[float, ...], tau: tuple[float, ...]) -> Path:
    path.write_text(
        "[model]\n"
        f"gain = {toml_value(gain)}\ntau_s = {toml_value(tau)}\n"
        "[reference]\npath = \"circle\"\ncenter_m = [0.0, 0.0, 3.0]\nradius_m = [1.5, 1.5]\n"
        "speed = 0.5\nduration_s = 40.0\n"
    )
    return path


def run_pair(cmd: list[str], sim_cfg: Path, out: Path, port: int, timeout_s: float) -> int:
    """Start the daemon-side command listening on ``port``, then the simulator; wait for the first."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "cmd.log").open("w") as log, (out / "sim.log").open("w") as slog:
        daemon = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        time.sleep(0.5)
        sim = subprocess.Popen([sys.executable, "-m", "mavguide_sim", "--udp", f"127.0.0.1:{port}",
                                "--config", str(sim_cfg), "--log", str(out / "truth.csv")],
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
    ap.add_argument("--sim-key", action="append", default=[], metavar="KEY=VALUE",
                    help="extra [sim] key of the simulator (TOML value), e.g. link_delay_s=0.04")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args(argv)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    keys: dict[str, Any] = {}
    for kv in a.sim_key:
        k, _, v = kv.partition("=")
        keys[k.strip()] = json.loads(v) if v.strip()[:1] in "[{\"tf0123456789-." else v
    sim_cfg = sim_config(out / "sim.toml", keys, a.seed)
    py = sys.executable
    placeholder = ((1.0, 1.0, 1.227, 1.0), (0.5, 0.5, 0.337, 0.2))
    ident_cfg = daemon_config(out / "vehicle.toml", *placeholder)

    # 1. the identification flight (merges the identified model into vehicle.toml)
    port = free_port()
    rc = run_pair([py, "-m", "mavguide", "identify", "--udp", f"127.0.0.1:{port}", "--config", str(ident_cfg),
                   "--out", str(out / "flight"), "--engage", "auto", "--write-config", str(ident_cfg)],
                  sim_cfg, out / "flight", port, 300.0)
    flight = json.loads((out / "flight" / "identify.json").read_text())
    # 2. the offline form on the flight's tlog
    subprocess.run([py, "-m", "mavguide", "identify", str(out / "flight" / "flight.tlog"), "--out",
                    str(out / "offline"), "--no-plots"], check=False, capture_output=True)
    offline = json.loads((out / "offline" / "identify.json").read_text())
    # 3. the circle with each model
    ident_model = (tuple(flight["axes"][a]["gain"] for a in AXES),
                   tuple(flight["axes"][a]["tau_s"] for a in AXES))
    rmse: dict[str, float] = {}
    for label, model in (("placeholder", placeholder), ("identified", ident_model)):
        cfg = daemon_config(out / f"circle-{label}.toml", *model)
        port = free_port()
        d = out / f"circle-{label}"
        run_pair([py, "-m", "mavguide", "--udp", f"127.0.0.1:{port}", "--config", str(cfg), "--engage",
                  "auto", "--log-dir", str(d), "--exit-after-finish", "1"], sim_cfg, d, port, 120.0)
        rmse[label] = json.loads((d / "summary.json").read_text())["runs"][0]["rmse_pos_m"]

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
    ok &= ratio >= 2.0
    result = {"truth": {"K": TRUTH_K, "tau_s": TRUTH_TAU, "sim_keys": keys}, "identify_rc": rc, "rows": rows,
              "circle_rmse_pos_m": rmse, "rmse_ratio_placeholder_over_identified": ratio, "pass": ok,
              "flight": flight.get("flight")}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(f"{'axis':<5}{'src':<9}{'K':>8}{'err':>8}{'τ':>8}{'err':>8}{'delay':>8}{'R²':>7}")
    for r in rows:
        print(f"{r['axis']:<5}{r['source']:<9}{r['K']:8.4f}{r['K_err']:8.1%}{r['tau_s']:8.4f}{r['tau_err']:8.1%}"
              f"{r['delay_s']:8.3f}{r['r2']:7.3f}{'' if r['pass'] else '  FAIL'}")
    print(f"circle RMSE: placeholder {rmse['placeholder']:.4f} m, identified {rmse['identified']:.4f} m, "
          f"ratio {ratio:.2f} (need >= 2)")
    print("PASS" if ok else "FAIL", f"-> {out / 'result.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
