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

from mavguide.config import ControllerConfig
from mavguide.control.model import ModelParams, step_np

__all__ = [
    "Certificate",
    "FeasibilityReport",
    "certificate_bound",
    "certify",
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
    """The backstepping errors and μ: z₁ (9), z₂ (11), μ (18).

    z₁ = η_r − η (yaw component wrapped to (−π, π]), z₂ = η̇_r − R(ψ)v_b + α₁z₁ with
    η̇_r = R(ψ_r)v_br, μ = η̈_r − Ṙ(ψ)v_b + (α₁ + α₂)z₂ + (1 − α₁²)z₁. Inertial ENU frame.

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        State [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU velocity
        (m/s), yaw rate (rad/s).
    xr : array_like or casadi.SX, shape (8,)
        Reference x_r(t) of the augmentation (4), same layout and units.
    acc : array_like or casadi.SX, shape (4,)
        η̈_r(t) = [ẍ_r, ÿ_r, z̈_r, ṙ_r] (m/s², rad/s²).
    alpha1, alpha2 : float
        The backstepping gains α₁, α₂ (``controller.alpha1``, ``controller.alpha2``).
    lib : module, optional
        ``numpy`` (default) or ``casadi``: the same formula for the fallback and the NMPC.

    Returns
    -------
    tuple
        (z₁ (4,) m and rad, z₂ (4,) m/s and rad/s, μ (4,) m/s² and rad/s²).
    """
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
    """The backstepping law (17): h(x) = F⁻¹(−S v_b + Rᵀ(ψ) μ), unsaturated.

    It gives V̇(x, h(x)) = −α₁‖z₁‖² − α₂‖z₂‖² (16). :func:`saturate` clips it to the box.

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        State [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU velocity
        (m/s), yaw rate (rad/s).
    xr : array_like or casadi.SX, shape (8,)
        Reference x_r(t) of the augmentation (4), same layout and units.
    acc : array_like or casadi.SX, shape (4,)
        η̈_r(t) = [ẍ_r, ÿ_r, z̈_r, ṙ_r] (m/s², rad/s²).
    params : ModelParams
        The model's K and τ (s) per axis (S = diag(−1/τ), F = diag(K/τ)).
    alpha1, alpha2 : float
        The backstepping gains α₁, α₂ (``controller.alpha1``, ``controller.alpha2``).
    lib : module, optional
        ``numpy`` (default) or ``casadi``: the same formula for the fallback and the NMPC.

    Returns
    -------
    ndarray or casadi.SX, shape (4,)
        The command [u_x, u_y, u_z, u_ψ]: FLU velocity (m/s) and yaw rate (rad/s).
    """
    _, _, mu = errors(x, xr, acc, alpha1, alpha2, lib)
    rt_mu = _rot_t(x[3], mu, lib)
    sd, fd = params.s_diag, params.f_diag
    return _vec([(-sd[i] * x[4 + i] + rt_mu[i]) / fd[i] for i in range(4)], lib)


def lyapunov(x: Any, xr: Any, acc: Any, alpha1: float, alpha2: float, lib: Any = np) -> Any:
    """The Lyapunov function V = ½‖z₁‖² + ½‖z₂‖² (14).

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        State [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU velocity
        (m/s), yaw rate (rad/s).
    xr : array_like or casadi.SX, shape (8,)
        Reference x_r(t) of the augmentation (4), same layout and units.
    acc : array_like or casadi.SX, shape (4,)
        η̈_r(t) = [ẍ_r, ÿ_r, z̈_r, ṙ_r] (m/s², rad/s²).
    alpha1, alpha2 : float
        The backstepping gains α₁, α₂ (``controller.alpha1``, ``controller.alpha2``).
    lib : module, optional
        ``numpy`` (default) or ``casadi``: the same formula for the fallback and the NMPC.

    Returns
    -------
    float or casadi.SX
        V (mixed units: ½(m² + (m/s)²) and the yaw terms in rad², (rad/s)²).
    """
    z1, z2, _ = errors(x, xr, acc, alpha1, alpha2, lib)
    if lib is np:
        return 0.5 * float(z1 @ z1 + z2 @ z2)
    return 0.5 * (ca.dot(z1, z1) + ca.dot(z2, z2))


def contraction(x: Any, u: Any, xr: Any, acc: Any, params: ModelParams, alpha1: float, alpha2: float,
                lib: Any = np) -> Any:
    """The left side of (7e): z₂ᵀ[μ − R(ψ)(S v_b + F u)]; ≤ 0 means V̇(x, u) ≤ V̇(x, h(x)).

    Linear in ``u`` for a given ``x``.

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        State [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU velocity
        (m/s), yaw rate (rad/s).
    u : array_like or casadi.SX, shape (4,)
        Command [u_x, u_y, u_z, u_ψ]: FLU velocity (m/s) and yaw rate (rad/s).
    xr, acc
        The reference and η̈_r, as in :func:`errors`.
    params : ModelParams
        The model's K and τ (s) per axis (S = diag(−1/τ), F = diag(K/τ)).
    alpha1, alpha2 : float
        The backstepping gains α₁, α₂ (``controller.alpha1``, ``controller.alpha2``).
    lib : module, optional
        ``numpy`` (default) or ``casadi``: the same formula for the fallback and the NMPC.

    Returns
    -------
    float or casadi.SX
        The contraction term (units of V per second).
    """
    _, z2, mu = errors(x, xr, acc, alpha1, alpha2, lib)
    sd, fd = params.s_diag, params.f_diag
    vdot = [sd[i] * x[4 + i] + fd[i] * u[i] for i in range(4)]
    rv = _rot(x[3], vdot, lib)
    terms = [z2[i] * (mu[i] - rv[i]) for i in range(4)]
    return float(sum(terms)) if lib is np else terms[0] + terms[1] + terms[2] + terms[3]


def lyapunov_rate(x: Any, u: Any, xr: Any, acc: Any, params: ModelParams, alpha1: float, alpha2: float,
                  lib: Any = np) -> Any:
    """V̇(x, u) of (19) = −α₁‖z₁‖² − α₂‖z₂‖² + z₂ᵀ[μ − R(ψ)(S v_b + F u)].

    Parameters
    ----------
    x : array_like or casadi.SX, shape (8,)
        State [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU velocity
        (m/s), yaw rate (rad/s).
    u : array_like or casadi.SX, shape (4,)
        Command [u_x, u_y, u_z, u_ψ]: FLU velocity (m/s) and yaw rate (rad/s).
    xr, acc
        The reference and η̈_r, as in :func:`errors`.
    params : ModelParams
        The model's K and τ (s) per axis (S = diag(−1/τ), F = diag(K/τ)).
    alpha1, alpha2 : float
        The backstepping gains α₁, α₂ (``controller.alpha1``, ``controller.alpha2``).
    lib : module, optional
        ``numpy`` (default) or ``casadi``: the same formula for the fallback and the NMPC.

    Returns
    -------
    float or casadi.SX
        dV/dt along the model (3) under ``u`` (units of V per second).
    """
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


def certificate_bound(x0: Any, xr0: Any, acc0: Any, xr1: Any, acc1: Any, params: ModelParams, alpha1: float,
                      alpha2: float, step: Any, u_max: float, beta: float, kappa: float, sigma: Any,
                      v_min: float, lib: Any = np) -> tuple[Any, Any, Any]:
    """(bound, V₀, V₁ʰ) of the discrete contraction certificate.

    V₀ = V(x₀) against x_r(t_k) (``xr0``, ``acc0``); V₁ʰ = V(F_δ(x₀, sat h(x₀))) against
    x_r(t_k + δ) (``xr1``, ``acc1``): where one step of the saturated backstepping law takes V.
    The certificate on the first input is V(F_δ(x₀, û₀)) ≤ bound with

        bound = max(V₁ʰ + (1 − β)·max(V₀ − V₁ʰ, 0) + κ·σ, V_min):

    the plan must achieve at least the fraction β of the decrease sat(h) achieves; σ = Σρ_j/λ_j
    ∈ [0, #obstacles] at x₀ (the obstacle penalty normalised) relaxes it near obstacles only;
    V_min lets anything through once V is that small.  sat(h) always meets it (bound ≥ V₁ʰ), so
    no slack is needed.  ``step`` is F_δ(x, u) for ``lib`` (numpy callable or CasADi Function).
    """
    uh = h(x0, xr0, acc0, params, alpha1, alpha2, lib)
    if lib is np:
        uh = np.clip(uh, -u_max, u_max)
        v0 = lyapunov(x0, xr0, acc0, alpha1, alpha2, np)
        v1h = lyapunov(step(x0, uh), xr1, acc1, alpha1, alpha2, np)
        bound = max(v1h + (1.0 - beta) * max(v0 - v1h, 0.0) + kappa * float(sigma), v_min)
        return bound, v0, v1h
    uh = ca.fmin(ca.fmax(uh, -u_max), u_max)
    v0 = lyapunov(x0, xr0, acc0, alpha1, alpha2, ca)
    v1h = lyapunov(step(x0, uh), xr1, acc1, alpha1, alpha2, ca)
    bound = ca.fmax(v1h + (1.0 - beta) * ca.fmax(v0 - v1h, 0.0) + kappa * sigma, v_min)
    return bound, v0, v1h


@dataclass(frozen=True, slots=True)
class Certificate:
    """The discrete contraction certificate of one tick (see :func:`certificate_bound`).

    ``bound`` on V(x̂₁); ``v1`` = V(F_δ(x₀, u)) predicted by the model for the command u actually
    returned; ``holds`` = v1 ≤ bound (up to round-off); ``v0`` = V(x₀); ``v1_h`` = V after one step
    of sat h(x); ``scale`` s ∈ [0, 1] of u = sat h + s·(û₀ − sat h) (1: the plan's û₀ unchanged).
    """

    bound: float
    v1: float
    v0: float
    v1_h: float
    scale: float

    @property
    def holds(self) -> bool:
        """V(x̂₁) ≤ bound up to round-off."""
        return self.v1 <= self.bound + 1e-9 * (1.0 + abs(self.bound))


def certify(x0: NDArray[np.float64], u: NDArray[np.float64], xr0: NDArray[np.float64],
            acc0: NDArray[np.float64], xr1: NDArray[np.float64], acc1: NDArray[np.float64],
            params: ModelParams, ctrl: ControllerConfig,
            sigma: float, *, project: bool = True) -> tuple[NDArray[np.float64], Certificate]:
    """The discrete certificate (:func:`certificate_bound`) for command ``u`` at ``x0`` and, with
    ``project``, the command moved back toward sat h(x₀) to the largest admissible point.

    ``sigma`` = Σρ_j/λ_j at x₀.  u(s) = sat h + s·(u − sat h), s ∈ [0, 1]: V(F_δ(x₀, u(s))) is a
    convex quadratic q(s) for Euler (the position and yaw of x̂₁ do not depend on u), and
    q(0) = V₁ʰ ≤ bound; the largest s with q(s) ≤ bound is closed form from q(0), q(½), q(1).  A
    final check (and bisection, for RK4 where q is only nearly quadratic) makes the returned
    command admissible.  It stays in the box (a convex combination of two commands in it).
    """
    c = ctrl
    a1, a2 = c.alpha1, c.alpha2

    def step(x: NDArray[np.float64], uu: NDArray[np.float64]) -> NDArray[np.float64]:
        return step_np(x, uu, params, c.dt_s, c.integrator)

    bound, v0, v1h = certificate_bound(x0, xr0, acc0, xr1, acc1, params, a1, a2, step, c.u_max,
                                       c.certificate_beta, c.certificate_kappa, sigma,
                                       c.certificate_v_min, np)
    uh = saturate(h(x0, xr0, acc0, params, a1, a2), c.u_max)

    def q(sc: float) -> float:
        return float(lyapunov(step(x0, uh + sc * (u - uh)), xr1, acc1, a1, a2))

    q1 = q(1.0)
    scale = 1.0
    tol = 1e-12 * (1.0 + abs(bound))
    if project and q1 > bound + tol:
        q0, qh = q(0.0), q(0.5)
        a = 2.0 * (q1 - 2.0 * qh + q0)  # q(s) ≈ a s² + b s + q0
        b = q1 - q0 - a
        rhs = max(bound - q0, 0.0)
        if a > 1e-15:
            scale = (-b + math.sqrt(max(b * b + 4.0 * a * rhs, 0.0))) / (2.0 * a)
        elif b > 1e-15:
            scale = rhs / b
        else:
            scale = 0.0
        scale = min(max(scale, 0.0), 1.0)
        if q(scale) > bound + tol:  # not exactly quadratic (RK4) or round-off: bisect
            lo, hi = 0.0, scale
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if q(mid) <= bound + tol:
                    lo = mid
                else:
                    hi = mid
            scale = lo
        q1 = q(scale)  # before u is rebound: q closes over it
        u = uh + scale * (u - uh)
    return u, Certificate(bound=float(bound), v1=q1, v0=float(v0), v1_h=float(v1h), scale=scale)


@dataclass(frozen=True, slots=True)
class FeasibilityReport:
    """Theorem 4.3 for one start, corrected: the bound (28) on ‖h(x)‖∞ against u_max.

    ``bound`` is the left side of (23) with the corrected l and m (see
    :func:`feasibility_bound`); ``satisfied`` is (23).  ``h0_inf`` is the actual ‖h(x₀)‖∞ at the
    start, to show how conservative the bound is.  ``paper_bound`` is (23) with the paper's own l
    and m, which is not a valid bound (it is reported so the difference is visible).
    """

    bound: float
    u_max: float
    satisfied: bool
    h0_inf: float
    eta1_bar: float
    eta2_bar: float
    z1_norm: float
    z2_norm: float
    r0: float
    l: float  # noqa: E741 - the paper's name
    m: float
    paper_bound: float

    def text(self) -> str:
        """One paragraph for ``mavguide check``."""
        verdict = "holds" if self.satisfied else "does NOT hold"
        return (
            f"Theorem 4.3 bound (23), corrected: sqrt(2)·f̄·(s̄·l + η̄₂ + 2·sqrt(2)·l² + m) = {self.bound:.4g} "
            f"vs u_max = {self.u_max:g}: {verdict}. "
            f"(η̄₁ = {self.eta1_bar:.3g}, η̄₂ = {self.eta2_bar:.3g}, ‖z₁(t₀)‖ = {self.z1_norm:.3g}, "
            f"‖z₂(t₀)‖ = {self.z2_norm:.3g}, r₀ = sqrt(‖z₁(t₀)‖² + ‖z₂(t₀)‖²) = {self.r0:.3g}, "
            f"l = η̄₁ + (1 + α₁)·r₀ = {self.l:.3g}, m = (α₁ + α₂ + |1 − α₁²|)·r₀ = {self.m:.3g}; "
            f"actual ‖h(x₀)‖∞ = {self.h0_inf:.3g}; the paper's l, m would give {self.paper_bound:.4g}, "
            f"which is not a valid bound: V̇ ≤ 0 bounds ‖z₁‖ and ‖z₂‖ by r₀ only, not by their own "
            f"initial values.) The bound is sufficient, not necessary, and very conservative: a failed "
            f"check does not mean the flight fails, only that feasibility is not guaranteed."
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
    """Evaluate Theorem 4.3 (23), corrected, for the start ``x0`` against reference ``xr0`` at t₀.

    Correction of Lemma 4.2: V̇ ≤ 0 gives ‖z₁(t)‖² + ‖z₂(t)‖² ≤ r₀² = ‖z₁(t₀)‖² + ‖z₂(t₀)‖² and so
    ‖z₁(t)‖, ‖z₂(t)‖ ≤ r₀ — not ‖z₁(t)‖ ≤ ‖z₁(t₀)‖ (from z₁(t₀) = 0, z₂(t₀) ≠ 0 the position error
    grows).  With (22), ‖η̇‖∞ ≤ η̄₁ + ‖z₂‖ + α₁‖z₁‖ ≤ l = η̄₁ + (1 + α₁)·r₀ and ‖v_b‖∞ ≤ √2·l (20);
    in (26), (α₁ + α₂)‖z₂‖ + |1 − α₁²|‖z₁‖ ≤ m = (α₁ + α₂ + |1 − α₁²|)·r₀ (the paper's m also drops
    the α₁‖z₁₀‖ of its own lemma).  The rest of the proof, (24)–(28), is unchanged.

    f̄ = ‖F⁻¹‖∞ = max τ/K, s̄ = ‖S‖∞ = max 1/τ (the paper writes max{a_s, …}, which are
    negative; the induced norm uses magnitudes).
    """
    x = np.asarray(x0, float)
    z1, z2, _ = errors(x, np.asarray(xr0, float), np.asarray(acc0, float), alpha1, alpha2, np)
    n1, n2 = float(np.linalg.norm(z1)), float(np.linalg.norm(z2))
    r0 = math.hypot(n1, n2)
    f_bar = float(np.max(1.0 / params.f_diag))
    s_bar = float(np.max(np.abs(params.s_diag)))

    def bound_of(l_: float, m_: float) -> float:
        return math.sqrt(2.0) * f_bar * (s_bar * l_ + eta2_bar + 2.0 * math.sqrt(2.0) * l_**2 + m_)

    l_ = eta1_bar + (1.0 + alpha1) * r0
    m_ = (alpha1 + alpha2 + abs(1.0 - alpha1**2)) * r0
    bound = bound_of(l_, m_)
    paper = bound_of(eta1_bar + n2 + alpha1 * n1, (alpha1 + alpha2) * n2 + (1.0 - alpha1**2) * n1)
    h0 = h(x, np.asarray(xr0, float), np.asarray(acc0, float), params, alpha1, alpha2, np)
    return FeasibilityReport(
        bound=bound, u_max=u_max, satisfied=bound <= u_max, h0_inf=float(np.max(np.abs(h0))),
        eta1_bar=eta1_bar, eta2_bar=eta2_bar, z1_norm=n1, z2_norm=n2, r0=r0, l=l_, m=m_,
        paper_bound=paper,
    )


def saturate(u: NDArray[np.float64], u_max: float) -> NDArray[np.float64]:
    """Clip every component to [−u_max, u_max] (the box (7d))."""
    return np.clip(u, -u_max, u_max)
