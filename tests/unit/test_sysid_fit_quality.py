"""Whether the first-order model fits (mavguide.control.sysid): the residual against the
measurement's noise floor, and what is fitted instead when it does not; on synthetic data of known
structure and on the simulator's PX4 (first-order) and ArduCopter (shaped GUIDED) vehicles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mavguide.config import Config
from mavguide.control.sysid import AxisData, fit_axis, noise_floor, simulate, simulate_accel_limited
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.simulation import Simulation, TruthRow

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)


def _commands(amp: float = 0.5, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The identification flight's excitation at 10 Hz: a doublet, then a 0.2 -> 1.5 Hz chirp."""
    t = np.arange(0.0, 24.0, dt)
    c = np.where(t < 2, amp, np.where(t < 4, -amp, 0.0))
    ch = (t >= 6) & (t < 20)
    tc = t[ch] - 6.0
    c[ch] = amp * np.sin(2 * np.pi * (0.2 * tc + 0.5 * (1.3 / 14.0) * tc**2))
    return t, c


def test_noise_floor_of_white_noise_on_a_smooth_response() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, 0.02)
    y = np.sin(2 * np.pi * 0.5 * t) + rng.normal(0.0, 0.03, t.size)
    assert noise_floor([y]) == pytest.approx(0.03, rel=0.05)
    assert np.isnan(noise_floor([y[:5]]))


def test_first_order_data_is_judged_to_fit() -> None:
    rng = np.random.default_rng(7)
    tc, c = _commands()
    tm = np.arange(0.0, 24.0, 1 / 30) + 0.011
    y = simulate(tc, c, tm, gain=1.3, tau_s=0.5, delay_s=0.03) + rng.normal(0.0, 0.03, tm.size)
    f = fit_axis(AxisData.build("x", tc, c, tm, y))
    assert f.first_order_fits
    assert f.alternative is None
    assert f.noise_rms == pytest.approx(0.03, rel=0.15)
    assert f.model_error_rms < 0.1 * float(np.std(f.measured))
    assert f.ok
    assert f.as_dict()["first_order_fits"] is True


def test_acceleration_limited_data_is_not_first_order_and_the_limit_is_found() -> None:
    """A vehicle that limits its acceleration to 1 m/s²: the first-order fit leaves a structured
    residual well above the noise; the acceleration-limited model fits and finds the limit."""
    rng = np.random.default_rng(3)
    tc, c = _commands(amp=0.8)
    tm = np.arange(0.0, 24.0, 0.02)
    y = simulate_accel_limited(tc, c, tm, gain=1.0, tau_s=0.3, delay_s=0.05, accel_max=1.0)
    y = y + rng.normal(0.0, 0.02, tm.size)
    f = fit_axis(AxisData.build("z", tc, c, tm, y))
    assert not f.first_order_fits
    assert f.model_error_rms > 2 * f.noise_rms
    alt = f.alternative
    assert alt is not None
    assert alt.fits
    assert alt.accel_max == pytest.approx(1.0, rel=0.1)
    assert alt.gain == pytest.approx(1.0, rel=0.05)
    assert alt.r2 > f.r2
    assert alt.residual_rms == pytest.approx(0.02, rel=0.2)
    (w,) = [w for w in f.warnings if "does not fit" in w]
    assert f"R² {f.r2:.3f}" in w
    assert "a_max" in w
    assert "WPNAV_ACCEL_Z" in w
    assert f.as_dict()["alternative"]["accel_max"] == pytest.approx(alt.accel_max)


def _sp(u: np.ndarray) -> object:
    """A BODY_NED velocity setpoint (mask 1479) for the heading-frame FLU command u (4,)."""
    (o,) = RX.feed(GCS.encode(m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 8, 1479, 0, 0, 0, float(u[0]), -float(u[1]), -float(u[2]), 0, 0, 0, 0, -float(u[3]))))
    return o


def _fly_excitation(flavour: str, axis: int, **sim_kw: float) -> AxisData:
    """The excitation on one axis, 10 Hz setpoints, through the simulator (hovering, in OFFBOARD /
    GUIDED); the response is the truth's heading-frame velocity at 50 Hz with 3 cm/s noise."""
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, autopilot=flavour, start_on_ground=False, ekf_noise_pos_m=0.0,
                                     **sim_kw),
        truth=dataclasses.replace(cfg.truth, initial_state=(0, 0, 3.0, 0, 0, 0, 0, 0)))
    sim = Simulation(cfg, now=0.0)
    rows: list[TruthRow] = []
    sim.on_row = rows.append
    zero = np.zeros(4)
    for k in range(1, 6):
        sim.receive(_sp(zero), 0.1 * k)
        sim.advance(0.1 * k)
    (ack, *_) = sim.autopilot.handle(RX.feed(GCS.encode(m.MAVLink_command_long_message(
        1, 1, 176, 0, 1, 4 if flavour == "ardupilot" else 6, 0, 0, 0, 0, 0)))[0], 0.5)
    assert ack.msg.result == m.MAV_RESULT_ACCEPTED
    tc, c = _commands()
    t0 = 1.0
    for tk, ck in zip(tc, c, strict=True):
        u = zero.copy()
        u[axis] = ck
        sim.receive(_sp(u), t0 + tk)
        sim.advance(t0 + tk)
    sim.advance(t0 + 24.0)
    t = np.array([r.t_s for r in rows])
    x = np.array([r.state for r in rows])
    keep = (np.round(t / 0.02) * 0.02 == np.round(t, 6)) & (t >= t0)  # 50 Hz
    rng = np.random.default_rng(5)
    meas = x[keep, 4 + axis] + rng.normal(0.0, 0.03, int(keep.sum()))
    return AxisData.build("xyz"[axis], tc + t0, c, t[keep], meas)


@pytest.mark.parametrize("axis", [0, 2])
def test_the_simulators_px4_fits_first_order_and_its_arducopter_does_not(axis: int) -> None:
    # PX4 on the plain first-order model (its velocity integral off: the next test has it on)
    px4 = fit_axis(_fly_excitation("px4", axis, px4_vel_i_xy=0.0, px4_vel_i_z=0.0))
    ardu = fit_axis(_fly_excitation("ardupilot", axis))
    assert px4.first_order_fits, px4.warnings
    assert px4.gain == pytest.approx(Config().truth.params(Config().model).gain[axis], rel=0.03)
    assert not ardu.first_order_fits
    assert ardu.model_error_rms > 0.1 * float(np.std(ardu.measured))
    assert ardu.alternative is not None
    assert any("does not fit" in w and "R²" in w and "residual RMS" in w for w in ardu.warnings)
    # the position controller flies the commanded velocity's integral: no 30 % gain error
    assert ardu.gain == pytest.approx(1.0, abs=0.1)



def test_px4s_velocity_integral_hides_the_truths_first_order_gain_from_identify() -> None:
    """With PX4's velocity integral (the default, sim/px4.py VelocityIntegrator) the vehicle the
    excitation flies is the closed loop, not the truth's first-order K, τ: vertically (I/P 0.5/s,
    within the excitation's band) the first-order model no longer fits; horizontally (0.22/s) it
    still fits, with a gain that is not the truth's."""
    true_k = Config().truth.params(Config().model).gain
    z = fit_axis(_fly_excitation("px4", 2))
    assert not z.first_order_fits
    assert any("does not fit" in w for w in z.warnings)
    x = fit_axis(_fly_excitation("px4", 0))
    assert x.first_order_fits, x.warnings
    assert abs(x.gain - true_k[0]) > 0.05 * true_k[0]
