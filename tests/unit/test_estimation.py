"""State estimation and delay compensation (mavguide.control.estimation), against the model (3).

The "truth" here is the model itself integrated finely (numpy RK4 of :func:`dynamics`, 1 ms), with
seeded Gaussian noise on what is measured, so every expectation is computable.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavguide.config import CompensationConfig, ModelParams
from mavguide.control.estimation import (
    CommandHistory,
    DelayCompensator,
    StateEstimator,
    VehicleClock,
    effect_time,
    predict,
)
from mavguide.control.model import step_np

MODEL = ModelParams()
CFG = CompensationConfig(filter=True, predict=True)


def _truth(x0: np.ndarray, t0: float, t1: float, hist: CommandHistory, h: float = 1e-3) -> np.ndarray:
    """Fine RK4 under the command in effect at the start of each 1 ms step (switch times on the grid)."""
    x, t = x0.copy(), t0
    n = round((t1 - t0) / h)
    for _ in range(n):
        x = step_np(x, hist.at(t + 1e-12), MODEL, h, "rk4")
        t += h
    return x


def test_command_history_in_effect_and_switches() -> None:
    hist = CommandHistory()
    np.testing.assert_array_equal(hist.at(5.0), np.zeros(4))
    hist.add(1.0, [1, 0, 0, 0])
    hist.add(2.0, [0, 1, 0, 0])
    hist.add(math.nan, [9, 9, 9, 9])  # ignored
    np.testing.assert_array_equal(hist.at(0.999), np.zeros(4))
    np.testing.assert_array_equal(hist.at(1.0), [1, 0, 0, 0])
    np.testing.assert_array_equal(hist.at(2.5), [0, 1, 0, 0])
    assert hist.switches(0.5, 2.0) == [1.0]
    hist.add(1.5, [0, 0, 1, 0])  # out of order: replaces the later one
    np.testing.assert_array_equal(hist.at(3.0), [0, 0, 1, 0])


def test_predict_matches_the_model_through_command_switches() -> None:
    """x(t1) from x(t0) under two commands switching inside the interval equals the fine truth."""
    hist = CommandHistory()
    hist.add(0.0, [0.5, -0.2, 0.3, 0.4])
    hist.add(0.037, [1.0, 0.0, -0.5, -0.3])
    x0 = np.array([1.0, 2.0, 1.5, 0.3, 0.2, -0.1, 0.0, 0.1])
    got = predict(x0, 0.0, 0.083, hist, MODEL)
    np.testing.assert_allclose(got, _truth(x0, 0.0, 0.083, hist), atol=1e-9)
    np.testing.assert_array_equal(predict(x0, 1.0, 1.0, hist, MODEL), x0)
    np.testing.assert_array_equal(predict(x0, 1.0, 0.5, hist, MODEL), x0)


def test_effect_time_adds_age_solve_latency_and_actuation() -> None:
    assert effect_time(10.0, solve_s=0.005, link_latency_s=0.03, actuation_delay_s=0.02, now_s=10.02) == (
        pytest.approx(10.02 + 0.005 + 0.03 + 0.02))
    assert effect_time(3.0, solve_s=-1.0, link_latency_s=-1.0, actuation_delay_s=0.0) == 3.0


def test_delay_compensation_recovers_the_state_when_the_command_acts() -> None:
    """A 30 ms old sample, 5 ms solve, 30 ms uplink, 20 ms actuation: the compensator's state is the
    true state at the effect time (same model, no noise), to the integrator's accuracy; without
    prediction it is the old sample, which is centimetres off."""
    cfg = dataclasses.replace(CFG, filter=False, actuation_delay_s=0.02)
    comp = DelayCompensator(MODEL, cfg)
    x0 = np.array([0.0, 0.0, 1.0, 0.5, 0.6, 0.1, 0.2, 0.3])
    comp.command_sent([1.0, 0.2, -0.3, 0.5], t_sent_s=-0.05, link_latency_s=0.03)   # acts at 0.0
    comp.command_sent([0.0, 0.5, 0.4, -0.5], t_sent_s=0.005, link_latency_s=0.03)   # acts at 0.055
    comp.observe(x0, 0.0)
    x, lead = comp.state_for_tick(0.03, solve_s=0.005, link_latency_s=0.03)
    assert lead == pytest.approx(0.005 + 0.03 + 0.02)
    t_eff = 0.03 + lead
    truth = _truth(x0, 0.0, t_eff, comp.commands)
    np.testing.assert_allclose(x, truth, atol=1e-6)
    assert float(np.max(np.abs(x0[:3] - truth[:3]))) > 0.03  # what no compensation would fly from
    raw = DelayCompensator(MODEL, dataclasses.replace(cfg, predict=False))
    raw.observe(x0, 0.0)
    xr, lead_r = raw.state_for_tick(0.03)
    np.testing.assert_array_equal(xr, x0)
    assert lead_r == 0.0


def _noisy_flight(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, CommandHistory]:
    """A 6 s flight of the model at 50 Hz telemetry under a changing command, with noise."""
    rng = np.random.default_rng(seed)
    hist = CommandHistory()
    for k in range(60):
        hist.add(0.1 * k, [math.sin(0.5 * k), math.cos(0.3 * k), 0.2 * math.sin(0.2 * k), 0.3])
    sigma = np.array([0.01] * 4 + [0.02] * 4)
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    ts, truth, meas = [], [], []
    for k in range(300):
        t = 0.02 * k
        ts.append(t)
        truth.append(x.copy())
        meas.append(x + rng.normal(0.0, 1.0, 8) * sigma)
        x = _truth(x, t, t + 0.02, hist)
    return np.asarray(ts), np.asarray(truth), np.asarray(meas), hist


@pytest.mark.parametrize(("process_vel", "ratio"), [(0.2, 0.85), (0.05, 0.5)])
def test_kalman_filter_reduces_velocity_noise(process_vel: float, ratio: float) -> None:
    """The filter's velocity error is below the raw telemetry's (σ 2 cm/s) after it settles: by
    ≥ 15 % with the default process noise (0.2 /√s, sized for a 30 % gain error), by half when the
    model is trusted more (0.05 /√s; here the model is exact)."""
    ts, truth, meas, hist = _noisy_flight(1)
    kf = StateEstimator(MODEL, dataclasses.replace(CFG, process_sigma=(0.02,) * 4 + (process_vel,) * 4))
    est = np.array([kf.update(z, t, hist) for t, z in zip(ts, meas, strict=True)])
    late = ts > 1.0
    raw_err = np.sqrt(np.mean((meas[late, 4:8] - truth[late, 4:8]) ** 2))
    kf_err = np.sqrt(np.mean((est[late, 4:8] - truth[late, 4:8]) ** 2))
    assert raw_err == pytest.approx(0.02, rel=0.15)
    assert kf_err < ratio * raw_err
    pos_raw = np.sqrt(np.mean((meas[late, 0:3] - truth[late, 0:3]) ** 2))
    pos_kf = np.sqrt(np.mean((est[late, 0:3] - truth[late, 0:3]) ** 2))
    assert pos_kf < pos_raw
    assert kf.resets == 0
    p = kf.covariance
    np.testing.assert_allclose(p, p.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(p) > 0.0)


def test_kalman_filter_ignores_bad_samples_and_restarts_on_a_jump() -> None:
    """NaN and out-of-order samples are ignored; a position jump (an estimator reset on the
    vehicle) restarts the filter at the measurement instead of trailing it."""
    kf = StateEstimator(MODEL, CFG)
    hist = CommandHistory()
    x = np.array([1.0, 2.0, 1.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    kf.update(x, 0.0, hist)
    kf.update(x, 0.02, hist)
    before = kf.x
    np.testing.assert_array_equal(kf.update(np.full(8, np.nan), 0.04, hist), before)
    np.testing.assert_array_equal(kf.update(x + 5.0, 0.01, hist), before)  # older than the estimate
    assert kf.t_s == pytest.approx(0.02)
    jumped = x.copy()
    jumped[0] += 3.0
    out = kf.update(jumped, 0.04, hist)
    assert kf.resets == 1
    np.testing.assert_array_equal(out, jumped)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_restart_keeps_the_wind_and_takes_it_out_of_the_measured_velocity(compiled: bool) -> None:
    """A jump restarts the filter at the sample; w (the wind estimate) is kept, and since the
    measured velocity is over ground (v + Rᵀ(ψ)·w) the restarted v is the measured velocity minus
    Rᵀ(ψ)·w at the sample's ψ: the filter's own prediction of the next velocity over ground is
    the measured one (the C path hands the reset to the same code)."""
    kf = StateEstimator(MODEL, CFG, compiled=compiled)
    hist = CommandHistory()
    x = np.array([1.0, 2.0, 1.0, 0.7, 0.3, -0.1, 0.05, 0.0])
    kf.update(x, 0.0, hist)
    assert kf._est is not None
    wind = np.array([0.25, -0.15, 0.04])
    kf._est.x[12:15] = wind  # in place: the C's buffer too
    jumped = x.copy()
    jumped[0] += 3.0
    jumped[3] = -2.0
    out = kf.update(jumped, 0.02, hist)
    assert kf.resets == 1
    np.testing.assert_array_equal(kf.drift_m_s, wind)
    c, s = math.cos(-2.0), math.sin(-2.0)
    rtw = np.array([c * wind[0] + s * wind[1], -s * wind[0] + c * wind[1], wind[2]])
    np.testing.assert_allclose(out[4:7], jumped[4:7] - rtw, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(out[[0, 1, 2, 3, 7]], jumped[[0, 1, 2, 3, 7]])
    plain = StateEstimator(MODEL, dataclasses.replace(CFG, disturbance=False), compiled=compiled)
    plain.update(x, 0.0, hist)
    np.testing.assert_array_equal(plain.update(jumped, 0.02, hist), jumped)  # no w: the sample as is


def test_yaw_innovation_is_wrapped() -> None:
    """A yaw measured as −π + ε after an estimate at π − ε is a 2ε change, not a 2π jump."""
    kf = StateEstimator(MODEL, CFG)
    hist = CommandHistory()
    x = np.zeros(8)
    x[3] = math.pi - 0.01
    kf.update(x, 0.0, hist)
    z = x.copy()
    z[3] = -math.pi + 0.01
    out = kf.update(z, 0.02, hist)
    assert kf.resets == 0
    assert abs(math.remainder(out[3] - math.pi, 2 * math.pi)) < 0.011


def test_daemon_loop_flies_the_compensated_state_and_records_the_measured_one() -> None:
    """The sans-I/O loop with ``[compensation]`` predict on (30 ms configured link latency, 20 ms
    actuation delay): each solve job gets the state predicted to when its command acts and the
    reference time moved by the same lead (latency + actuation + the running solve time), while
    the record keeps the measured state; without the section the job is the measured state."""
    from test_loop import Bench, config, setpoints

    cfg = config(compensation={"filter": False, "predict": True, "link_latency_s": 0.03,
                            "actuation_delay_s": 0.02})
    b = Bench(cfg)
    b.engage()
    leads, moved = [], []
    for _ in range(10):
        msgs, end, job = b.step(t_p_s=0.01)
        assert job is not None
        assert end.record is not None
        assert len(setpoints(msgs)) == 1
        measured = b.loop.companion.state()
        np.testing.assert_allclose(end.record.x, measured)  # the record: what was measured
        leads.append(job.t_ref_s - end.record.t_ref_s)
        moved.append(float(np.max(np.abs(job.x - measured))))
    # lead = solve (running mean of 10 ms, from 0) + 30 ms + 20 ms, ahead of the tick
    assert all(0.05 - 1e-9 <= ld <= 0.06 + 1e-9 for ld in leads)
    assert leads[-1] > leads[0]
    assert max(moved[1:]) > 1e-3  # the commands in flight move the predicted state
    plain = Bench(config())
    plain.engage()
    _msgs, end, job = plain.step()
    assert job is not None
    assert end.record is not None
    np.testing.assert_allclose(job.x, plain.loop.companion.state())
    assert job.t_ref_s == end.record.t_ref_s


def test_delay_compensation_helps_over_a_slow_link_in_process() -> None:
    """`mavguide evaluate`'s linked loop, 200 ms round trip, exact model, no noise: predicting the
    state to when the command acts tracks far better than flying the 100 ms old sample, which makes
    the paper-weight NMPC oscillate (measured RMSE 0.063 vs 0.0018 m, TV 115 vs 1.6)."""
    from mavguide.app.evaluate import LinkSpec, fly_linked
    from mavguide.config import from_dict

    base = {"profile": "paper",  # the paper-weight NMPC without compensation; predict on below
            "reference": {"path": "circle", "center_m": [0.0, 0.0, 1.5], "radius_m": [1.0, 1.0], "speed": 0.3,
                          "duration_s": 12.0},
            "truth": {"gain_factor": 1.0, "initial_state": [1.0, 0.0, 1.5, 1.5707963, 0, 0, 0, 0]}}
    link = LinkSpec(rtt_s=0.2)
    off = fly_linked(from_dict(base), link=link)
    on = fly_linked(from_dict({**base, "compensation": {"predict": True}}), link=link)
    assert on["rmse_pos_m"] < 0.2 * off["rmse_pos_m"]
    assert on["u_total_variation"] < 0.2 * off["u_total_variation"]
    assert on["fallback_steps"] == 0


def test_daemon_loop_never_filters_in_an_untrusted_sample() -> None:
    """A position glitch (a 3 m jump without a reset flag): the companion stops trusting the
    estimate and holds; the filter keeps its estimate instead of taking the glitch in."""
    from test_loop import Bench, config

    b = Bench(config(compensation={"filter": True, "predict": True}))
    b.engage()
    for _ in range(5):
        b.step()
    comp = b.loop.compensator
    assert comp is not None
    before = comp.filter.x
    assert np.allclose(before, b.loop.companion.state(), atol=0.05)
    n, e, d = b.pos_ned
    b.pos_ned = (n + 3.0, e, d)
    b.telemetry()
    assert not b.loop.companion.trusted
    np.testing.assert_array_equal(comp.filter.x, before)


def test_vehicle_clock_maps_timestamps_by_the_fastest_arrival() -> None:
    """Samples every 20 ms of vehicle time arrive 30 ms + jitter (0–40 ms) later on a clock offset
    by 1000 s: the mapping is the fastest arrival (offset + 30 ms), a late sample is dated by its
    timestamp (not by when it arrived), and a reboot (vehicle time restarting) starts over."""
    rng = np.random.default_rng(3)
    vc = VehicleClock()
    assert math.isnan(vc.local(1.0))
    for k in range(500):
        v = 10.0 + 0.02 * k
        vc.observe(v, v + 1000.0 + 0.03 + float(rng.uniform(0.0, 0.04)))
    assert vc.offset_s == pytest.approx(1000.03, abs=2e-3)
    assert vc.local(20.0) == pytest.approx(1020.03, abs=2e-3)
    vc.observe(20.02, 1020.02 + 1000.0)  # a sample stuck in a queue for 1000 s: ignored by the min
    assert vc.local(20.0) == pytest.approx(1020.03, abs=2e-3)
    vc.observe(0.5, 1200.0)  # time_boot_ms restarted
    assert vc.offset_s == pytest.approx(1199.5)
    vc.observe(math.nan, 5.0)
    assert vc.offset_s == pytest.approx(1199.5)


def test_disturbance_states_learn_a_gain_error_and_a_drift() -> None:
    """The vehicle answers 1.3·K (a 30 % gain error) and drifts with a steady 0.15 m/s wind east
    beyond R(ψ)·v: with ``disturbance`` the filter's d converges to 0.3·u on each commanded axis
    and w to the wind, on z their sum, the one observable (noise-free telemetry at 50 Hz, its
    velocity over ground as an autopilot reports it: v + Rᵀ(ψ)·wind in the heading frame;
    constant commands), and its position
    prediction then follows the truth; without, d and w stay zero."""
    true = MODEL.scaled_gain(1.3)
    wind = np.array([0.15, 0.0, 0.0])
    u = np.array([0.4, -0.2, 0.1, 0.3])
    hist = CommandHistory()
    hist.add(0.0, u)
    kf = StateEstimator(MODEL, dataclasses.replace(CFG, drift_sigma=(0.02, 0.02, 0.02)))  # w within 30 s
    plain = StateEstimator(MODEL, dataclasses.replace(CFG, disturbance=False))
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for k in range(1500):  # 30 s
        t = 0.02 * k
        z = x.copy()
        z[4:6] += (math.cos(x[3]) * wind[0] + math.sin(x[3]) * wind[1],
                   -math.sin(x[3]) * wind[0] + math.cos(x[3]) * wind[1])  # Rᵀ(ψ)·wind
        kf.update(z, t, hist)
        plain.update(z, t, hist)
        for _ in range(20):  # the truth: 1 ms RK4 steps of the true model, the wind on the position
            x = step_np(x, u, true, 1e-3, "rk4")
            x[0:3] += wind * 1e-3
    d, w = kf.input_disturbance, kf.drift_m_s
    np.testing.assert_allclose(d[[0, 1, 3]], 0.3 * u[[0, 1, 3]], atol=0.01)
    np.testing.assert_allclose(w[0:2], wind[0:2], atol=0.01)
    # vertical: the velocity over ground measures K·(u + d) + w on z, and no yaw turns w out of z,
    # so at a constant command only the sum is observable: K_z·d_z + w_z is the gain error's share
    kz = MODEL.gain[2]
    assert kz * d[2] + w[2] == pytest.approx(kz * 0.3 * u[2], abs=1e-3)
    assert kf.covariance.shape == (15, 15)
    np.testing.assert_array_equal(plain.input_disturbance, np.zeros(4))
    np.testing.assert_array_equal(plain.drift_m_s, np.zeros(3))
    # one second ahead under the same command: the augmented prediction is near the truth
    t_end = 0.02 * 1499
    ahead = kf.estimate_at(t_end + 1.0, hist)
    xt = x.copy()  # the truth at 30.0 s, 20 ms after the last sample
    for _ in range(1000 - 20):
        xt = step_np(xt, u, true, 1e-3, "rk4")
        xt[0:3] += wind * 1e-3
    assert np.linalg.norm(ahead[0:3] - xt[0:3]) < 0.01
    assert np.linalg.norm(plain.estimate_at(t_end + 1.0, hist)[0:3] - xt[0:3]) > 0.05


def test_the_command_sent_cancels_the_estimated_disturbance() -> None:
    """``command_to_send``: u − d − K⁻¹·Rᵀ(ψ)·w, clipped to ±u_max, and the state for the tick
    carries the velocity over ground (v + Rᵀw); without the disturbance states both are as before."""
    comp = DelayCompensator(MODEL, CFG)
    comp.observe(np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0]), 0.0)
    est = comp.filter._est
    assert est is not None
    est.x[8:12] = [0.1, -0.05, 0.02, 0.03]   # d
    est.x[12:15] = [0.2, 0.0, -0.1]          # w (ENU)
    psi = 0.5
    wb = np.array([math.cos(psi) * 0.2, -math.sin(psi) * 0.2, -0.1])
    u = np.array([0.3, 0.2, 0.0, 0.1])
    want = u - est.x[8:12]
    want[0:3] -= wb / np.asarray(MODEL.gain[0:3])
    np.testing.assert_allclose(comp.command_to_send(u, 1.0), want, atol=1e-12)
    assert comp.command_to_send(np.array([1.0, 0.0, 0.0, 0.0]), 1.0)[0] == pytest.approx(1.0 - 0.1 - wb[0])
    assert comp.command_to_send(np.array([-1.0, 0.0, 0.0, 0.0]), 1.0)[0] == -1.0  # clipped
    x, _ = comp.state_for_tick(0.0)
    np.testing.assert_allclose(x[4:7], wb, atol=1e-12)
    plain = DelayCompensator(MODEL, dataclasses.replace(CFG, disturbance=False))
    plain.observe(np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0]), 0.0)
    np.testing.assert_array_equal(plain.command_to_send(u, 1.0), u)


def test_disturbance_states_remove_the_steady_tracking_error_in_process() -> None:
    """The one loop over a 60 ms round trip (1 cm noise) on a line at 0.5 m/s with a 30 % gain
    error and a slow cross wind (0.22-0.3 m/s in the second half): with the disturbance states the
    second half's RMSE is below a quarter of the filter's without them (integral action), the
    input total variation not much larger, no fallbacks.  The drift's σ is 0.02 m/s per √s here,
    so that w follows a wind that changes over seconds (the default, 0.005, follows slower winds
    only: the vehicle EKF's own correlated error then moves it less).

    On the plain first-order vehicle (the simulated PX4's velocity integral off): that vehicle has
    no integral action of its own.  With PX4's integral (the default) the vehicle removes most of
    the steady error itself (without the disturbance states 0.0275 m, TV 7.4); the disturbance
    states must then not fight it: still better (0.0260 m, TV 6.2), if a little worse than on the
    plain vehicle (0.024 m)."""
    from mavguide.app.evaluate import LinkSpec, fly_linked
    from mavguide.config import from_dict

    data = {"reference": {"path": "line", "start_m": [0.0, 0.0, 1.5], "direction": [1.0, 0.0, 0.0],
                          "speed": 0.5, "duration_s": 16.0},
            "truth": {"gain_factor": 1.3, "noise": {"pos_m": 0.01, "vel_m_s": 0.02},
                      "gusts": [{"axis": "y", "start_s": 0.0, "duration_s": 24.0, "peak_m_s": 0.3}],
                      "initial_state": [0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0]}}
    link = LinkSpec(rtt_s=0.06)
    on_c, off_c = {"drift_sigma": [0.02, 0.02, 0.02]}, {"disturbance": False}
    plain = {"px4_vel_i_xy": 0.0, "px4_vel_i_z": 0.0}
    on = fly_linked(from_dict({**data, "compensation": on_c, "sim": plain}), link=link)
    off = fly_linked(from_dict({**data, "compensation": off_c, "sim": plain}), link=link)
    assert on["rmse_pos_m"] < 0.25 * off["rmse_pos_m"]  # measured 0.024 vs 0.117 m (ratio 0.21)
    assert on["u_total_variation"] < 1.6 * off["u_total_variation"]  # measured 6.3 vs 15.3
    assert on["fallback_steps"] == 0
    on_i = fly_linked(from_dict({**data, "compensation": on_c}), link=link)
    off_i = fly_linked(from_dict({**data, "compensation": off_c}), link=link)
    assert off_i["rmse_pos_m"] < 0.5 * off["rmse_pos_m"]  # PX4's own integral action
    assert on_i["rmse_pos_m"] < off_i["rmse_pos_m"]  # no fight: the daemon's states still help
    assert on_i["u_total_variation"] < off_i["u_total_variation"]
    assert on_i["fallback_steps"] == 0
