"""The model (1)–(3): hand formula, discretisations, numpy twin vs CasADi, steady state K·u."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.control.model import (
    ModelParams,
    casadi_dynamics,
    casadi_step,
    dynamics,
    rotation,
    step_np,
)

SETTINGS = settings(max_examples=50, deadline=None)
num = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False)
states = st.lists(num, min_size=8, max_size=8).map(np.array)
inputs = st.lists(num, min_size=4, max_size=4).map(np.array)
pos = st.floats(min_value=0.1, max_value=3.0)
params_st = st.builds(
    lambda k, t: ModelParams(gain=tuple(k), tau_s=tuple(t)),
    st.lists(pos, min_size=4, max_size=4),
    st.lists(pos, min_size=4, max_size=4),
)

P = ModelParams(gain=(1.1, 0.9, 1.227, 0.8), tau_s=(0.5, 0.4, 0.337, 0.2))


def hand_f(x: np.ndarray, u: np.ndarray, p: ModelParams) -> np.ndarray:
    """(3) written out term by term from the paper."""
    _, _, _, psi, vu, vv, vw, r = x
    kx, ky, kz, kp = p.gain
    tx, ty, tz, tp = p.tau_s
    return np.array([
        math.cos(psi) * vu - math.sin(psi) * vv,
        math.sin(psi) * vu + math.cos(psi) * vv,
        vw,
        r,
        -vu / tx + kx / tx * u[0],
        -vv / ty + ky / ty * u[1],
        -vw / tz + kz / tz * u[2],
        -r / tp + kp / tp * u[3],
    ])


def test_defaults_are_documented_placeholders() -> None:
    p = ModelParams()
    assert p.gain == (1.0, 1.0, 1.227, 1.0)
    assert p.tau_s == (0.5, 0.5, 0.337, 0.2)
    np.testing.assert_allclose(p.s_diag, [-2.0, -2.0, -1 / 0.337, -5.0])
    np.testing.assert_allclose(p.f_diag, [2.0, 2.0, 1.227 / 0.337, 5.0])


def test_scaled_gain() -> None:
    q = P.scaled_gain(1.3)
    np.testing.assert_allclose(q.gain, np.array(P.gain) * 1.3)
    assert q.tau_s == P.tau_s


def test_rotation_matrix_is_paper_r() -> None:
    r = rotation(math.pi / 2, np)
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], atol=1e-15)  # forward -> north
    np.testing.assert_allclose(r @ [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], atol=1e-15)  # left -> west
    rc = np.asarray(ca.DM(rotation(0.7, ca)))
    np.testing.assert_allclose(rc, rotation(0.7, np), atol=1e-15)
    np.testing.assert_allclose(rotation(0.7, np).T @ rotation(0.7, np), np.eye(4), atol=1e-15)


def test_dynamics_known_point() -> None:
    x = np.array([1.0, 2.0, 3.0, math.pi / 2, 1.0, 0.5, -0.2, 0.3])
    u = np.array([0.5, -1.0, 0.2, 0.1])
    xd = dynamics(x, u, P, np)
    # facing north: forward 1 m/s -> +y, left 0.5 m/s -> −x
    np.testing.assert_allclose(xd[:4], [-0.5, 1.0, -0.2, 0.3], atol=1e-15)
    expected = [(-1.0 + 1.1 * 0.5) / 0.5, (-0.5 - 0.9) / 0.4,
                (0.2 + 1.227 * 0.2) / 0.337, (-0.3 + 0.08) / 0.2]
    np.testing.assert_allclose(xd[4:], expected)


@SETTINGS
@given(states, inputs, params_st)
def test_dynamics_equals_hand_formula(x: np.ndarray, u: np.ndarray, p: ModelParams) -> None:
    np.testing.assert_allclose(dynamics(x, u, p, np), hand_f(x, u, p), rtol=1e-12, atol=1e-12)


@SETTINGS
@given(states, inputs, params_st)
def test_numpy_twin_equals_casadi(x: np.ndarray, u: np.ndarray, p: ModelParams) -> None:
    f = casadi_dynamics(p)
    np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), dynamics(x, u, p, np), rtol=1e-13, atol=1e-13)
    for method in ("euler", "rk4"):
        step = casadi_step(p, 0.1, method)
        np.testing.assert_allclose(
            np.asarray(step(x, u)).ravel(), step_np(x, u, p, 0.1, method), rtol=1e-13, atol=1e-13
        )


@SETTINGS
@given(states, inputs)
def test_euler_step_is_8b(x: np.ndarray, u: np.ndarray) -> None:
    expected = x + 0.1 * hand_f(x, u, P)
    np.testing.assert_allclose(step_np(x, u, P, 0.1, "euler"), expected, rtol=1e-13, atol=1e-13)


@SETTINGS
@given(states, inputs)
def test_rk4_step_by_hand(x: np.ndarray, u: np.ndarray) -> None:
    dt = 0.05
    k1 = hand_f(x, u, P)
    k2 = hand_f(x + dt / 2 * k1, u, P)
    k3 = hand_f(x + dt / 2 * k2, u, P)
    k4 = hand_f(x + dt * k3, u, P)
    np.testing.assert_allclose(
        step_np(x, u, P, dt, "rk4"), x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), rtol=1e-12, atol=1e-12
    )


def test_velocity_response_is_first_order_lag() -> None:
    """v(t) = K·u·(1 − e^{−t/τ}) from rest: RK4 is 4th-order accurate, Euler 1st-order."""
    u = np.array([0.8, -0.6, 0.5, 0.4])
    t_end = 1.0
    exact = np.array(P.gain) * u * (1.0 - np.exp(-t_end / np.array(P.tau_s)))
    errs = {}
    for method in ("euler", "rk4"):
        for n in (50, 100):
            x = np.zeros(8)
            for _ in range(n):
                x = step_np(x, u, P, t_end / n, method)
            errs[method, n] = float(np.max(np.abs(x[4:] - exact)))
    assert errs["rk4", 100] < 1e-8
    # halving the step: error / 2 (Euler), error / 16 (RK4)
    assert errs["euler", 50] / errs["euler", 100] == pytest.approx(2.0, rel=0.05)
    assert errs["rk4", 50] / errs["rk4", 100] == pytest.approx(16.0, rel=0.1)


@SETTINGS
@given(inputs, params_st)
def test_steady_state_velocity_is_gain_times_input(u: np.ndarray, p: ModelParams) -> None:
    """v̇_b = 0 exactly at v_b = K·u (−F/S = K), whatever the pose."""
    vss = np.array(p.gain) * u
    x = np.concatenate([[0.3, -0.2, 1.0, 0.4], vss])
    assert np.max(np.abs(dynamics(x, u, p, np)[4:])) <= 1e-12 * (1.0 + np.max(np.abs(vss)) / min(p.tau_s))


def test_integration_converges_to_steady_state() -> None:
    u = np.array([0.9, -0.4, 0.6, -1.0])
    x = np.zeros(8)
    for _ in range(300):  # 15 s = 30 τ_max
        x = step_np(x, u, P, 0.05, "rk4")
    np.testing.assert_allclose(x[4:], np.array(P.gain) * u, atol=1e-9)


def test_straight_flight_kinematics() -> None:
    """Constant forward speed at heading ψ moves along (cos ψ, sin ψ); yaw rate integrates."""
    psi = 2.5
    x = np.array([0.0, 0.0, 0.0, psi, 0.7, 0.0, 0.0, 0.0])
    u = np.array([0.7, 0.0, 0.0, 0.0])  # K_x = 1.1 would change speed, so use unit gain
    p = ModelParams(gain=(1.0, 1.0, 1.0, 1.0), tau_s=P.tau_s)
    for _ in range(10):
        x = step_np(x, u, p, 0.1, "rk4")
    np.testing.assert_allclose(x[:2], [0.7 * math.cos(psi), 0.7 * math.sin(psi)], atol=1e-12)
    assert x[3] == pytest.approx(psi)


def test_unknown_integrator() -> None:
    with pytest.raises(ValueError, match="unknown integrator"):
        step_np(np.zeros(8), np.zeros(4), P, 0.1, "midpoint")
