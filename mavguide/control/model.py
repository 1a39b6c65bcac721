"""The paper's vehicle model (1)–(3): kinematics η̇ = R(ψ) v_b and first-order lag v̇_b = S v_b + F u.

State x = [x, y, z, ψ, u, v, w, r] (ENU position m, yaw rad CCW from east, FLU body
velocities m/s, yaw rate rad/s); input u = [u_x, u_y, u_z, u_ψ] (velocity commands m/s,
yaw-rate command rad/s).  S = diag(−1/τ), F = diag(K/τ).

One source: :func:`dynamics` builds the CasADi expression from any array-like module
(``casadi`` or ``numpy``) so the NMPC and the simulator evaluate the very same formula.
Pure: no I/O.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import ModelParams  # the parameter record lives with the schema

__all__ = ["NU", "NX", "ModelParams", "casadi_dynamics", "casadi_step", "dynamics", "rotation", "step_np"]

NX = 8
NU = 4


def rotation(psi: Any, lib: Any = ca) -> Any:
    """R(ψ) of (1) as a 4×4 matrix of ``lib`` (casadi or numpy): body FLU -> inertial ENU."""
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
    """f(x, u) of (3) for ``lib`` in {casadi, numpy}; x (8,), u (4,) -> ẋ (8,)."""
    sd, fd = params.s_diag, params.f_diag
    eta_dot = _kinematics(x, lib)
    vb_dot = [sd[i] * x[4 + i] + fd[i] * u[i] for i in range(NU)]
    if lib is np:
        return np.array(eta_dot + vb_dot, dtype=float)
    return ca.vertcat(*eta_dot, *vb_dot)


def casadi_dynamics(params: ModelParams) -> ca.Function:
    """CasADi Function ``f(x[8], u[4]) -> xdot[8]`` (SX inside)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [dynamics(x, u, params, ca)], ["x", "u"], ["xdot"])


def casadi_step(params: ModelParams, dt_s: float, method: str = "euler") -> ca.Function:
    """Discrete map ``F(x, u) -> x_next`` over ``dt_s``: forward Euler (8b) or classic RK4."""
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
    """numpy twin of :func:`casadi_step`: one step of (3) with u held constant."""
    return _step_expr(np.asarray(x, float), np.asarray(u, float), params, dt_s, method, np)
