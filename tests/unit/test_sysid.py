"""The pure identification fit (mavguide.control.sysid) and the excitation controller, against theory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavguide.config import from_dict
from mavguide.control.excitation import Excitation, axis_signal, schedule_length_s
from mavguide.control.sysid import (
    AxisData,
    ExcitationError,
    NoCommandsError,
    _lag_filter,
    fit_axis,
    simulate,
)
from mavguide.link.frames import (
    body_velocity_from_inertial,
    body_velocity_from_ned,
    ned_to_enu,
    yaw_ned_to_enu,
)


def _excitation_commands(amp: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """10 Hz commands: a doublet then a 0.2 -> 1.5 Hz chirp, as the identification flight sends."""
    t = np.arange(0.0, 24.0, 0.1)
    c = np.where(t < 2, amp, np.where(t < 4, -amp, 0.0))
    ch = (t >= 6) & (t < 20)
    tc = t[ch] - 6.0
    c[ch] = amp * np.sin(2 * np.pi * (0.2 * tc + 0.5 * (1.3 / 14.0) * tc**2))
    return t, c


def test_lag_filter_is_the_recursion() -> None:
    rng = np.random.default_rng(0)
    c = rng.normal(size=3000)
    for a in (0.2, 0.9, 0.999):
        y = _lag_filter(c, a)
        ref = np.zeros(c.size + 1)
        for k in range(c.size):
            ref[k + 1] = a * ref[k] + (1 - a) * c[k]
        np.testing.assert_allclose(y, ref, rtol=1e-8, atol=1e-10)


def test_simulate_matches_the_step_response() -> None:
    """A step of c at t = 0 with delay d: u(t) = K·c·(1 − exp(−(t − d)/τ)) for t ≥ d, 0 before."""
    t = np.linspace(0.0, 3.0, 301)
    u = simulate([0.0, 10.0], [0.7, 0.7], t, gain=1.3, tau_s=0.4, delay_s=0.12)
    expect = np.where(t >= 0.12, 1.3 * 0.7 * (1 - np.exp(-(t - 0.12) / 0.4)), 0.0)
    np.testing.assert_allclose(u, expect, atol=2e-3)


@pytest.mark.parametrize(("gain", "tau", "delay"), [(1.25, 0.65, 0.05), (0.8, 0.4, 0.0), (1.4, 0.3, 0.12)])
def test_fit_recovers_a_known_axis_from_noisy_telemetry(gain: float, tau: float, delay: float) -> None:
    rng = np.random.default_rng(7)
    tc, c = _excitation_commands()
    tm = np.arange(0.0, 24.0, 1 / 30) + 0.011  # 30 Hz telemetry, not aligned with the commands
    y = simulate(tc, c, tm, gain=gain, tau_s=tau, delay_s=delay) + rng.normal(0.0, 0.03, tm.size)
    f = fit_axis(AxisData.build("x", tc, c, tm, y))
    assert f.gain == pytest.approx(gain, rel=0.03)
    assert f.tau_s == pytest.approx(tau, rel=0.06)
    assert f.delay_s == pytest.approx(delay, abs=0.01)
    # the 95 % intervals are honest: they cover the truth and are not vacuous
    assert abs(f.gain - gain) <= 2 * f.gain_ci
    assert f.gain_ci < 0.1 * gain
    assert abs(f.tau_s - tau) <= 2 * f.tau_ci_s
    assert f.tau_ci_s < 0.1 * tau
    assert f.r2 > 0.9
    assert f.residual_rms == pytest.approx(0.03, rel=0.2)
    assert f.samples > 500
    assert f.ok


def test_gain_sign_error_is_flagged() -> None:
    tc, c = _excitation_commands()
    tm = np.arange(0.0, 24.0, 0.02)
    y = simulate(tc, -c, tm, gain=1.0, tau_s=0.3, delay_s=0.0)  # a frame sign bug in a reader
    f = fit_axis(AxisData.build("y", tc, c, tm, y))
    assert f.gain == pytest.approx(-1.0, rel=0.02)
    assert not f.ok
    assert any("≤ 0" in w for w in f.warnings)


def test_too_little_excitation_is_an_error() -> None:
    tc = np.arange(0.0, 20.0, 0.1)
    c = np.full(tc.size, 0.3)  # a constant command: K and τ are not separable from a steady state
    tm = np.arange(0.0, 20.0, 0.02)
    with pytest.raises(ExcitationError, match="too little excitation"):
        fit_axis(AxisData.build("z", tc, c, tm, 0.3 * np.ones(tm.size)))


def test_no_commands_or_no_long_segment_is_an_error() -> None:
    with pytest.raises(NoCommandsError):
        AxisData.build("x", [], [], [0.0, 1.0], [0.0, 0.0])
    # commands 2 s apart never form a segment (each gap starts a new one)
    tc = np.arange(0.0, 20.0, 2.0)
    with pytest.raises(NoCommandsError, match="no stretch"):
        fit_axis(AxisData.build("x", tc, np.sin(tc), np.arange(0, 20, 0.02), np.zeros(1000)))


def test_segments_get_their_own_initial_velocity() -> None:
    """Two command stretches separated by a gap, the second starting while the vehicle moves."""
    rng = np.random.default_rng(3)
    tc, c = _excitation_commands()
    tm = np.arange(0.0, 24.0, 0.02)
    y1 = simulate(tc, c, tm, gain=0.9, tau_s=0.25, delay_s=0.03)
    y2 = simulate(tc, c, tm, gain=0.9, tau_s=0.25, delay_s=0.03, u0=0.6)  # moving at the start
    t_all = np.concatenate([tc, tc + 100.0])
    c_all = np.concatenate([c, c])
    tm_all = np.concatenate([tm, tm + 100.0])
    y_all = np.concatenate([y1, y2]) + rng.normal(0, 0.02, 2 * tm.size)
    f = fit_axis(AxisData.build("yaw", t_all, c_all, tm_all, y_all))
    assert f.gain == pytest.approx(0.9, rel=0.03)
    assert f.tau_s == pytest.approx(0.25, rel=0.06)


def test_body_velocity_from_ned_signs() -> None:
    """Facing north (yaw 0): north is forward (u), east is right (v < 0), down is w < 0."""
    v = body_velocity_from_ned([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(v, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
    # facing east (yaw +90° in NED): east is forward, north is left
    v = body_velocity_from_ned([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], [math.pi / 2] * 2)
    np.testing.assert_allclose(v, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    rng = np.random.default_rng(1)
    vn, yaw = rng.normal(size=(50, 3)), rng.uniform(-4, 4, 50)
    one = np.array([body_velocity_from_inertial(ned_to_enu(a), yaw_ned_to_enu(y)) for a, y in zip(vn, yaw,
                                                                                                   strict=True)])
    np.testing.assert_allclose(body_velocity_from_ned(vn, yaw), one, atol=1e-12)


# --------------------------------------------------------------------------- excitation


def _cfg(**ident: object) -> object:
    return from_dict({"identify": {"axes": ["x", "yaw"], "step_s": 1.0, "chirp_s": 2.0, "settle_s": 1.0,
                                   "box_m": 2.0, **ident}})


def test_excitation_climbs_then_runs_the_schedule() -> None:
    cfg = _cfg(climb_m=2.5)
    ex = Excitation(cfg)  # type: ignore[arg-type]
    x = np.zeros(8)  # on the ground at the engage point
    u = ex.step(x, 0.0).command
    assert u[2] == pytest.approx(cfg.controller.u_max)
    assert ex.t_start_s is None
    x[2] = 2.45  # within start_tolerance_m of the centre
    res = ex.step(x, 5.0)
    assert ex.t_start_s == 5.0
    assert res.diag.status == "identify_x_doublet"
    assert res.command[0] == pytest.approx(0.5)  # +A of the x doublet
    assert ex.step(x, 6.5).command[0] == pytest.approx(-0.5)
    assert ex.step(x, 7.5).command[0] == pytest.approx(0.0)
    period = 3 * 1.0 + 2.0 + 1.0
    res = ex.step(x, 5.0 + period + 0.5)
    assert res.diag.status == "identify_yaw_doublet"
    assert res.command[3] == pytest.approx(0.6)
    assert res.command[0] == pytest.approx(0.0)
    assert not ex.done
    ex.step(x, 5.0 + schedule_length_s(cfg.identify) + Excitation.FINAL_HOLD_S)  # type: ignore[attr-defined]
    assert ex.done


def test_excitation_box_exit_latches_a_hold() -> None:
    ex = Excitation(from_dict({"identify": {"axes": ["x", "yaw"], "step_s": 1.0, "chirp_s": 2.0,
                                            "settle_s": 1.0, "box_m": 2.0, "climb_m": 0.0},
                               "reference": {"origin": "engage", "engage_point_m": [0.0, 0.0, 3.0]}}))
    x = np.zeros(8)
    x[2] = 3.0
    ex.step(x, 0.0)
    assert ex.t_start_s == 0.0
    assert not ex.aborted
    x[1] = 2.2  # 2.2 m north of the centre: outside the 2 m box
    res = ex.step(x, 1.0)
    assert res.diag.status == "identify_abort"
    assert "box" in res.diag.reason
    np.testing.assert_array_equal(res.command, np.zeros(4))
    x[1] = 0.0  # back inside: the abort stays latched (zero velocity, hold)
    res = ex.fallback(x, 1.2)
    np.testing.assert_array_equal(res.command, np.zeros(4))
    assert ex.aborted
    assert res.diag.fallback


def test_excitation_centre_is_the_engage_point_of_the_path_frame() -> None:
    """The daemon hands positions in the path frame where the vehicle engaged at
    reference.engage_point_m: the box is centred there, raised by climb_m."""
    cfg = from_dict({"reference": {"origin": "engage", "engage_point_m": [1.0, -2.0, 0.5]},
                     "identify": {"climb_m": 1.5}})
    ex = Excitation(cfg)
    np.testing.assert_allclose(ex.centre(), [1.0, -2.0, 2.0])


def test_excitation_never_commands_from_a_nonfinite_state() -> None:
    ex = Excitation(_cfg())  # type: ignore[arg-type]
    x = np.zeros(8)
    x[4] = math.nan
    res = ex.step(x, 1.0)
    np.testing.assert_array_equal(res.command, np.zeros(4))
    assert res.diag.status == "invalid_state"


def test_chirp_sweeps_the_configured_band() -> None:
    c = _cfg(chirp_s=10.0, chirp_f0_hz=0.2, chirp_f1_hz=1.0).identify  # type: ignore[attr-defined]
    t = np.arange(3.0005, 13.0, 0.001)
    s = np.array([axis_signal(c, 0.5, float(v)) for v in t])
    zc = t[1:][np.diff(np.sign(s)) != 0]
    # (f0 + f1)/2 · T = 6 cycles: 11 zero crossings inside; the last half-cycle lasts ≈ 1/(2·f1)
    assert zc.size == 11
    assert 0.5 / float(t[-1] - zc[-1]) == pytest.approx(1.0, rel=0.1)
    assert 0.5 / float(zc[0] - t[0]) < 0.3  # the first half-cycle is slow (≈ f0)
    assert np.max(np.abs(s)) == pytest.approx(0.5, rel=1e-3)


def test_truth_actuation_delay_is_identified() -> None:
    """The simulator's truth model with a 40 ms actuation delay (sim/vehicle.py), stepped at 100 Hz
    with the command held between 10 Hz updates, telemetry at 50 Hz: the fit finds the delay."""
    from mavguide.config import ModelParams
    from mavguide_sim.vehicle import TruthVehicle

    truth = ModelParams(gain=(0.8, 1.0, 1.0, 1.0), tau_s=(0.4, 0.5, 0.5, 0.5))
    v = TruthVehicle(truth, np.zeros(8), actuation_delay_s=0.04)
    tc, c = _excitation_commands()
    tm, ym = [], []
    for k in range(2400):
        t = k * 0.01
        if k % 2 == 0:
            tm.append(t)
            ym.append(v.state[4])
        v.step([c[min(int(t / 0.1 + 1e-9), c.size - 1)], 0, 0, 0], 0.01)
    f = fit_axis(AxisData.build("x", tc, c, tm, ym))
    assert f.delay_s == pytest.approx(0.04, abs=0.005)
    assert f.gain == pytest.approx(0.8, rel=0.01)
    assert f.tau_s == pytest.approx(0.4, rel=0.02)
