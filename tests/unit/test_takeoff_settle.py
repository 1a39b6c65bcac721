"""The takeoff's "airborne and following" rule (mavguide.link.takeoff.TakeoffClimb) against noisy
telemetry, on a virtual clock: a hovering vehicle whose LOCAL_POSITION_NED is noisy engages, one
that drifts or keeps climbing does not.

The vehicle here is the smallest one that answers the question: its true velocity is the
previous command (plus a drift), its position the integral of it; the telemetry is the truth
plus white noise (seeded).  Ticks at δ = 0.1 s (controller.dt_s's default), the timeout 20 s
(service.takeoff_timeout_s's default).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mavguide.config import from_dict
from mavguide.link.codec import mavlink2
from mavguide.link.takeoff import SETTLE_S, VEL_TOLERANCE_M_S, ClimbStep, TakeoffClimb
from mavguide_sim.flight import VirtualFlight

DT, TIMEOUT_S, ALT_M, YAW0 = 0.1, 20.0, 1.0, math.pi / 2


def _climb(seed: int, sigma_pos_m: float, sigma_vel_m_s: float,
           drift_flu: tuple[float, float, float] = (0.0, 0.0, 0.0),
           jitter_s: float = 0.0) -> tuple[ClimbStep, float]:
    """Fly the climb to its end (done or refused): its last step and the time (s) it ended.
    ``jitter_s``: each tick comes up to this much (uniform) later or earlier than δ after the
    last, as in real time."""
    rng = np.random.default_rng(seed)
    tick_rng = np.random.default_rng(seed + 1000)
    climb = TakeoffClimb(ALT_M, 0.5, TIMEOUT_S, yaw_target_rad=YAW0)
    pos = np.zeros(3)
    u = np.zeros(4)
    t = 0.0
    while True:
        vel = u[0:3] + np.asarray(drift_flu)  # heading-frame FLU; the heading is the target's
        pos = pos + vel * DT
        x = np.zeros(8)
        x[0:3] = pos + rng.normal(0.0, sigma_pos_m, 3)
        x[3] = YAW0
        x[4:7] = vel + rng.normal(0.0, sigma_vel_m_s, 3)
        step = climb.step(t, x, mavlink2.MAV_LANDED_STATE_IN_AIR)
        if step.done or step.refuse:
            return step, t
        assert step.u is not None
        u = step.u
        t = round(t + DT + (tick_rng.uniform(-jitter_s, jitter_s) if jitter_s else 0.0), 9)


@pytest.mark.parametrize("jitter_s", [0.0, 0.02], ids=["exact_ticks", "jittered_ticks"])
@pytest.mark.parametrize(("sigma_pos_m", "sigma_vel_m_s"), [(0.0, 0.0), (0.05, 0.1), (0.1, 0.2)])
def test_a_hovering_vehicle_with_noisy_telemetry_engages(sigma_pos_m: float, sigma_vel_m_s: float,
                                                         jitter_s: float) -> None:
    """σ 5 cm / 0.1 m/s (the user's report) and 10 cm / 0.2 m/s (a plain GPS): every one of 20
    seeds engages within 10 s of the climb's start (a 1 m climb at ≤ 0.5 m/s takes ~3 s).  Judged
    sample by sample (every axis within 0.15 m/s on 0.5 s of ticks without a break) the 0.2 m/s
    vehicle was refused after 20 s on every seed (0 of 20 engaged), the 0.1 m/s one took 7.2 s
    (median; 12 s at most), and the daemon's own flight refused (below).  Ticks ±20 ms off δ (real
    time): a window cut at exactly SETTLE_S back never spanned SETTLE_S, and every real-time flight
    was refused ("not settled"), noise or not."""
    ends = []
    for seed in range(20):
        step, t = _climb(seed, sigma_pos_m, sigma_vel_m_s, jitter_s=jitter_s)
        assert step.done, (seed, step.refuse)
        ends.append(t)
    assert max(ends) < 10.0, ends  # measured (exact ticks): max 2.7 s and 5.3 s (median 2.5, 3.8)


@pytest.mark.parametrize("drift_flu", [(0.0, 0.3, 0.0), (0.0, 0.0, 0.3)], ids=["drifting", "climbing"])
@pytest.mark.parametrize("sigma_vel_m_s", [0.0, 0.1])
def test_a_vehicle_that_drifts_or_keeps_climbing_is_refused(drift_flu: tuple[float, float, float],
                                                           sigma_vel_m_s: float) -> None:
    """A vehicle that drifts sideways at 0.3 m/s, or climbs 0.3 m/s faster than commanded (twice
    the tolerance), is not settled in any window, noisy telemetry or not: refused at the timeout,
    naming the velocity."""
    assert 0.3 >= 2 * VEL_TOLERANCE_M_S
    for seed in range(5):
        step, t = _climb(seed, 0.05, sigma_vel_m_s, drift_flu)
        assert step.refuse, (seed, step.done)
        assert "velocity off the command" in step.refuse
        assert t == pytest.approx(TIMEOUT_S)


def test_one_moving_sample_in_a_window_of_hover_is_averaged_not_ignored() -> None:
    """The rule is the window's mean (and its standard error): a hover window containing one sample
    1.2 m/s off is off by 0.2 m/s on average, beyond the tolerance, until that sample leaves the
    window; the first window without it passes."""
    assert SETTLE_S == pytest.approx(0.5)
    climb = TakeoffClimb(ALT_M, 0.5, TIMEOUT_S, ground_z_m=0.0)
    x = np.zeros(8)
    x[2] = ALT_M
    ts = [round(k * DT, 9) for k in range(12)]
    done_at = None
    for t in ts:
        x[5] = 1.2 if t == pytest.approx(0.2) else 0.0  # one sample 1.2 m/s sideways
        step = climb.step(t, x, mavlink2.MAV_LANDED_STATE_IN_AIR)
        if step.done:
            done_at = t
            break
    assert done_at == pytest.approx(0.8)  # the first window without the 0.2 s sample: 0.3 .. 0.8 s


@pytest.mark.parametrize(("autopilot", "seed", "sigma_pos_m", "sigma_vel_m_s"),
                         [("px4", 2, 0.05, 0.1), ("ardupilot", 0, 0.1, 0.2)])
def test_a_minimal_config_engages_with_noisy_telemetry(tmp_path: Path, autopilot: str, seed: int,
                                                       sigma_pos_m: float, sigma_vel_m_s: float) -> None:
    """The daemon's own loop (``--engage auto``) against the simulator on the virtual clock, with a
    config that names only its ``[reference]`` and white telemetry noise on LOCAL_POSITION_NED
    (``truth.noise``): it takes off and engages the path.  With the sample-by-sample rule both
    were refused ("no takeoff within 20 s ... not following the command"; so was PX4 seed 0 at
    10 cm / 0.2 m/s)."""
    cfg = from_dict({
        "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0], "speed": 0.2,
                      "origin": "engage", "duration_s": 2.0},
        "truth": {"seed": seed, "noise": {"pos_m": sigma_pos_m, "vel_m_s": sigma_vel_m_s}},
        "sim": {"autopilot": autopilot}})
    res = VirtualFlight(cfg, out_dir=tmp_path, engage="auto", exit_after_finish_s=0.5, max_time_s=40.0).run()
    assert res.exit_reason == "flight finished", res.summary["failsafe_reason"]
    guided = [r for r in res.records if r.action == "guide"]
    assert guided
    assert max(r.t_ref_s for r in guided) > 1.5  # the path was flown
