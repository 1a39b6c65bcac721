"""Issue 9's circle, in-process: how much of the tracking error the model can remove at all.

The same hidden truth as ``identify_done_when.py`` (K = [1.25, 0.8, 1.4, 0.9], τ = [0.65, 0.4,
0.3, 0.25] s) behind an 80 ms round trip, through the one loop (the daemon's loop, its Kalman
filter and delay compensation in front of the NMPC, against the simulator on a virtual clock:
:func:`mavguide.app.evaluate.fly_linked`'s :func:`~mavguide.app.evaluate.over_link`),
flown with configs/default.toml's controller and three models: its placeholder, an identified one
(the numbers of a flight of ``identify_done_when.py``, or ``--identified K… τ…``) and the truth
itself.  Rows: telemetry noise off / on (σ 0.02 m, 0.03 m/s), ``r_rate_diag`` as shipped / 0,
and circles: the default (1 m, 0.2 m/s), the paper's section-5.2 circle, and the default radius at
other speeds (``--speeds``).  No simulator estimator error here (``sim.ekf_noise_pos_m = 0``):
what is left with noise on is the white telemetry noise fed through the loop.

Usage::

    python benchmarks/identify_budget.py [--speeds 0.4 0.6] [--json OUT.json]

Position RMSE (m) of the true position (the truth at the instant each record's state describes)
vs the reference over the second half; lag (s, +: behind) from the mean along-track error.  About 1 minute.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.app.evaluate import LinkSpec, over_link
from mavguide.config import Config, ModelParams, NoiseSpec, RunConfig, load, shipped_configs
from mavguide_sim.scenarios import RunTrace, run_config

TRUTH = ModelParams(gain=(1.25, 0.8, 1.4, 0.9), tau_s=(0.65, 0.4, 0.3, 0.25))
#: identified by benchmarks/identify_done_when.py (40 + 40 ms link, noise on), 22:31 UTC run
IDENTIFIED = ModelParams(gain=(1.2603, 0.8054, 1.3979, 0.9002), tau_s=(0.6641, 0.4027, 0.3015, 0.2467))


def true_positions(tr: RunTrace) -> np.ndarray:
    """(n, 3) the truth's position at the instant each guided record's state describes (its
    t_x_s after the engage on the loop clock; truth rows interpolated): the true tracking error is
    this minus the record's x_ref, without the telemetry noise the measured x carries."""
    assert tr.flight is not None
    rows = tr.flight.truth
    t_rows = np.array([r.t_s for r in rows])
    pos = np.array([r.state[0:3] for r in rows])
    g = [r for r in tr.flight.records if r.action == "guide"]
    engaged = g[0].t_wall_s - g[0].t_ref_s
    return np.array([[np.interp(engaged + r.t_x_s, t_rows, pos[:, i]) for i in range(3)] for r in g])


def budget(tr: RunTrace) -> dict[str, Any]:
    """RMSE (m), per-axis RMS (m), along-track mean (m, +: ahead), lag (s), cross-track RMS (m) of
    the true position against the reference, over the second half of the guided ticks."""
    n = len(tr.t_s)
    h = slice(n // 2, n)
    e = true_positions(tr)[h] - tr.ref[h, 0:3]
    d = np.gradient(tr.ref[h, 0:3], tr.t_s[h], axis=0)
    speed = np.linalg.norm(d, axis=1)
    tangent = d / np.maximum(speed, 1e-9)[:, None]
    along = np.sum(e * tangent, axis=1)
    cross = e - along[:, None] * tangent
    return {"rmse": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
            "rms_xyz": [float(np.sqrt(np.mean(e[:, i] ** 2))) for i in range(3)],
            "along_mean": float(np.mean(along)),
            "lag_s": float(-np.mean(along) / max(float(np.mean(speed)), 1e-9)),
            "cross_rms": float(np.sqrt(np.mean(np.sum(cross**2, axis=1))))}


def fly_circle(base: Config, model: ModelParams, ref: dict[str, Any], noise: tuple[float, float],
               r_rate: tuple[float, float, float, float] | None, seed: int) -> dict[str, Any]:
    """One in-process flight of ``base`` with ``model``, the ``[reference]`` keys ``ref``."""
    tr_cfg = dataclasses.replace(base.truth, gusts=(), noise=NoiseSpec(
        pos_m=noise[0], vel_m_s=noise[1], yaw_rad=noise[0] / 4, yaw_rate_rad_s=noise[1]))
    ctrl = base.controller if r_rate is None else dataclasses.replace(base.controller, r_rate_diag=r_rate)
    cfg = dataclasses.replace(base, model=model, truth=tr_cfg, controller=ctrl,
                              reference=dataclasses.replace(base.reference, **{"origin": "absolute", **ref}))
    cfg = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, gain=TRUTH.gain, tau_s=TRUTH.tau_s,
                                                             seed=seed),
                              sim=dataclasses.replace(cfg.sim, seed=seed, ekf_noise_pos_m=0.0))
    cfg = over_link(cfg, LinkSpec(rtt_s=0.08, telemetry_hz=50.0, solve_s=0.005))
    return budget(run_config(cfg, RunConfig(label="nmpc")))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", type=float, nargs="*", default=[0.4, 0.6],
                    help="extra speeds (rad/s = m/s on the 1 m radius) of the default circle")
    ap.add_argument("--identified", type=float, nargs=8, default=None, metavar="V",
                    help="identified K_x K_y K_z K_ψ τ_x τ_y τ_z τ_ψ (default: a flight's numbers)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    base = load(shipped_configs() / "default.toml")
    ident = IDENTIFIED if a.identified is None else ModelParams(
        gain=tuple(a.identified[:4]), tau_s=tuple(a.identified[4:]))  # type: ignore[arg-type]
    paper = load(shipped_configs() / "circle.toml").reference
    circles: list[tuple[str, dict[str, Any]]] = [("default 1 m, 0.2 m/s", {})]
    circles.append(("paper 5.2 circle", {k: getattr(paper, k) for k in
                                         ("center_m", "radius_m", "z_cos_m", "speed", "duration_s")}))
    circles += [(f"1 m, {s:g} m/s", {"speed": s}) for s in a.speeds]
    models = (("placeholder", base.model), ("identified", ident), ("truth", TRUTH))
    rows = []
    print(f"{'circle':<22}{'noise':<7}{'R_Δ':<8}" + "".join(f"{m:>13}" for m, _ in models)
          + f"{'ratio P/I':>10}{'lag P':>8}{'lag I':>8}")
    for cname, ref in circles:
        for noise in ((0.0, 0.0), (0.02, 0.03)):
            for rr_name, rr in (("shipped", None), ("0", (0.0, 0.0, 0.0, 0.0))):
                res = {m: fly_circle(base, p, ref, noise, rr, a.seed) for m, p in models}
                ratio = res["placeholder"]["rmse"] / res["identified"]["rmse"]
                rows.append({"circle": cname, "noise": noise, "r_rate": rr_name, "ratio": ratio, **res})
                print(f"{cname:<22}{'on' if noise[0] else 'off':<7}{rr_name:<8}"
                      + "".join(f"{res[m]['rmse']:13.4f}" for m, _ in models)
                      + f"{ratio:10.2f}{res['placeholder']['lag_s']:+8.3f}{res['identified']['lag_s']:+8.3f}",
                      flush=True)
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "identified": dataclasses.asdict(ident)}, indent=2,
                                     default=lambda o: None if isinstance(o, float) and math.isnan(o) else o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
