"""Does a config that names only its ``[reference]`` fly safely?  Through the real daemon against
the real simulator (each flight: ``mavguide --udp … --engage auto --exit-after-finish 1`` and a
fresh ``mavguide-sim`` subprocess, loopback UDP, the default 30 % gain error of the truth).

The daemon's config is the new user's file: ``[reference]`` alone, a 1 m circle at 0.2 m/s starting
1.5 m above the engage point (``origin = "engage"``, 30 s).  Everything else is the code's defaults,
so the numbers measure them.  The conditions (the simulator's ``[sim]`` / ``[truth]``):

- ``ideal``: no link delay, no jitter, no telemetry noise;
- ``latency``: 40 ms each way (the issue's measurement: TV 486 against 44 without latency);
- ``latency+noise``: and white telemetry noise σ_pos 1 cm, σ_vel 2 cm/s;
- ``ardupilot``: the ArduCopter flavour with the 40 ms link (takeoff first; the reference for the next);
- ``4hz``: the same, with a ground station that re-requests every stream group at 4 Hz
  (REQUEST_DATA_STREAM every 0.3 s, sent to the simulator's own port): ArduPilot then re-applies
  4 Hz over the daemon's SET_MESSAGE_INTERVAL each time (``GCS_MAVLINK::handle_request_data_stream``
  -> ``initialise_message_intervals_for_stream``), so telemetry mostly arrives at 4 Hz, 40 ms late.

Per flight: input total variation TV = Σ_k Σ_i |u_{k+1,i} − u_{k,i}| of the commands sent over the
guided ticks, the logged and the true position RMSE over the second half (as
``benchmarks/daemon_noise_delay.py``), fallbacks, and how often the state went stale (hold ticks).

Usage::

    python benchmarks/minimal_config.py --out out/minimal-config [--cases ideal,latency,...]
        [--virtual] [--sim KEY=VALUE ...]

Writes ``OUT/result.json`` and ``OUT/table.md``.  About a minute of wall time per flight; timings
depend on the machine's load: say so.  ``--virtual`` flies the same two configs in-process
instead, the one loop on the virtual clock (:class:`mavguide_sim.flight.VirtualFlight`):
deterministic, whatever the load (no ground station there: not the ``4hz`` case).  ``--sim
KEY=VALUE`` (repeatable) sets a ``[sim]`` key of every case (e.g. ``px4_vel_i_xy=0``).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from daemon_noise_delay import dump_toml, flight_numbers, fmt
from identify_done_when import SYSTEM_ID, free_port

#: the whole daemon config of a new user
REFERENCE: dict[str, Any] = {"reference": {
    "path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0], "speed": 0.2,
    "origin": "engage", "duration_s": 30.0}}

LINK_40MS = {"uplink_delay_s": 0.04, "downlink_delay_s": 0.04}
NO_JITTER = {"uplink_jitter_s": 0.0, "downlink_jitter_s": 0.0}
CASES: dict[str, dict[str, Any]] = {
    "ideal": {"sim": {"uplink_delay_s": 0.0, "downlink_delay_s": 0.0, **NO_JITTER}},
    "latency": {"sim": LINK_40MS},
    "latency+noise": {"sim": LINK_40MS, "noise": {"pos_m": 0.01, "vel_m_s": 0.02}},
    "ardupilot": {"sim": {**LINK_40MS, "autopilot": "ardupilot"}},
    "4hz": {"sim": {**LINK_40MS, "autopilot": "ardupilot"}, "gcs_hz": 4.0},
}


def sim_config(case: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"truth": {"seed": seed, "noise": dict(case.get("noise", {}))},
            "sim": {"ekf_noise_pos_m": 0.0, "seed": seed, **case["sim"]}}


class SlowStreamsGcs:
    """A ground station asking the (ArduPilot) simulator for every stream group at ``hz``, every
    ``period_s``: REQUEST_DATA_STREAM (MAV_DATA_STREAM_ALL, start) from its own socket."""

    def __init__(self, sim: tuple[str, int], hz: float, period_s: float = 0.3) -> None:
        from mavguide.link.codec import MavlinkCodec, mavlink2

        self.sim, self.hz, self.period_s = sim, hz, period_s
        self.codec = MavlinkCodec(255, 190)
        self.msg = mavlink2.MAVLink_request_data_stream_message(SYSTEM_ID, 1, mavlink2.MAV_DATA_STREAM_ALL,
                                                                 int(hz), 1)
        self.hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                     0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            for m in (self.hb, self.msg):
                self.sock.sendto(self.codec.encode(m), self.sim)
            self.sent += 1

    def __enter__(self) -> SlowStreamsGcs:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def fly_virtual(out: Path, name: str, case: dict[str, Any], seed: int) -> dict[str, Any]:
    """The case's daemon and simulator configs as one, flown through the one loop on the virtual
    clock (``--engage auto``, exit 1 s after the finish); the numbers as :func:`fly`'s."""
    from mavguide.config import from_dict
    from mavguide_sim.flight import VirtualFlight

    if "gcs_hz" in case:
        raise ValueError(f"{name}: the ground station runs in real time only")
    d = out / name
    (d / "logs").mkdir(parents=True, exist_ok=True)
    res = VirtualFlight(from_dict({**REFERENCE, **sim_config(case, seed)}), out_dir=d / "logs",
                        exit_after_finish_s=1.0, label=name).run()
    engage = next((r.t_wall_s for r in res.records if r.action == "guide"), None)
    return {"rc": 0, "exit_reason": res.exit_reason, "engage_s": engage, **numbers(d, case)}


def numbers(d: Path, case: dict[str, Any]) -> dict[str, Any]:
    """TV, RMSE, stale ticks, telemetry age and the final phase of the flight logged in ``d/logs``."""
    res: dict[str, Any] = {}
    try:
        res |= flight_numbers(d / "logs", float(case["sim"].get("uplink_delay_s", 0.002)))
        g = np.genfromtxt(d / "logs" / "guidance.csv", delimiter=",", names=True, dtype=None, encoding=None)
        phase = np.asarray(g["phase"])
        res["stale_ticks"] = int(np.sum(phase == "stale"))
        t_x = np.asarray(g["t_x_s"], float)
        t_ref = np.asarray(g["t_ref_s"], float)
        age = (t_ref - t_x)[(np.asarray(g["action"]) == "guide") & np.isfinite(t_x) & np.isfinite(t_ref)]
        res["telemetry_age_ms"] = {f"p{q}": float(np.percentile(age, q) * 1e3) for q in (50, 90, 99)}
        summary = json.loads((d / "logs" / "summary.json").read_text())
        res["final_phase"] = summary.get("final_phase")
    except (OSError, ValueError, KeyError) as exc:
        res["error"] = f"{type(exc).__name__}: {exc}"
    return res


def fly(out: Path, name: str, case: dict[str, Any], seed: int, timeout_s: float) -> dict[str, Any]:
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    daemon_cfg = d / "daemon.toml"
    daemon_cfg.write_text(dump_toml(REFERENCE))
    sim_cfg = d / "sim.toml"
    sim_cfg.write_text(dump_toml(sim_config(case, seed)))
    d_port, s_port = free_port(), free_port()
    py = sys.executable
    # the simulator listens on a known port (the ground station talks to it), the daemon sends there
    daemon_cmd = [py, "-m", "mavguide", "--udp", f"127.0.0.1:{d_port}", "--udp-out", f"127.0.0.1:{s_port}",
                  "--config", str(daemon_cfg), "--engage", "auto", "--log-dir", str(d / "logs"),
                  "--exit-after-finish", "1", "--system-id", str(SYSTEM_ID)]
    sim_cmd = [py, "-m", "mavguide_sim", "--listen", f"127.0.0.1:{s_port}", "--system-id", str(SYSTEM_ID),
               "--config", str(sim_cfg), "--log", str(d / "logs" / "truth.csv")]
    (d / "logs").mkdir(exist_ok=True)
    with (d / "daemon.log").open("w") as dlog, (d / "logs" / "sim.log").open("w") as slog:
        sim = subprocess.Popen(sim_cmd, stdout=slog, stderr=subprocess.STDOUT)
        time.sleep(1.0)
        daemon = subprocess.Popen(daemon_cmd, stdout=dlog, stderr=subprocess.STDOUT)
        gcs = SlowStreamsGcs(("127.0.0.1", s_port), case["gcs_hz"]) if "gcs_hz" in case else None
        try:
            if gcs is not None:
                with gcs:
                    rc = daemon.wait(timeout=timeout_s)
            else:
                rc = daemon.wait(timeout=timeout_s)
        finally:
            if daemon.poll() is None:
                daemon.terminate()
                daemon.wait(10)
            sim.terminate()
            sim.wait(10)
    res: dict[str, Any] = {"rc": rc, **numbers(d, case)}
    if gcs is not None:
        res["gcs_requests"] = gcs.sent
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/minimal-config"))
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--virtual", action="store_true", help="fly in-process on the virtual clock")
    ap.add_argument("--sim", action="append", default=[], metavar="KEY=VALUE",
                    help="set a [sim] key of every case (repeatable; the value is TOML)")
    a = ap.parse_args(argv)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    for kv in a.sim:
        key, sep, value = kv.partition("=")
        if not sep:
            ap.error(f"--sim {kv!r}: not KEY=VALUE")
        extra[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    results: dict[str, Any] = {}
    for name in [c for c in a.cases.split(",") if c]:
        if name not in CASES:
            ap.error(f"unknown case {name!r}")
        case = {**CASES[name], "sim": {**CASES[name]["sim"], **extra}}
        if a.virtual:
            r = fly_virtual(out, name, case, a.seed)
        else:
            r = fly(out, name, case, a.seed, REFERENCE["reference"]["duration_s"] + 90.0)
        results[name] = r
        print(f"{name:14s} rc {r['rc']}  TV {fmt(r.get('tv'), 1)}  TV½ {fmt(r.get('tv_second_half'), 1)}  "
              f"RMSE {fmt(r.get('rmse_logged_m'))} (true {fmt(r.get('rmse_true_m'))})  "
              f"fallbacks {r.get('fallback_steps')}  stale {r.get('stale_ticks')}  "
              f"{'engage ' + fmt(r['engage_s'], 1) + ' s  ' if r.get('engage_s') is not None else ''}"
              f"{r.get('error', '')}",
              flush=True)
    (out / "result.json").write_text(json.dumps({"reference": REFERENCE, "cases": CASES, "sim": extra,
                                                 "virtual": a.virtual, "flights": results},
                                                indent=2, default=str))
    lines = ["| case | TV | TV 2nd half | RMSE logged [m] | RMSE true [m] | telemetry age p50 / p99 [ms] | "
             "fallbacks | stale ticks | final phase |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "tv" not in r:
            lines.append(f"| {name} | {r.get('error')} (rc {r.get('rc')}) ||||||||")
            continue
        age = r.get("telemetry_age_ms", {})
        lines.append(f"| {name} | {r['tv']:.1f} | {r['tv_second_half']:.1f} | {r['rmse_logged_m']:.3f} | "
                     f"{r['rmse_true_m']:.3f} | {fmt(age.get('p50'), 0)} / {fmt(age.get('p99'), 0)} | "
                     f"{r['fallback_steps']} | {r['stale_ticks']} | {r.get('final_phase')} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
