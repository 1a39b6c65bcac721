"""The first 5 s of the path after an engage from the ground, on the one loop's virtual clock.

Usage::

    python benchmarks/engage_entry.py [--config configs/default.toml] [--autopilot px4 ardupilot]

``--engage auto`` from the ground with the config's daemon settings (``configs/default.toml``: a
1 m circle 1.5 m above the engage point) against the simulated vehicle
(:class:`mavguide_sim.flight.VirtualFlight`; ArduCopter on the shaped GUIDED plant, PX4 with its
spool-up and takeoff ramp).  From the guided ticks of the first 5 s after the first ``guide`` one:
the ticks with a saturated input (|u_i| = u_max on any axis) and those at 95 % of it or more, the
largest |u| and |u_ψ|, the largest height above the path (overshoot) and the heading error at the
engage; and the RMSE of the whole flight (``summary.json`` ``rmse_pos_m``).  Deterministic: the
same numbers on every machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from mavguide.config import load
from mavguide_sim.flight import VirtualFlight


def entry(config: str, autopilot: str) -> dict[str, float]:
    """The entry's figures (see the module docstring) of one flight."""
    cfg = load(config)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, autopilot=autopilot))
    res = VirtualFlight(cfg).run()
    guided = [r for r in res.records if r.action == "guide"]
    t0 = guided[0].t_wall_s
    first = [r for r in guided if r.t_wall_s - t0 <= 5.0]
    u_max = cfg.controller.u_max
    u = np.array([r.u for r in first])
    return {
        "engage_s": t0,
        "ticks": len(first),
        "saturated": int(np.sum(np.any(np.abs(u) >= u_max - 1e-9, axis=1))),
        "at_95_percent": int(np.sum(np.any(np.abs(u) >= 0.95 * u_max, axis=1))),
        "max_u": float(np.max(np.abs(u))),
        "max_u_yaw": float(np.max(np.abs(u[:, 3]))),
        "overshoot_m": float(max(r.x[2] - r.x_ref[2] for r in first)),
        "heading_error_deg": math.degrees(abs(math.remainder(float(guided[0].x[3] - guided[0].x_ref[3]),
                                                             2.0 * math.pi))),
        "rmse_m": float(res.run["rmse_pos_m"]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--autopilot", nargs="+", default=["px4", "ardupilot"])
    a = ap.parse_args(argv)
    print("| autopilot | engaged at [s] | saturated ticks (>= 95 %) of the first 5 s "
          "| max abs(u) | max abs(u_ψ) "
          "| overshoot [m] | heading error at engage [deg] | whole-flight RMSE [m] |")
    print("|---|---|---|---|---|---|---|---|")
    for autopilot in a.autopilot:
        e = entry(a.config, autopilot)
        print(f"| {autopilot} | {e['engage_s']:.1f} | {e['saturated']} ({e['at_95_percent']}) of "
              f"{e['ticks']} | {e['max_u']:.2f} | {e['max_u_yaw']:.2f} | {e['overshoot_m']:.3f} | "
              f"{e['heading_error_deg']:.0f} | {e['rmse_m']:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
