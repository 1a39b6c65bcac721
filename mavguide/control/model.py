"""The paper's vehicle model (1)–(3): kinematics η̇ = R(ψ) v_b and first-order lag v̇_b = S v_b + F u.

State x = [x, y, z, ψ, u, v, w, r] (ENU position m, yaw rad CCW from east, FLU body
velocities m/s, yaw rate rad/s); input u = [u_x, u_y, u_z, u_ψ] (velocity commands m/s,
yaw-rate command rad/s).  S = diag(−1/τ), F = diag(K/τ).

One source: :func:`dynamics` builds the CasADi expression from any array-like module
(``casadi`` or ``numpy``) so the NMPC and the simulator evaluate the very same formula.
Pure: no I/O.
"""

from __future__ import annotations

import functools
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import ModelParams  # the parameter record lives with the schema

__all__ = ["NU", "NX", "ModelParams", "casadi_dynamics", "casadi_step", "dynamics", "rotation", "step_np"]

NX = 8
NU = 4


def rotation(psi: Any, lib: Any = ca) -> Any:
    """R(ψ) of (1): body FLU (heading frame) -> inertial ENU.

    Parameters
    ----------
    psi : float or casadi.SX
        ψ (rad), counter-clockwise from east.
    lib : module, optional
        ``casadi`` (default) or ``numpy``: the type of the result.

    Returns
    -------
    casadi.SX or ndarray, shape (4, 4)
        [[cosψ, −sinψ, 0, 0], [sinψ, cosψ, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]].
    """
    c, s = lib.cos(psi), lib.sin(psi)
    if lib is np:
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    return ca.vertcat(
        ca.horzcat(c, -s, 0, 0),
        ca.horzcat(s, c, 0, 0),
        ca.horzcat(0, 0, 1, 0),
        ca.horzcat(0, 0, 0, 1),
    )


def _kinematics(x: Any, lib: Any) -> list[Any]:
    psi, u, v = x[3], x[4], x[5]
    c, s = lib.cos(psi), lib.sin(psi)
    return [c * u - s * v, s * u + c * v, x[6], x[7]]


def dynamics(x: Any, u: Any, params: ModelParams, lib: Any = ca) -> Any:
    """f(x, u) of (3): η̇ = R(ψ) v_b, v̇_b = S v_b + F u, with S = diag(−1/τ), F = diag(K/τ).

    One formula for the NMPC (CasADi) and the simulator, the filter and the diagnostics (numpy).

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad), FLU velocity (m/s), yaw rate (rad/s).
    u : array_like or casadi.SX, shape (4,)
        [u_x, u_y, u_z, u_ψ]: FLU velocity command (m/s) and yaw-rate command (rad/s).
    params : ModelParams
        K (``gain``) and τ (``tau_s``, s) per axis.
    lib : module, optional
        ``casadi`` (default) or ``numpy``.

    Returns
    -------
    casadi.SX or ndarray, shape (8,)
        ẋ in the same units per second.
    """
    if lib is np:  # the simulator's RK4 calls this ~16 times per 10 ms step: no per-call lists
        sd, fd = _diagonals(params.gain, params.tau_s)
        xa = np.asarray(x, dtype=float)
        ua = np.asarray(u, dtype=float)
        c, s = np.cos(xa[3]), np.sin(xa[3])
        out = np.empty(NX)
        out[0] = c * xa[4] - s * xa[5]
        out[1] = s * xa[4] + c * xa[5]
        out[2] = xa[6]
        out[3] = xa[7]
        out[4:8] = sd * xa[4:8] + fd * ua[0:4]
        return out
    sd, fd = params.s_diag, params.f_diag
    eta_dot = _kinematics(x, lib)
    vb_dot = [sd[i] * x[4 + i] + fd[i] * u[i] for i in range(NU)]
    return ca.vertcat(*eta_dot, *vb_dot)


@functools.lru_cache(maxsize=64)
def _diagonals(gain: tuple[float, ...], tau_s: tuple[float, ...]
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(S's diagonal −1/τ, F's K/τ) (1/s) of a model, computed once per (K, τ) (read-only)."""
    sd = -1.0 / np.asarray(tau_s, dtype=float)
    fd = np.asarray(gain, dtype=float) / np.asarray(tau_s, dtype=float)
    sd.setflags(write=False)
    fd.setflags(write=False)
    return sd, fd


def casadi_dynamics(params: ModelParams) -> ca.Function:
    """f of (3) as a CasADi Function ``f(x[8], u[4]) -> xdot[8]`` (SX inside; see :func:`dynamics`).

    Parameters
    ----------
    params : ModelParams
        K and τ (s) per axis.
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [dynamics(x, u, params, ca)], ["x", "u"], ["xdot"])


def casadi_step(params: ModelParams, dt_s: float, method: str = "euler") -> ca.Function:
    """The discrete map ``F(x[8], u[4]) -> xn[8]`` over one step, u held constant.

    Parameters
    ----------
    params : ModelParams
        K and τ (s) per axis.
    dt_s : float
        Step δ (s).
    method : {"euler", "rk4"}, optional
        Forward Euler, as the paper's (8b) (default), or classic RK4.

    Returns
    -------
    casadi.Function
        x_{k+1} = F(x_k, u_k), ENU/FLU, SI units.

    Raises
    ------
    ValueError
        For an unknown ``method``.
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("F", [x, u], [_step_expr(x, u, params, dt_s, method, ca)], ["x", "u"], ["xn"])


def _step_expr(x: Any, u: Any, params: ModelParams, dt_s: float, method: str, lib: Any) -> Any:
    f = dynamics
    if method == "euler":
        return x + dt_s * f(x, u, params, lib)
    if method == "rk4":
        k1 = f(x, u, params, lib)
        k2 = f(x + 0.5 * dt_s * k1, u, params, lib)
        k3 = f(x + 0.5 * dt_s * k2, u, params, lib)
        k4 = f(x + dt_s * k3, u, params, lib)
        return x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    raise ValueError(f"unknown integrator {method!r}; expected 'euler' or 'rk4'")


def step_np(
    x: ArrayLike, u: ArrayLike, params: ModelParams, dt_s: float, method: str = "rk4"
) -> NDArray[np.float64]:
    """numpy twin of :func:`casadi_step`: one step of (3) with u held constant.

    Parameters
    ----------
    x : array_like, shape (8,)
        State, ENU/FLU, SI units.
    u : array_like, shape (4,)
        Command, FLU (m/s) and yaw rate (rad/s).
    params : ModelParams
        K and τ (s) per axis.
    dt_s : float
        Step (s).
    method : {"rk4", "euler"}, optional
        Classic RK4 (default) or forward Euler.

    Returns
    -------
    ndarray, shape (8,)
        The state after ``dt_s``.
    """
    return _step_expr(np.asarray(x, float), np.asarray(u, float), params, dt_s, method, np)
