"""An obstacle that blocks the path for a while: under progress timing the vehicle waits at a safe
distance and goes on when it leaves; under the clock the reference runs away meanwhile.

The guidance law's own loop (a :class:`~mavguide.control.progress.ProgressClock` carrying τ and
the :class:`~mavguide.control.progress.Patience` the daemon's loop keeps, the obstacle's centre
passed each tick to :meth:`Guidance.step`) against the truth vehicle
(:class:`mavguide_sim.vehicle.TruthVehicle`, 30 % gain error), at δ.  The path ahead enters the
obstacle's r_s while it stands there, so the patience never moves the reference on.

The wait holds because the vehicle starts exactly on the line through the sphere's centre: there
the penalty has no sideways gradient and the real-time iteration never leaves the line.  Started
2 cm off it, or flown through the daemon's loop (benchmarks/progress_vs_clock.py ``--cases
blocker``, where the telemetry breaks the symmetry), the NMPC does not wait: its rate stays near 1
and the vehicle goes round the standing sphere (benchmarks/README.md, *A blocker*).  This test
pins the wait on the axis, not a wait in general.
"""

from __future__ import annotations

import numpy as np
import pytest

from mavguide.config import Config, from_dict
from mavguide.control.guidance import Guidance
from mavguide.control.progress import Patience, ProgressClock
from mavguide.control.reference import contour_lag
from mavguide_sim.vehicle import TruthVehicle

LEAVE_S = 6.0
CENTRE = np.array([1.5, 0.0, 1.0])
R_S = 0.3


def _cfg(timing: str) -> Config:
    return from_dict({
        "controller": {"solver": "fastrti"},
        "horizon": {"adaptive": False},
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.3,
                      "duration_s": 12.0, "timing": timing},
        "obstacles": [{"shape": "sphere", "center_m": CENTRE.tolist(), "safe_radius_m": R_S, "weight": 2000.0,
                       "sharpness": 20.0}],
        "truth": {"gain_factor": 1.3, "initial_state": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    })


def centre(t: float) -> np.ndarray:
    """On the line until LEAVE_S, then off sideways at 0.5 m/s."""
    return CENTRE + np.array([0.0, max(0.0, t - LEAVE_S) * 0.5, 0.0])


def _fly(timing: str, seconds: float) -> dict[str, np.ndarray]:
    cfg = _cfg(timing)
    g = Guidance(cfg)
    veh = TruthVehicle(cfg.truth.params(cfg.model), cfg.truth.initial_state, substeps=10)
    pc = ProgressClock(cfg.reference.timing, cfg.reference.duration_s)
    patience = Patience(cfg.controller.progress_patience_s, rate_max=cfg.reference.rate_max,
                        deadband_m=cfg.controller.lag_deadband_m)
    dt = cfg.controller.dt_s
    plan = None
    rows: dict[str, list[float]] = {k: [] for k in ("t", "tau", "rate", "clearance", "lag", "x", "ux",
                                                    "blocked", "floor")}
    for k in range(round(seconds / dt)):
        t = k * dt
        x = veh.measure()
        tau = pc.tau(t)
        kw = {"rate_prev": pc.rate, "rate_min": patience.floor} if pc.progress else {}
        res = g.step(x, tau, plan, obstacle_centers_m=centre(t)[None, :], **kw)
        plan = res.plan
        pc.set_rate(t, res.rate)
        if pc.progress and not res.diag.fallback:
            patience.update(t, res.rate, res.hold)
        rows["blocked"].append(float(res.hold.blocked) if res.hold is not None else 0.0)
        rows["floor"].append(patience.floor)
        rows["t"].append(t)
        rows["tau"].append(tau)
        rows["rate"].append(res.rate)
        rows["clearance"].append(float(np.linalg.norm(veh.state[0:3] - centre(t))) - R_S)
        rows["lag"].append(contour_lag(veh.state[0:3], g.reference.at(tau)[0])[1])
        rows["x"].append(float(veh.state[0]))
        rows["ux"].append(float(res.command[0]))  # forward: along the line (the vehicle keeps yaw 0)
        veh.step(res.command, dt)
        if pc.progress and pc.done(t):
            break
    return {k: np.asarray(v) for k, v in rows.items()}


def test_the_vehicle_waits_at_a_safe_distance_and_goes_on() -> None:
    p = _fly("progress", 30.0)
    blocked = (p["t"] > 5.0) & (p["t"] < LEAVE_S)
    # it waits: the reference stops, the vehicle stays outside the safety region (with room);
    # the path ahead runs into r_s, so the patience floor stays off
    assert np.all(p["blocked"][blocked] == 1.0)
    assert np.all(p["floor"][p["t"] < LEAVE_S] == 0.0)
    assert np.all(p["rate"][blocked] < 0.1)
    assert np.min(p["clearance"]) > 0.05
    assert np.max(np.abs(p["lag"])) < 0.35  # the reference stays with it (deadband + stretch)
    # ... and goes on: after the blocker left the path is completed
    assert p["tau"][-1] == pytest.approx(12.0)
    assert p["x"][-1] == pytest.approx(3.6, abs=0.1)
    c = _fly("clock", LEAVE_S + 2.0)
    at_release = np.searchsorted(c["t"], LEAVE_S)
    # the clock's reference ran away meanwhile (its lag grows by v_t per second of waiting), and the
    # vehicle rushes after it at the input limit once the way is free; progress goes on from rest
    # (the sideways push of the leaving obstacle's penalty is the same for both and not measured)
    assert c["lag"][at_release] < -0.6
    assert np.max(c["ux"][at_release:]) == pytest.approx(1.0)
    after = (p["t"] >= LEAVE_S) & (p["t"] <= LEAVE_S + 2.0)
    assert np.max(p["ux"][after]) < 0.8
