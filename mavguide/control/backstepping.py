"""The Lyapunov-based backstepping law (LBSC) of section 4: h(x) (17)–(18), V (14), V̇ (19), bound (23).

Errors: z₁ = η_r − η (yaw component wrapped to (−π, π]), z₂ = η̇_r − R(ψ)v_b + α₁z₁ (11),
with η̇_r = R(ψ_r) v_br.  μ = η̈_r − Ṙ(ψ)v_b + (α₁ + α₂)z₂ + (1 − α₁²)z₁ (18) and
h(x) = F⁻¹(−S v_b + Rᵀ(ψ) μ) (17), which gives V̇ = −α₁‖z₁‖² − α₂‖z₂‖² (16).

Every function takes ``lib`` (numpy or casadi) so the NMPC's contraction constraint (7e)
and the numeric fallback are the same formula.  ENU/FLU frame.  Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.control.model import ModelParams

__all__ = [
    "FeasibilityReport",
    "contraction",
    "errors",
    "feasibility_bound",
    "h",
    "lyapunov",
    "lyapunov_rate",
]


def _wrap(a: Any, lib: Any) -> Any:
    return lib.arctan2(lib.sin(a), lib.cos(a)) if lib is np else ca.atan2(ca.sin(a), ca.cos(a))


def _vec(items: list[Any], lib: Any) -> Any:
    return np.array(items, dtype=float) if lib is np else ca.vertcat(*items)


def _rot(psi: Any, v: Any, lib: Any) -> list[Any]:
    """R(ψ) applied to a 4-vector (as a list)."""
    c, s = lib.cos(psi), lib.sin(psi)
    return [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2], v[3]]


def _rot_t(psi: Any, v: Any, lib: Any) -> list[Any]:
    """Rᵀ(ψ) applied to a 4-vector (as a list)."""
    c, s = lib.cos(psi), lib.sin(psi)
    return [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2], v[3]]


def errors(x: Any, xr: Any, acc: Any, alpha1: float, alpha2: float, lib: Any = np) -> tuple[Any, Any, Any]:
    """(z₁, z₂, μ) of (9), (11), (18) for state ``x`` (8,), reference ``xr`` (8,), η̈_r ``acc`` (4,)."""
    psi = x[3]
    z1 = _vec([xr[0] - x[0], xr[1] - x[1], xr[2] - x[2], _wrap(xr[3] - psi, lib)], lib)
    eta_r_dot = _rot(xr[3], [xr[4], xr[5], xr[6], xr[7]], lib)
    eta_dot = _rot(psi, [x[4], x[5], x[6], x[7]], lib)
    z2 = _vec([eta_r_dot[i] - eta_dot[i] + alpha1 * z1[i] for i in range(4)], lib)
    c, s = lib.cos(psi), lib.sin(psi)
    u, v, r = x[4], x[5], x[7]
    rdot_vb = [r * (-s * u - c * v), r * (c * u - s * v), 0.0, 0.0]  # Ṙ(ψ) v_b
    mu = _vec(
        [acc[i] - rdot_vb[i] + (alpha1 + alpha2) * z2[i] + (1.0 - alpha1**2) * z1[i] for i in range(4)],
        lib,
    )
    return z1, z2, mu


def h(x: Any, xr: Any, acc: Any, params: ModelParams, alpha1: float, alpha2: float, lib: Any = np) -> Any:
    """The backstepping law (17): h(x) = F⁻¹(−S v_b + Rᵀ(ψ) μ), unsaturated, (4,)."""
    _, _, mu = errors(x, xr, acc, alpha1, alpha2, lib)
    rt_mu = _rot_t(x[3], mu, lib)
    sd, fd = params.s_diag, params.f_diag
    return _vec([(-sd[i] * x[4 + i] + rt_mu[i]) / fd[i] for i in range(4)], lib)


def lyapunov(x: Any, xr: Any, acc: Any, alpha1: float, alpha2: float, lib: Any = np) -> Any:
    """V = ½‖z₁‖² + ½‖z₂‖² (14)."""
    z1, z2, _ = errors(x, xr, acc, alpha1, alpha2, lib)
    if lib is np:
        return 0.5 * float(z1 @ z1 + z2 @ z2)
    return 0.5 * (ca.dot(z1, z1) + ca.dot(z2, z2))


def contraction(x: Any, u: Any, xr: Any, acc: Any, params: ModelParams, alpha1: float, alpha2: float,
                lib: Any = np) -> Any:
    """z₂ᵀ[μ − R(ψ)(S v_b + F u)]: the left side of (7e); ≤ 0 means V̇(x, u) ≤ V̇(x, h(x)).

    Linear in ``u`` for a given ``x``.
    """
    _, z2, mu = errors(x, xr, acc, alpha1, alpha2, lib)
    sd, fd = params.s_diag, params.f_diag
    vdot = [sd[i] * x[4 + i] + fd[i] * u[i] for i in range(4)]
    rv = _rot(x[3], vdot, lib)
    terms = [z2[i] * (mu[i] - rv[i]) for i in range(4)]
    return float(sum(terms)) if lib is np else terms[0] + terms[1] + terms[2] + terms[3]


def lyapunov_rate(x: Any, u: Any, xr: Any, acc: Any, params: ModelParams, alpha1: float, alpha2: float,
                  lib: Any = np) -> Any:
    """V̇(x, u) of (19) = −α₁‖z₁‖² − α₂‖z₂‖² + z₂ᵀ[μ − R(ψ)(S v_b + F u)]."""
    z1, z2, _ = errors(x, xr, acc, alpha1, alpha2, lib)
    c = contraction(x, u, xr, acc, params, alpha1, alpha2, lib)
    if lib is np:
        return float(-alpha1 * (z1 @ z1) - alpha2 * (z2 @ z2) + c)
    return -alpha1 * ca.dot(z1, z1) - alpha2 * ca.dot(z2, z2) + c


def lyapunov_summary(x: NDArray[np.float64], u: NDArray[np.float64], xr: NDArray[np.float64],
                     acc: NDArray[np.float64], params: ModelParams, alpha1: float,
                     alpha2: float) -> tuple[float, float, float]:
    """(V (14), V̇ (19), contraction of (7e)) for one numeric state and input, from one
    evaluation of the errors (what :func:`lyapunov`, :func:`lyapunov_rate` and
    :func:`contraction` give separately)."""
    z1, z2, mu = errors(x, xr, acc, alpha1, alpha2, np)
    c, s = math.cos(x[3]), math.sin(x[3])
    vdot = params.s_diag * x[4:8] + params.f_diag * u
    rv = np.array([c * vdot[0] - s * vdot[1], s * vdot[0] + c * vdot[1], vdot[2], vdot[3]])
    con = float(z2 @ (mu - rv))
    n1, n2 = float(z1 @ z1), float(z2 @ z2)
    return 0.5 * (n1 + n2), -alpha1 * n1 - alpha2 * n2 + con, con


@dataclass(frozen=True, slots=True)
class FeasibilityReport:
    """Theorem 4.3 for one start: the bound (28) on ‖h(x)‖∞ against u_max.

    ``bound`` is the left side of (23); ``satisfied`` is (23).  ``h0_inf`` is the actual
    ‖h(x₀)‖∞ at the start, to show how conservative the bound is.
    """

    bound: float
    u_max: float
    satisfied: bool
    h0_inf: float
    eta1_bar: float
    eta2_bar: float
    z1_norm: float
    z2_norm: float
    l: float  # noqa: E741 - the paper's name
    m: float

    def text(self) -> str:
        """One paragraph for ``mavguide check``."""
        verdict = "holds" if self.satisfied else "does NOT hold"
        return (
            f"Theorem 4.3 bound (23): sqrt(2)·f̄·(s̄·l + η̄₂ + 2·sqrt(2)·l² + m) = {self.bound:.4g} "
            f"vs u_max = {self.u_max:g}: {verdict}. "
            f"(η̄₁ = {self.eta1_bar:.3g}, η̄₂ = {self.eta2_bar:.3g}, ‖z₁(t₀)‖ = {self.z1_norm:.3g}, "
            f"‖z₂(t₀)‖ = {self.z2_norm:.3g}, l = {self.l:.3g}, m = {self.m:.3g}; actual ‖h(x₀)‖∞ = "
            f"{self.h0_inf:.3g}.) The bound is sufficient, not necessary, and very conservative: "
            f"a failed check does not mean the flight fails, only that feasibility is not guaranteed."
        )


def feasibility_bound(
    x0: ArrayLike,
    xr0: ArrayLike,
    acc0: ArrayLike,
    params: ModelParams,
    alpha1: float,
    alpha2: float,
    u_max: float,
    eta1_bar: float,
    eta2_bar: float,
) -> FeasibilityReport:
    """Evaluate Theorem 4.3 (23) for the start ``x0`` against reference ``xr0`` at t₀.

    f̄ = ‖F⁻¹‖∞ = max τ/K, s̄ = ‖S‖∞ = max 1/τ (the paper writes max{a_s, …}, which are
    negative; the induced norm uses magnitudes).  |1 − α₁²| is used in m so the bound stays
    an upper bound when α₁ > 1.
    """
    x = np.asarray(x0, float)
    z1, z2, _ = errors(x, np.asarray(xr0, float), np.asarray(acc0, float), alpha1, alpha2, np)
    n1, n2 = float(np.linalg.norm(z1)), float(np.linalg.norm(z2))
    f_bar = float(np.max(1.0 / params.f_diag))
    s_bar = float(np.max(np.abs(params.s_diag)))
    l_ = eta1_bar + n2 + alpha1 * n1
    m_ = (alpha1 + alpha2) * n2 + abs(1.0 - alpha1**2) * n1
    bound = math.sqrt(2.0) * f_bar * (s_bar * l_ + eta2_bar + 2.0 * math.sqrt(2.0) * l_**2 + m_)
    h0 = h(x, np.asarray(xr0, float), np.asarray(acc0, float), params, alpha1, alpha2, np)
    return FeasibilityReport(
        bound=bound, u_max=u_max, satisfied=bound <= u_max, h0_inf=float(np.max(np.abs(h0))),
        eta1_bar=eta1_bar, eta2_bar=eta2_bar, z1_norm=n1, z2_norm=n2, l=l_, m=m_,
    )


def saturate(u: NDArray[np.float64], u_max: float) -> NDArray[np.float64]:
    """Clip every component to [−u_max, u_max] (the box (7d))."""
    return np.clip(u, -u_max, u_max)
