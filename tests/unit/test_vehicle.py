"""The simulator's truth model: same physics as the controller's model, gust (30), noise, ground."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.config import Gust, NoiseSpec, TruthConfig
from mavguide.control.model import ModelParams, step_np
from mavguide_sim.vehicle import TruthVehicle, gust_velocity, noise_sigma

SETTINGS = settings(max_examples=50, deadline=None)
MODEL = ModelParams(gain=(1.0, 0.9, 1.227, 1.1), tau_s=(0.5, 0.4, 0.337, 0.2))
num = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)
states = st.lists(num, min_size=8, max_size=8).map(np.array)
inputs = st.lists(num, min_size=4, max_size=4).map(np.array)


def _same_state(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    """Equal states, yaw compared modulo 2π (the vehicle keeps yaw bounded)."""
    np.testing.assert_allclose(np.delete(a, 3), np.delete(b, 3), atol=tol, rtol=0)
    assert abs(math.remainder(a[3] - b[3], 2 * math.pi)) <= tol


@SETTINGS
@given(states, inputs, st.integers(min_value=1, max_value=12))
def test_nominal_truth_matches_model_rk4(x0: np.ndarray, u: np.ndarray, substeps: int) -> None:
    """Gain factor 1, no gusts, no noise: one step of δ with n sub-steps = n RK4 steps of δ/n of the model."""
    params = TruthConfig(gain_factor=1.0).params(MODEL)
    assert params == MODEL
    veh = TruthVehicle(params, x0, substeps=substeps)
    dt = 0.1
    expected = x0.copy()
    for _ in range(substeps):
        expected = step_np(expected, u, MODEL, dt / substeps, "rk4")
    veh.step(u, dt)
    _same_state(veh.state, expected, 1e-12)
    assert veh.t_s == pytest.approx(dt)
    np.testing.assert_array_equal(veh.measure(), veh.state)  # no noise: exact measurement


def test_multi_step_trajectory_matches_model() -> None:
    x = np.array([0.0, 0.0, 1.0, 3.0, 0.2, 0.0, 0.0, 0.4])
    veh = TruthVehicle(MODEL, x, substeps=4)
    for k in range(100):
        u = np.array([math.sin(0.1 * k), 0.3, -0.2, 0.8])
        for _ in range(4):
            x = step_np(x, u, MODEL, 0.025, "rk4")
        veh.step(u, 0.1)
    _same_state(veh.state, x, 1e-9)
    assert -math.pi <= veh.state[3] <= math.pi  # yaw kept bounded, physics unchanged
    assert veh.t_s == pytest.approx(10.0)


def test_gain_error_is_applied() -> None:
    truth = TruthConfig(gain_factor=1.3).params(MODEL)
    np.testing.assert_allclose(truth.gain, 1.3 * np.array(MODEL.gain))
    assert truth.tau_s == MODEL.tau_s
    own_tau = TruthConfig(gain_factor=1.0, tau_s=(0.6, 0.6, 0.4, 0.3)).params(MODEL)
    assert own_tau.tau_s == (0.6, 0.6, 0.4, 0.3)
    # steady state velocity is the *true* K·u
    veh = TruthVehicle(truth, np.zeros(8), substeps=8)
    for _ in range(200):
        veh.step([0.5, 0.5, 0.5, 0.5], 0.1)
    np.testing.assert_allclose(veh.state[4:], 0.5 * 1.3 * np.array(MODEL.gain), atol=1e-9)


# ----------------------------------------------------------------------------- gust (30)


def test_gust_shape_eq30() -> None:
    g = Gust(axis="y", start_s=5.0, duration_s=3.0, peak_m_s=0.2)
    assert gust_velocity([g], 6.5)[1] == pytest.approx(0.2, rel=1e-15)  # peak at t₁ + t_p/2 is V_max
    for t in (0.0, 4.999, 5.0, 8.0, 8.001, 100.0):  # zero outside (t₁, t₁ + t_p)
        np.testing.assert_array_equal(gust_velocity([g], t), [0.0, 0.0, 0.0])
    for t in np.linspace(5.01, 7.99, 37):
        expected = 0.1 * (1.0 - math.cos(2 * math.pi * (t - 5.0) / 3.0))
        w = gust_velocity([g], float(t))
        assert w[1] == pytest.approx(expected, rel=1e-12)
        assert w[0] == 0.0
        assert w[2] == 0.0
    # symmetric about the peak
    assert gust_velocity([g], 5.7)[1] == pytest.approx(gust_velocity([g], 7.3)[1], rel=1e-12)


def test_gusts_add_and_pick_their_axis() -> None:
    gusts = [Gust(axis="x", start_s=0.0, duration_s=2.0, peak_m_s=1.0),
             Gust(axis="x", start_s=0.5, duration_s=1.0, peak_m_s=-0.5),
             Gust(axis="z", start_s=0.0, duration_s=4.0, peak_m_s=0.3)]
    w = gust_velocity(gusts, 1.0)
    np.testing.assert_allclose(w, [1.0 - 0.5, 0.0, 0.15], atol=1e-15)


def test_gust_moves_vehicle_by_its_integral() -> None:
    """Wind adds to η̇: at rest with zero command the displacement is ∫ d_wind dt = V_max·t_p/2."""
    g = Gust(axis="y", start_s=1.0, duration_s=3.0, peak_m_s=0.2)
    veh = TruthVehicle(MODEL, np.zeros(8), gusts=[g], substeps=10)
    for _ in range(60):
        veh.step(np.zeros(4), 0.1)
    s = veh.state
    assert s[1] == pytest.approx(0.2 * 3.0 / 2.0, rel=1e-6)
    assert s[0] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(s[4:], 0.0, atol=1e-15)  # the wind does not enter the body velocities


# ----------------------------------------------------------------------------- noise


def test_same_seed_same_measurements() -> None:
    noise = NoiseSpec(pos_m=0.05, vel_m_s=0.02, yaw_rad=0.01, yaw_rate_rad_s=0.03)
    x0 = np.array([1.0, 2.0, 3.0, 0.5, 0.1, 0.0, 0.0, 0.0])

    def run(seed: int) -> np.ndarray:
        veh = TruthVehicle(MODEL, x0, noise=noise, seed=seed)
        out = []
        for k in range(20):
            veh.step([0.3, 0.1 * k, 0.0, 0.2], 0.1)
            out.append(veh.measure())
        return np.array(out)

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_noise_statistics_and_truth_untouched() -> None:
    noise = NoiseSpec(pos_m=0.05, vel_m_s=0.02, yaw_rad=0.01, yaw_rate_rad_s=0.0)
    x0 = np.array([1.0, 2.0, 3.0, 0.5, 0.1, 0.0, 0.0, 0.0])
    veh = TruthVehicle(MODEL, x0, noise=noise, seed=3)
    m = np.array([veh.measure() for _ in range(4000)])
    np.testing.assert_array_equal(veh.state, x0)  # measuring never changes the truth
    sigma = noise_sigma(noise)
    np.testing.assert_array_equal(sigma, [0.05, 0.05, 0.05, 0.01, 0.02, 0.02, 0.02, 0.0])
    err = m - x0
    # sample std within 5 standard errors (σ/√(2n) ≈ 1.1 % of σ); exact zero where σ = 0
    np.testing.assert_allclose(err[:, :7].std(axis=0), sigma[:7], rtol=0.06)
    assert np.all(err[:, 7] == 0.0)
    assert np.all(np.abs(err[:, :7].mean(axis=0)) < 5 * sigma[:7] / math.sqrt(4000))


# ----------------------------------------------------------------------------- ground


def test_ground_clamp() -> None:
    """With ground=True the vehicle cannot sink below z = 0; it can take off again."""
    veh = TruthVehicle(MODEL, np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0, -0.5, 0.0]), ground=True)
    for _ in range(30):
        veh.step([0.0, 0.0, -1.0, 0.0], 0.1)
        assert veh.state[2] >= 0.0
    assert veh.state[2] == 0.0
    assert veh.state[6] >= 0.0
    assert veh.landed
    for _ in range(20):
        veh.step([0.0, 0.0, 1.0, 0.0], 0.1)
    assert veh.state[2] > 0.5
    assert not veh.landed


def test_no_ground_falls_through() -> None:
    veh = TruthVehicle(MODEL, np.zeros(8), ground=False)
    veh.step([0.0, 0.0, -1.0, 0.0], 1.0)
    assert veh.state[2] < 0.0
    assert not veh.landed


def test_initial_state_below_ground_is_lifted() -> None:
    veh = TruthVehicle(MODEL, np.array([0.0, 0.0, -1.0, 0, 0, 0, 0, 0]), ground=True)
    assert veh.state[2] == 0.0


def test_rejects_non_finite_input() -> None:
    veh = TruthVehicle(MODEL, np.zeros(8))
    with pytest.raises(ValueError, match="finite"):
        veh.step([math.nan, 0.0, 0.0, 0.0], 0.1)
    with pytest.raises(ValueError, match="finite"):
        TruthVehicle(MODEL, np.full(8, math.inf))
    with pytest.raises(ValueError, match="substeps"):
        TruthVehicle(MODEL, np.zeros(8), substeps=0)
    veh.step([1.0, 0.0, 0.0, 0.0], 0.0)  # a zero step is a no-op
    np.testing.assert_array_equal(veh.state, np.zeros(8))
    assert veh.t_s == 0.0


def test_actuation_delay_is_exact_not_rounded_up_to_the_step() -> None:
    """δ = 0.1 s steps, a 40 ms delay, a new command every step: the vehicle flies exactly the
    undelayed response to the same commands shifted by 40 ms (a reference stepped at 10 ms);
    rounding the delay up to the step (the old FIFO) would shift them by 100 ms."""
    d, dt = 0.04, 0.1
    x0 = np.array([0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    cmds = [np.array([math.sin(0.7 * k), 0.5, -0.3 * (k % 2), 0.8 * math.cos(k)]) for k in range(20)]
    veh = TruthVehicle(MODEL, x0, substeps=5, actuation_delay_s=d)
    ref = TruthVehicle(MODEL, x0, substeps=1)
    for k, u in enumerate(cmds):
        veh.step(u, dt)
        for j in range(10):  # over [k·δ + j·10 ms, …): the command given last at or before t − d
            t = k * dt + j * 0.01
            i = math.floor((t - d) / dt + 1e-9)
            ref.step(cmds[i] if i >= 0 else np.zeros(4), 0.01)
        _same_state(veh.state, ref.state, 1e-6)
        assert veh.t_s == pytest.approx((k + 1) * dt, abs=1e-12)
    assert np.linalg.norm(veh.state[4:8]) > 0.3  # it did move


def test_actuation_delay_on_a_step_boundary_splits_nothing() -> None:
    """A delay that is a whole number of steps (the simulator: 40 ms at 100 Hz) is a pure shift
    by steps, bit for bit: the k-th state is the undelayed vehicle's (k − 4)-th."""
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    cmds = [np.array([0.5 * math.sin(0.3 * k), 0.2, 0.1, 0.4]) for k in range(60)]
    veh = TruthVehicle(MODEL, x0, actuation_delay_s=0.04)
    ref = TruthVehicle(MODEL, x0)
    ref_states = [ref.state]
    for u in [np.zeros(4)] * 4 + cmds[:-4]:
        ref.step(u, 0.01)
        ref_states.append(ref.state)
    for k, u in enumerate(cmds):
        veh.step(u, 0.01)
        _same_state(veh.state, ref_states[k + 1], 1e-12)


def test_the_float_integration_is_the_numpy_form_to_the_bit() -> None:
    """The vehicle integrates (3) on plain floats; the numpy form through ``dynamics`` is the
    reference: the same states to the last bit, with gusts on two axes (overlapping), the ground
    plane and an actuation delay that splits steps."""
    rng = np.random.default_rng(7)
    gusts = [Gust(axis="y", start_s=0.3, duration_s=1.0, peak_m_s=0.4),
             Gust(axis="x", start_s=0.5, duration_s=2.0, peak_m_s=-0.2)]
    truth = MODEL.scaled_gain(1.3)
    for trial in range(6):
        x0 = rng.normal(size=8)
        x0[2] = abs(x0[2]) * (trial % 2)
        kw = {"gusts": gusts, "ground": trial % 3 == 0, "actuation_delay_s": 0.013 * (trial % 2)}
        fast, ref = TruthVehicle(truth, x0, **kw), TruthVehicle(truth, x0, **kw)
        ref._integrate = ref._integrate_array  # type: ignore[method-assign]
        for _ in range(300):
            u = rng.uniform(-1.0, 1.0, 4)
            fast.step(u, 0.01)
            ref.step(u, 0.01)
            assert np.array_equal(fast.state, ref.state)
            assert fast.t_s == ref.t_s
