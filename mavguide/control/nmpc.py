"""The regularised NMPC (8) of section 3.3, built with CasADi.

Problem (multiple shooting, decision vector w = [x̂₀, v₀, x̂₁, v₁, …, x̂_{N−1}, v_{N−1}, x̂_N],
v_i = [û_i (4), s_i]):

    min  Σ_{i=0}^{N} (‖x̃_i‖²_Q + J_oa(x̂_i))·δ + Σ_{i=0}^{N−1} ‖û_i‖²_R·δ + ‖û₀ − û₋₁‖²_{R_Δ}·δ + W·s₀
    s.t. x̂_{i+1} = F_δ(x̂_i, û_i)               (8b; forward Euler by default, RK4 selectable)
         x̂₀ = x(t_k)                            (8c; a decision variable pinned by its bounds)
         ‖û_i‖∞ ≤ u_max                          (7d)
         one contraction row on (x̂₀, û₀), ``controller.stability``:
           "discrete" (default): V(F_δ(x̂₀, û₀)) ≤ bound(x̂₀)   the certificate of
                                 :func:`backstepping.certificate_bound`; no slack (sat h meets it)
           "paper": z₂ᵀ[μ − R(ψ)(S v_b + F û₀)] − s₀ ≤ 0   (7e)/(19), soft: s₀ ≥ 0 weighted by W
                                                  (the only slack: later stages have none)
           "off": none

x̃ = x̂ − x_r with the yaw error wrapped to (−π, π]; x_r(t_k + iδ) and η̈_r(t_k) come from the
reference augmentation embedded symbolically, so the only parameters are t_k, û₋₁, the
obstacle centres (positions are in the path frame: the daemon translates the state, not the path)
and the run-time parameters (:class:`~mavguide.control.runtime.RuntimeParams`: Q, R, R_Δ, every
obstacle's λ and k, the timing law's v_t and φ): changing those between ticks needs no rebuild
(``Nmpc.builds`` counts the builds).
The discrete row is a convex quadratic in û₀ for Euler (η̂₁, ψ̂₁ do
not depend on û₀).  The Gauss–Newton QP sees its tangent and, in its Hessian, its curvature
λ·∇²_û₀ row (:meth:`Nmpc.certificate_curvature`, δ²F² for Euler) weighted by the row's multiplier
λ of the previous tick (``Plan.multiplier``; ``sqpmethod``'s ``lam_g0``, the compiled path's input):
the step is an SQP (Newton) step on the row, not a tangent-only one.  Without the curvature,
successive RTI steps on the curved row alternate around its optimum with growing amplitude, even
at a fixed state (a period-2 cycle: sinusoid N = 1 TV 35 vs ipopt's 2.6; with it 2.6, and repeated
ticks at one state converge to ipopt's û₀).  The tangent can still overshoot the curved row, so
:meth:`Nmpc.solve` moves the QP's û₀ back toward sat h(x₀) to the largest admissible point
(:func:`backstepping.certify`).
The constraint (7e) is linear in û₀ for the pinned x̂₀ and is
satisfied with equality by h(x), so with ‖h(x)‖∞ ≤ u_max the problem is feasible with s₀ = 0;
the slack only absorbs the case where the box makes (7e) unreachable (reported as ``slack``).
Two knobs are not in the paper and are off by default: the weight R_Δ (``r_rate_diag``) on
û₀ − û₋₁ (û₋₁ = the last command; only the first stage, so hpipm's stage structure stays), and
β = ``contraction_rate`` < 1, which relaxes (7e) to V̇(x, û₀) ≤ β·V̇(x, h(x)) — still V̇ < 0.
Next to an obstacle (7e) binds at every tick and makes û₀ chatter; neither knob removes that
(they move it to another axis or reduce it); the discrete certificate does (README, gap scenario).

Progress timing (``reference.timing = "progress"``, contouring control after Liniger et al.'s
MPCC, ``alexliniger/MPCC``: progress an integrator state driven by a bounded virtual input, a
large lag weight, a reward on progress).  The state gains the reference time τ (θ = v_t·τ + φ) and
the input its rate s = dτ/dt = v_θ/v_t ∈ [0, s_cap]: τ̂_{i+1} = τ̂_i + δ·ŝ_i,
τ̂₀ = τ(t_k) pinned like x̂₀.  The box's top s_cap is a run-time parameter (the parameter vector's
last entry, clamped to [s_max, s_boost]): s_max = max_speed/speed, or up to s_boost =
``progress_boost`` on the ticks :meth:`Guidance.rate_cap <mavguide.control.guidance.Guidance.rate_cap>`
boosts (the obstacle penalty acting at the vehicle beside a clear path: a vehicle pushed off the
path passes the obstacle faster instead of dwelling beside it, which a time-averaged contouring
error pays for).  A box and not a one-sided cost: one real-time iteration linearises a cost
max(ŝ − s_cap, 0)² where it is flat, and the linear reward then put the rate at the top each other
tick (input TV ×4 measured).  The stage cost replaces ‖x̃‖²_Q by

    ‖e_c‖²_{Q_xyz} + Q_t·e_l² + q_l·softplus(−e_l − d)² + Q_ψ·ψ̃² + ‖v̂_b − ŝ_i·v_br(τ̂_i)‖²_{Q_v}
      − q_v·ŝ_i·‖ṗ_r(τ̂_i)‖

with e_c, e_l the contouring and lag errors against S(θ(τ̂_i)) (:func:`reference.contour_lag`),
Q_t = t̂ᵀQ_xyz t̂ the contouring weight along the tangent (so with the rate at its bound the
problem is the clock's, no stiffer: a lag weight of 10·Q on e_l itself made the along-track loop
ring at 0.7 s over a 60 ms link, TV ×4), and the large lag weight q_l = ``lag_weight`` on a smooth
one-sided barrier once the reference is more than d = ``lag_deadband_m`` ahead of the vehicle
(softplus of width 1 cm; off while the patience floor s_min is on, below): it keeps τ̂ with a vehicle
held back, within d + q_v/(2q_l), the reference velocities
scaled by the stage's own rate (a reference that waits has zero velocity), a linear reward of
q_v = ``progress_weight`` per metre of path the reference advances (ŝ_i·‖ṗ_r‖·δ; MPCC's −q_v·v_θ:
through the lag term it pulls the vehicle along the path like a clock lag of q_v/(2Q_xyz) m would,
so the rate sits at s_max unless something holds the vehicle back harder than that) and, at stage
0 only (as R_Δ), q_Δ·((ŝ₀ − s₋₁)·‖ṗ_r(τ̂₀)‖)² on the change of the reference's path speed from
the last rate flown (``progress_rate_weight``: with nothing holding it back, the reference speeds
up by about q_v/(2q_Δ) m/s per tick) and, on every stage, the patience floor
:data:`FLOOR_WEIGHT`·(max(s_min − ŝ_i, 0)·‖ṗ_r(τ̂_i)‖)², s_min a parameter (0 but while
:class:`~mavguide.control.progress.Patience` moves a reference on that the soft penalty holds
beside a clear path; at 0 the residual is identically 0).  The terminal stage has no rate, so its
cost has no velocity term.  The obstacle penalty (6) is unchanged.  The certificate row, h(x) and V are
defined against the reference at the current τ advancing at the plan's first rate ŝ₀
(:meth:`Nmpc._ref_pair`): for every fixed ŝ₀ the clock's argument holds with the time shifted, so
sat h(x) meets the bound and the projection of :meth:`Nmpc.solve` keeps ŝ₀ and moves only û₀
(with the floor on as well: it moves ŝ₀, not what the row is defined against).
``stability = "paper"`` is not offered with progress ((7e) is linear in û₀ only for a clock).
q_l, q_v, q_Δ and the box's largest top max(s_max, s_boost) are built into the problem (not
run-time parameters); s₋₁, s_min and s_cap are the parameter vector's last three entries.

Failure detection (whole plan): finiteness and the input box at every stage; ``sqp``/``ipopt``
CasADi's return status; ``rti`` the QP's own linearised constraints at its solution (every
stage's dynamics and the contraction row, evaluated in the same CasADi call), since its
one-call wrapper has no status to read.

Solvers (``controller.solver``):
- ``fastrti`` (the default): the ``rti`` step below as one call into compiled C
  (:mod:`mavguide.control.fastrti`); ``rti`` when no C compiler is found.
- ``rti``: one SQP iteration per tick (real-time iteration) of CasADi ``sqpmethod``
  with a Gauss–Newton Hessian (``hess_lag``) and the structure-exploiting QP solver ``hpipm``,
  warm-started from the shifted previous plan.  The cost is written as a sum of squared
  residuals; the obstacle term enters as the residual √(δ(ρ + ε)), so its Gauss–Newton
  Hessian ∇ρ∇ρᵀ/(4(ρ+ε)) is positive semi-definite but drops ρ's negative curvature
  (the −2k·I part of ∇²d), which makes the step conservative near an obstacle.
- ``sqp``: the same, iterated to convergence (``max_iter``).
- ``ipopt``: exact-Hessian interior point, the reference, with ``max_wall_time``.

One built solver is cached per N.  Pure: no clock is read here; solve time comes from CasADi's
own statistics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import ControllerConfig, ObstacleConfig, StabilityMode
from mavguide.control import backstepping as bs
from mavguide.control.model import NU, NX, ModelParams, casadi_step, step_np
from mavguide.control.obstacles import activation, penalty
from mavguide.control.plan import Layout, Plan
from mavguide.control.reference import Reference, at_rate, contour_lag, mean_speed_m_s, tangent
from mavguide.control.runtime import RuntimeParams
from mavguide.errors import ConfigError

__all__ = ["Nmpc", "Plan"]

EPS_OBS = 1e-9
SOFTPLUS_M = 0.01  # width of the lag barrier's smooth corner (m)
#: weight on the reference's path speed below the patience floor ((m/s)², per s): 1000 × q_Δ's
#: default, so the floor wins over the along-track pull until the vehicle follows (the lag barrier
#: is off while the floor is on)
FLOOR_WEIGHT = 2.5e7
QP_RESIDUAL_TOL = 1e-6  # relative to 1 + max|w|; solved QPs measured ≤ 1.4e-11 in every shipped scenario
SLACK_MAX = 1e4  # finite bounds keep hpipm's interior point well scaled (it maps ±inf to ±1e8)


@dataclass(slots=True)
class _Built:
    n: int
    solver: ca.Function | None  # None on the fastrti path
    lbx: NDArray[np.float64]
    ubx: NDArray[np.float64]
    lbg: ca.DM
    ubg: ca.DM
    layout: Layout
    fast: Any  # one call (x₀, p, w₀) -> [w*, f, extras]: rti a Function, fastrti a FastRtiStep (+ .qp)


class Nmpc:
    """NMPC (8) for one model, controller configuration, reference and obstacle set.

    Parameters
    ----------
    model
        The controller's (nominal) model K, τ.
    ctrl
        Weights, bounds, gains, solver choice.
    reference
        The augmented reference x_r(t).
    obstacles
        Obstacles of the penalty (6); empty for none.
    stability
        Override ``ctrl.stability``: ``"discrete"`` (the certificate V(x̂₁) ≤ bound on û₀),
        ``"paper"`` ((7e) on V̇ at the sampling instant) or ``"off"`` (the paper's "NMPC without
        stability constraint").
    """

    def __init__(
        self,
        model: ModelParams,
        ctrl: ControllerConfig,
        reference: Reference,
        obstacles: Sequence[ObstacleConfig] = (),
        *,
        stability: StabilityMode | None = None,
    ) -> None:
        self.model = model
        self.ctrl = ctrl
        self.reference = reference
        # obstacles configured with λ = 0 are not in the problem; the kept ones' λ, k are parameters
        self._kept = tuple(j for j, ob in enumerate(obstacles) if ob.weight > 0.0)
        self.obstacles = tuple(obstacles[j] for j in self._kept)
        self.n_input_obstacles = len(obstacles)
        #: the values of the run-time parameters when ``solve`` is given none (the configured ones)
        self.default_params = RuntimeParams.of(
            ctrl, obstacles, reference.cfg.speed,
            path_speed_m_s=mean_speed_m_s(reference) if ctrl.rate_speed_m_s is not None else None)
        self.builds = 0  # solvers built (each CasADi build or fastrti step); a tuned value builds none
        self.mode: StabilityMode = ctrl.stability if stability is None else stability
        self.progress = reference.cfg.timing == "progress"
        if self.progress and self.mode == "paper":
            raise ConfigError("stability = 'paper' is not available with reference.timing = 'progress' "
                              "((7e) is linear in û₀ only for a clock reference); allowed: 'discrete', 'off'")
        self.nx = NX + int(self.progress)  # + the reference time τ
        self.nu = NU + int(self.progress)  # + its rate dτ/dt
        #: the rate's box top: s_max, or the obstacle boost when larger (the run-time cap s_cap, the
        #: parameter vector's last entry, holds the rate at s_max but while the boost acts)
        self.rate_cap = reference.cfg.rate_max
        self.rate_max = max(self.rate_cap, ctrl.progress_boost) if self.progress else self.rate_cap
        self.stability = self.mode == "paper"  # the (7e) row and its slack
        self._alpha = (ctrl.alpha1, ctrl.alpha2)
        self._step = casadi_step(model, ctrl.dt_s, ctrl.integrator)
        self._cache: dict[int, _Built] = {}
        self._rate_idx: dict[int, NDArray[np.intp]] = {}
        self._default_centers = np.array([ob.center_m for ob in self.obstacles], dtype=float).reshape(-1)

    # ------------------------------------------------------------------ building

    @property
    def n_params(self) -> int:
        """Length of the parameter vector [t_k, û₋₁ (4), obstacle centres (3 each), then the
        run-time parameters Q (8), R (4), R_Δ (4), λ (1 each), k (1 each), v_t, φ] (+ s₋₁, the
        last rate flown, s_min, the patience floor, and s_cap, the rate's box top, under progress
        timing)."""
        return 5 + 3 * len(self.obstacles) + 16 + 2 * len(self.obstacles) + 2 + 3 * int(self.progress)

    def _tail_at(self) -> int:
        """Index of Q's first entry in the parameter vector (the run-time parameters follow)."""
        return 5 + 3 * len(self.obstacles)

    def _timing(self, p: Any) -> tuple[Any, Any]:
        """(v_t, φ) of the parameter vector ``p``."""
        k = self._tail_at() + 16 + 2 * len(self.obstacles)
        return p[k], p[k + 1]

    def _obstacle_params(self, p: Any) -> tuple[list[Any], list[Any], list[Any]]:
        """(centres, λ, k) of the parameter vector ``p``, one entry per obstacle of the problem."""
        m, k0 = len(self.obstacles), self._tail_at() + 16
        centers = [p[5 + 3 * j: 8 + 3 * j] for j in range(m)]
        return centers, [p[k0 + j] for j in range(m)], [p[k0 + m + j] for j in range(m)]

    def xr(self, t: Any, p: Any) -> tuple[Any, Any]:
        """Symbolic (x_r, η̈_r) at time ``t`` for the parameter vector ``p`` (its timing law)."""
        return self.reference.expr(t, timing=self._timing(p))

    def param_vector(self, t_s: float, u_prev: ArrayLike, centers: ArrayLike,
                     params: RuntimeParams, rate_prev: float = 0.0, rate_min: float = 0.0,
                     rate_cap: float | None = None) -> NDArray[np.float64]:
        """p for :meth:`solve`: ``params`` given for the obstacle sequence the NMPC was built with
        (its λ = 0 ones are dropped here as in the problem); ``rate_prev`` s₋₁ and ``rate_min``
        s_min, the patience floor, ``rate_cap`` s_cap, the rate's box top (default s_max; progress
        timing)."""
        if len(params.obstacle_weight) != self.n_input_obstacles:
            raise ValueError(f"run-time parameters for {len(params.obstacle_weight)} obstacles, the "
                             f"problem was built with {self.n_input_obstacles}")
        tail = params.select(self._kept).vector()
        parts: list[NDArray[np.float64]] = [np.array([t_s], float), np.asarray(u_prev, float).reshape(NU),
                                            np.asarray(centers, float).reshape(-1), tail]
        if self.progress:
            cap = self.rate_cap if rate_cap is None else float(rate_cap)
            parts.append(np.array([float(rate_prev), float(rate_min), cap]))
        return np.concatenate(parts)

    def _f_full(self, x: Any, u: Any) -> Any:
        """F_δ on the NMPC's state: (3) for x̂ (8), plus τ̂ + δ·ŝ under progress timing."""
        if not self.progress:
            return self._step(x, u)
        return ca.vertcat(self._step(x[0:NX], u[0:NU]), x[NX] + self.ctrl.dt_s * u[NU])

    def _ref_pair(self, x0: Any, u0: Any, p: Any) -> tuple[Any, Any, Any, Any]:
        """(x_r, η̈_r) at the tick and one step δ later, CasADi: the reference h(x), V and the
        certificate are defined against.  Clock: at t_k = p[0] and t_k + δ.  Progress: at the
        pinned τ̂₀ = x0[8] and τ̂₀ + δ·ŝ₀ advancing at ŝ₀ = u0[4] (:func:`reference.at_rate`)."""
        dt = self.ctrl.dt_s
        if not self.progress:
            xr0, acc0 = self.xr(p[0], p)
            xr1, acc1 = self.xr(p[0] + dt, p)
            return xr0, acc0, xr1, acc1
        tau, rate = x0[NX], u0[NU]
        xr0, acc0 = at_rate(*self.xr(tau, p), rate, ca)
        xr1, acc1 = at_rate(*self.xr(tau + dt * rate, p), rate, ca)
        return xr0, acc0, xr1, acc1

    def _residuals(self, w: Any, p: Any, lay: Layout) -> tuple[Any, Any, Any]:
        """(least-squares residuals r, the linear cost terms (a vector: f = ‖r‖² + Σ lin), constraint
        vector g) of the NLP."""
        dt = self.ctrl.dt_s
        t0 = p[0]
        u_last = p[1:5]
        centers, lams, ks = self._obstacle_params(p)
        k0 = self._tail_at()
        # the weights are parameters: √(δ·q) evaluated at run time (R_Δ's residual is always
        # there; at R_Δ = 0 it is 0 and adds nothing to the cost or the Gauss–Newton Hessian)
        sq_q = ca.sqrt(dt * p[k0: k0 + 8])
        sq_r = ca.sqrt(dt * p[k0 + 8: k0 + 12])
        sq_rate = ca.sqrt(dt * p[k0 + 12: k0 + 16])
        c = self.ctrl
        sq_lag, sq_prate = math.sqrt(dt * c.lag_weight), math.sqrt(dt * c.progress_rate_weight)
        sq_floor = math.sqrt(dt * FLOOR_WEIGHT)
        q_v = c.progress_weight
        lin_terms: list[Any] = []  # the linear cost terms, one entry each (fastrti splits them by stage)
        nx, nu = self.nx, self.nu
        n = lay.n
        res: list[Any] = []
        g: list[Any] = []
        for i in range(n + 1):
            xi = w[lay.x_at(i): lay.x_at(i) + nx]
            ui = w[lay.u_at(i): lay.u_at(i) + nu] if i < n else None
            if self.progress:
                # contouring and lag against S(θ(τ̂_i)), velocities against the stage's own rate
                xr, _ = self.xr(xi[NX], p)
                e_c, e_l = contour_lag(xi[0:3], xr, ca)
                res.append(sq_q[0:3] * e_c)
                # along the tangent: the contouring weight (so free flight is as stiff as the
                # clock's), and, once the reference runs more than lag_deadband_m ahead of the
                # vehicle, the large lag weight (a smooth one-sided barrier: softplus)
                t_hat = tangent(xr, ca)
                res.append(ca.sqrt(dt * ca.dot(t_hat * t_hat, p[k0: k0 + 3])) * e_l)
                behind = -e_l - c.lag_deadband_m
                barrier = sq_lag * SOFTPLUS_M * ca.log(1.0 + ca.exp(behind / SOFTPLUS_M))
                # with the patience floor on the reference moves on as a clock's would, and the
                # vehicle follows it with the clock's along-track stiffness (Q_t above), not q_l's
                res.append(ca.if_else(p[self.n_params - 2] > 0.0, 0.0, barrier))
                res.append(sq_q[3] * ca.atan2(ca.sin(xi[3] - xr[3]), ca.cos(xi[3] - xr[3])))
                if ui is not None:
                    res.append(sq_q[4:8] * (xi[4:8] - ui[NU] * xr[4:8]))
                    # the reward: −q_v per metre of path the reference advances in this step
                    path_speed = ca.sqrt(xr[4] ** 2 + xr[6] ** 2)  # ‖ṗ_r‖ at rate 1 (m/s)
                    lin_terms.append(-q_v * dt * ui[NU] * path_speed)
                    if i == 0 and sq_prate > 0.0:  # the change of the reference's path speed (m/s)
                        res.append(sq_prate * (ui[NU] - p[self.n_params - 3]) * path_speed)
                    # the patience floor s_min (0: none, the residual and its Jacobian exactly 0)
                    s_min = p[self.n_params - 2]
                    below = sq_floor * ca.fmax(s_min - ui[NU], 0.0) * path_speed
                    res.append(ca.if_else(s_min > 0.0, below, 0.0))
            else:
                xr, _ = self.xr(t0 + i * dt, p)
                err = xi - xr
                err = ca.vertcat(err[0:3], ca.atan2(ca.sin(err[3]), ca.cos(err[3])), err[4:8])
                res.append(sq_q * err)
            if self.obstacles:
                for j, ob in enumerate(self.obstacles):
                    rho = penalty(xi[0:3], [ob], [centers[j]], ca, weights=[lams[j]], sharpness=[ks[j]])
                    res.append(ca.sqrt(dt * (rho + EPS_OBS)))
            if ui is not None:
                res.append(sq_r * ui[0:NU])
                if i == 0:
                    # only û₀ − û₋₁: coupling consecutive stages would break hpipm's stage structure
                    res.append(sq_rate * (ui[0:NU] - u_last))
                x_next = w[lay.x_at(i + 1): lay.x_at(i + 1) + nx]
                g.append(self._f_full(xi, ui) - x_next)
                if i == 0 and self.stability:
                    xr0, acc0 = self.xr(t0, p)
                    a1, a2 = self.ctrl.alpha1, self.ctrl.alpha2
                    c = bs.contraction(xi, ui, xr0, acc0, self.model, a1, a2, ca)
                    # V̇(x, û₀) ≤ β·V̇(x, h(x)): with V̇(x, h) = −α₁‖z₁‖² − α₂‖z₂‖² (16) this is
                    # c ≤ (1 − β)(α₁‖z₁‖² + α₂‖z₂‖²); β = 1 is the paper's (7e)
                    margin = 0.0
                    if self.ctrl.contraction_rate < 1.0:
                        z1, z2, _ = bs.errors(xi, xr0, acc0, a1, a2, ca)
                        margin = (1.0 - self.ctrl.contraction_rate) * (
                            a1 * ca.dot(z1, z1) + a2 * ca.dot(z2, z2))
                    g.append(c - margin - w[lay.slack_at])
                elif i == 0 and self.mode == "discrete":
                    # V(F_δ(x̂₀, û₀)) − bound(x̂₀) ≤ 0: a stage-0 row in (x̂₀, û₀) (x̂₀ pinned), convex
                    # quadratic in û₀ for Euler; the GN QP sees its tangent, solve() projects
                    g.append(self._certificate_row(xi, ui, p))
        if self.stability:
            lin_terms.insert(0, self.ctrl.slack_weight * w[lay.slack_at])
        lin = ca.vertcat(*lin_terms) if lin_terms else ca.SX.zeros(1, 1)
        return ca.vertcat(*res), lin, ca.vertcat(*g)

    def _sigma(self, p0: Any, centers: Sequence[Any], lib: Any, weights: Sequence[Any] | None = None,
               sharpness: Sequence[Any] | None = None) -> Any:
        """σ = Σ ρ_j/λ_j at position ``p0``: the obstacle penalty normalised to [0, #obstacles]
        (:func:`~mavguide.control.obstacles.activation`; λ, k default to the configured ones)."""
        return activation(p0, self.obstacles, centers, lib, weights=weights, sharpness=sharpness)

    def sigma_of(self, x0: Any, p: Any) -> Any:
        """σ at ``x0``'s position for the parameter vector ``p`` (CasADi)."""
        centers, lams, ks = self._obstacle_params(p)
        return self._sigma(x0[0:3], centers, ca, lams, ks)

    def _certificate_row(self, x0: Any, u0: Any, p: Any) -> Any:
        c = self.ctrl
        xr0, acc0, xr1, acc1 = self._ref_pair(x0, u0, p)
        bound, _, _ = bs.certificate_bound(
            x0[0:NX], xr0, acc0, xr1, acc1, self.model, c.alpha1, c.alpha2, self._step, c.u_max,
            c.certificate_beta, c.certificate_kappa, self.sigma_of(x0, p),
            c.certificate_v_min, ca)
        return bs.lyapunov(self._step(x0[0:NX], u0[0:NU]), xr1, acc1, c.alpha1, c.alpha2, ca) - bound

    def certificate_curvature(self, x0: Any, u0: Any, p: Any) -> Any:
        """The certificate row's Gauss–Newton curvature in û₀ (nu × nu, CasADi): J_uᵀJ_u with
        J_u = ∂(z₁, z₂)(F_δ(x̂₀, û₀))/∂û₀ against x_r(t_k + δ).  V = ½‖z‖², so for Euler (x̂₁'s
        position and yaw do not depend on û₀, z₂ is affine in it) this is the row's exact Hessian
        δ²F²: constant and positive definite.  ``p`` is the parameter vector (t_k, û₋₁, …).
        Progress timing: û₀ includes the rate ŝ₀, which also moves x_r(τ̂₀ + δŝ₀); J_u includes it
        (the bound's own dependence on ŝ₀ is left to the row's tangent)."""
        c = self.ctrl
        _, _, xr1, acc1 = self._ref_pair(x0, u0, p)
        z1, z2, _ = bs.errors(self._step(x0[0:NX], u0[0:NU]), xr1, acc1, c.alpha1, c.alpha2, ca)
        ju = ca.jacobian(ca.vertcat(z1, z2), u0)
        return ca.mtimes(ju.T, ju)

    def _certificate_hessian(self, w: Any, p: Any, lay: Layout) -> Any:
        """:meth:`certificate_curvature` embedded in w (nw × nw, structurally only the û₀ block)."""
        k, nu = lay.u_at(0), self.nu
        out = ca.SX(lay.nw, lay.nw)
        out[k: k + nu, k: k + nu] = self.certificate_curvature(w[0:self.nx], w[k: k + nu], p)
        return out

    def certify(self, x0: NDArray[np.float64], u: NDArray[np.float64], xr0: NDArray[np.float64],
                acc0: NDArray[np.float64], xr1: NDArray[np.float64], acc1: NDArray[np.float64],
                centers: NDArray[np.float64] | None = None, *,
                project: bool = True, params: RuntimeParams | None = None,
                ) -> tuple[NDArray[np.float64], bs.Certificate]:
        """:func:`backstepping.certify`, σ from this NMPC's obstacles (``centers``; default: configured)
        with the λ, k of ``params`` (default: configured)."""
        cen = (self._default_centers if centers is None else np.asarray(centers, float)).reshape(-1, 3)
        rp = (self.default_params if params is None else params).select(self._kept)
        sigma = float(self._sigma(x0[0:3], list(cen), np, rp.obstacle_weight, rp.obstacle_sharpness))
        return bs.certify(x0, u, xr0, acc0, xr1, acc1, self.model, self.ctrl, sigma, project=project)

    def _build(self, n: int, kind: str | None = None) -> _Built:
        self.builds += 1
        nx, nu = self.nx, self.nu
        lay = Layout(n, 1 if self.stability else 0, nx, nu)
        solver_kind = kind or self.ctrl.solver
        if solver_kind == "fastrti":  # compiled (mavguide.control.fastrti); rti without a C compiler
            from mavguide.control import fastrti

            step = fastrti.build(self, n, lay, lambda q: ca.vertcat(
                *self.xr(q[0], q), *self.xr(q[0] + self.ctrl.dt_s, q)))
            if step is not None:  # solve() reads only ``fast`` and ``layout`` then
                return _Built(n, None, np.zeros(0), np.zeros(0), ca.DM(), ca.DM(), lay, step)
        nw = lay.nw
        w = ca.SX.sym("w", nw)
        p = ca.SX.sym("p", self.n_params)
        r, lin, g = self._residuals(w, p, lay)
        f = ca.dot(r, r) + ca.sum1(lin)
        nlp = {"x": w, "p": p, "f": f, "g": g}
        if solver_kind == "ipopt":
            cap = self.ctrl.time_limit_s or 0.8 * self.ctrl.dt_s
            opts: dict[str, Any] = {
                "print_time": False,
                "error_on_fail": False,
                "ipopt": {
                    "print_level": 0, "max_iter": self.ctrl.max_iter, "max_wall_time": cap,
                    "sb": "yes", "warm_start_init_point": "yes", "tol": 1e-8,
                    # the heavily weighted linear slack term would make ipopt's gradient-based
                    # scaling shrink the objective and stop early; s₀ must not go negative
                    "nlp_scaling_method": "none", "bound_relax_factor": 0.0,
                },
            }
            solver = ca.nlpsol(f"nmpc_ipopt_{n}", "ipopt", nlp, opts)
        else:
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", g.shape[0])
            jr = ca.jacobian(r, w)
            hess = lam_f * 2.0 * ca.mtimes(jr.T, jr) + 1e-8 * ca.SX.eye(nw)
            if self.mode == "discrete":
                hess = hess + lam_g[nx] * self._certificate_hessian(w, p, lay)
            hess_fn = ca.Function("gn_hess", [w, p, lam_f, lam_g], [hess])
            ng = [0] * (n + 1)
            if self.mode != "off":
                ng[0] = 1
            opts = {
                "hess_lag": hess_fn,
                "qpsol": "hpipm",
                "qpsol_options": {
                    "N": n, "nx": [nx] * (n + 1), "nu": [nu + lay.n_slack] + [nu] * (n - 1) + [0],
                    "ng": ng,
                    "error_on_fail": False, "print_time": False,
                    "hpipm": {"mode": "speed", "iter_max": 50, "warm_start": 0, "pred_corr": 0},
                },
                "max_iter": 1 if solver_kind in ("rti", "fastrti") else self.ctrl.max_iter,
                "max_iter_ls": 0,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "error_on_fail": False,
                "tol_pr": 1e-6,
                "tol_du": 1e-4,
            }
            solver = ca.nlpsol(f"nmpc_{solver_kind}_{n}", "sqpmethod", nlp, opts)
        lbx = np.full(nw, -np.inf)
        ubx = np.full(nw, np.inf)
        um = self.ctrl.u_max
        for i in range(n):
            k = lay.u_at(i)
            lbx[k: k + NU] = -um
            ubx[k: k + NU] = um
            if self.progress:  # the rate dτ/dt ∈ [0, max(s_max, s_boost)] (s_cap: a run-time top)
                lbx[k + NU] = 0.0
                ubx[k + NU] = self.rate_max
        if self.stability:
            lbx[lay.slack_at] = 0.0
            ubx[lay.slack_at] = SLACK_MAX
        ng_total = g.shape[0]
        lbg = np.zeros(ng_total)
        ubg = np.zeros(ng_total)
        if self.mode != "off":
            lbg[nx] = -SLACK_MAX  # the contraction row sits right after the first stage's dynamics
        fast = None
        if solver_kind in ("rti", "fastrti"):
            # One Function around the solver: a single numpy<->DM conversion each way per tick
            # (each costs tens of µs through the Python binding) and no stats() call.
            inp = ca.MX.sym("in", nx + self.n_params + nw + 1)
            x0_in, p_in = inp[0:nx], inp[nx: nx + self.n_params]
            w0_in, lam_in = inp[nx + self.n_params: nx + self.n_params + nw], inp[-1]
            lam0 = ca.MX.zeros(ng_total) if self.mode == "off" else ca.vertcat(
                ca.MX.zeros(nx), lam_in, ca.MX.zeros(ng_total - nx - 1))
            ub = ca.vertcat(x0_in, ca.DM(ubx[nx:]))
            if self.progress:  # the rate's box top: the run-time cap s_cap (p's last entry)
                mask = np.zeros(nw)
                mask[[lay.u_at(i) + NU for i in range(n)]] = 1.0
                ub = ub + ca.DM(mask) * (p_in[self.n_params - 1] - self.rate_max)
            sol = solver(x0=w0_in, p=p_in, lbx=ca.vertcat(x0_in, ca.DM(lbx[nx:])),
                         ubx=ub, lbg=ca.DM(lbg), ubg=ca.DM(ubg), lam_g0=lam0)
            lam_out = sol["lam_g"][nx] if self.mode != "off" else ca.MX(0.0)
            k0 = lay.u_at(0)
            xr0, acc0, xr1, acc1 = self._ref_pair(x0_in, sol["x"][k0: k0 + nu], p_in)
            # The QP's own constraints at its solution: g(w₀) + ∂g/∂w(w₀)·(w* − w₀), the
            # linearisation the QP solved around the guess w₀ (CasADi gives no QP status through
            # this wrapper): a solved QP meets its equalities to the QP tolerance at every stage,
            # a failed one does not
            dws = ca.SX.sym("dw", nw)
            glin = ca.Function("glin", [w, p, dws], [g + ca.jtimes(g, w, dws)])
            lin = glin(w0_in, p_in, sol["x"] - w0_in)
            fast = ca.Function(f"nmpc_rti_step_{n}", [inp],
                               [ca.vertcat(sol["x"], sol["f"], xr0, acc0, xr1, acc1, lam_out, lin)])
        return _Built(n, solver, lbx, ubx, ca.DM(lbg), ca.DM(ubg), lay, fast)

    def _rate_index(self, b: _Built) -> NDArray[np.intp]:
        """The rate ŝ_i's index in w at every stage of ``b`` (progress timing), kept per horizon."""
        k = self._rate_idx.get(b.n)
        if k is None:
            k = self._rate_idx[b.n] = np.array([b.layout.u_at(i) + NU for i in range(b.n)], dtype=np.intp)
        return k

    def built(self, n: int) -> _Built:
        """The cached solver for horizon ``n`` (built on first use)."""
        b = self._cache.get(n)
        if b is None:
            b = self._build(n)
            self._cache[n] = b
        return b

    def _retry_solver(self, n: int) -> _Built:
        """fastrti's second chance for horizon ``n``: the ``rti`` solver (cached under −n)."""
        b = self._cache.get(-n)
        if b is None:
            b = self._cache[-n] = self._build(n, "rti")
        return b

    def prebuild(self, n: int) -> int:
        """Build everything a tick at horizon ``n`` may need, so that no tick builds: the solver,
        and on the compiled ``fastrti`` path with ``controller.fastrti_retry_rti`` the ``rti``
        solver a tick whose active set does not settle is solved by.  Returns the builds made."""
        before = self.builds
        b = self.built(n)
        if hasattr(b.fast, "solve_plan") and self.ctrl.fastrti_retry_rti:
            self._retry_solver(n)
        return self.builds - before

    # ------------------------------------------------------------------ solving

    def initial_guess(self, x0: NDArray[np.float64], t_s: float, n: int, previous: Plan | None,
                      timing: tuple[float, float] | None = None, rate_prev: float = 1.0
                      ) -> NDArray[np.float64]:
        """w₀: the previous plan shifted by one step (resized to ``n``), or a rollout of h(x)
        (reference with the timing law ``timing`` = (v_t, φ); default the configured one).

        Progress timing (``x0`` then carries τ̂₀ = ``t_s``): the shifted τ̂ sequence is moved to
        start at ``t_s`` and the rates shift with the inputs; the rollout flies sat h(x) against
        the reference advancing at ``rate_prev`` (the last rate flown) from τ̂₀.  The shift is one
        tick then (the reference time does not tell wall time when the rate is 0)."""
        lay = self.built(n).layout
        nx, nu = self.nx, self.nu
        if previous is not None and previous.success and previous.horizon >= 1:
            shift = 1 if self.progress else max(1, round((t_s - previous.t_s) / self.ctrl.dt_s))
            iu = np.minimum(np.arange(n) + shift, previous.horizon - 1)
            ix = np.minimum(np.arange(n + 1) + shift, previous.horizon)
            us = np.empty((n, nu))
            xs = np.empty((n + 1, nx))
            us[:, 0:NU] = previous.u[iu]
            xs[:, 0:NX] = previous.x[ix]
            if self.progress:
                rates = previous.rate if previous.rate.size else np.full(previous.horizon, rate_prev)
                taus = (previous.progress_s if previous.progress_s.size
                        else previous.t_s + self.ctrl.dt_s * np.arange(previous.horizon + 1))
                us[:, NU] = np.clip(rates[iu], 0.0, self.rate_max)
                xs[:, NX] = taus[ix] - taus[ix[0]] + t_s
            # the measured yaw is wrapped: move the guess by 2πk so it continues from it,
            # or the first dynamics defect would carry a spurious 2π jump
            xs[:, 3] += 2.0 * math.pi * round((x0[3] - xs[0, 3]) / (2.0 * math.pi))
        else:
            xs = np.empty((n + 1, nx))
            us = np.empty((n, nu))
            x = x0[0:NX].copy()
            rate = min(max(rate_prev, 0.0), self.rate_max) if self.progress else 1.0
            for i in range(n):
                tau = t_s + i * self.ctrl.dt_s * rate
                xr, acc = self.reference.at_rate(tau, rate, timing=timing)
                us[i, 0:NU] = bs.saturate(bs.h(x, xr, acc, self.model, self.ctrl.alpha1, self.ctrl.alpha2),
                                          self.ctrl.u_max)
                xs[i, 0:NX] = x
                if self.progress:
                    us[i, NU] = rate
                    xs[i, NX] = tau
                x = step_np(x, us[i, 0:NU], self.model, self.ctrl.dt_s, self.ctrl.integrator)
            xs[n, 0:NX] = x
            if self.progress:
                xs[n, NX] = t_s + n * self.ctrl.dt_s * rate
        xs[0, 0:NX] = x0[0:NX]
        if self.progress:
            xs[0, NX] = t_s
        return lay.pack(xs, us)

    def solve(
        self,
        x0: ArrayLike,
        t_s: float,
        *,
        horizon: int | None = None,
        previous: Plan | None = None,
        obstacle_centers_m: ArrayLike | None = None,
        u_prev: ArrayLike | None = None,
        params: RuntimeParams | None = None,
        rate_prev: float | None = None,
        rate_min: float = 0.0,
        rate_cap: float | None = None,
    ) -> Plan:
        """Solve (8) from the measured state ``x0`` (8,) at reference time ``t_s`` (s).

        ``params``: the run-time parameters' values (weights, λ, k, timing law) for this tick,
        given for the obstacle sequence the NMPC was built with; default the configured ones.

        Progress timing: ``t_s`` is the current τ (pinned as τ̂₀) and ``rate_prev`` the rate dτ/dt
        flown last (default: the previous plan's first, else 0: the reference at rest); the plan's
        ``rate[0]`` is the one to fly now.  ``rate_min``: the patience floor s_min ∈ [0, s_max]
        (:class:`~mavguide.control.progress.Patience`; 0: none), a stiff one-sided cost on every
        stage's rate below it.  ``rate_cap``: the rate's box top s_cap on every stage, clamped to
        [s_max, max(s_max, progress_boost)] (default s_max).

        Never raises for numerical trouble: a failed or non-finite solve comes back with
        ``success = False`` and the caller falls back to h(x).
        """
        n = int(horizon or self.ctrl.horizon)
        xm = np.asarray(x0, dtype=float).reshape(NX)
        b = self.built(n)
        nx = self.nx
        centers = (self._default_centers if obstacle_centers_m is None
                   else np.asarray(obstacle_centers_m, float).reshape(-1))
        if u_prev is None:
            u_prev = previous.u0 if previous is not None and previous.success else np.zeros(NU)
        if rate_prev is None:
            rate_prev = previous.rate0 if previous is not None and previous.success else 0.0
        rp = self.default_params if params is None else params
        floor = min(max(float(rate_min), 0.0), self.rate_max) if math.isfinite(rate_min) else 0.0
        cap = self.rate_cap if rate_cap is None or not math.isfinite(rate_cap) else min(
            max(float(rate_cap), self.rate_cap), self.rate_max)
        p = self.param_vector(t_s, u_prev, centers, rp, float(rate_prev), floor, cap)
        timing = rp.timing()
        xfull = np.append(xm, t_s) if self.progress else xm
        w0 = self.initial_guess(xfull, t_s, n, previous, timing, float(rate_prev))
        if self.progress and cap < self.rate_max:  # the warm start inside this tick's box
            k_rate = self._rate_index(b)
            w0[k_rate] = np.minimum(w0[k_rate], cap)
        # the certificate row's multiplier of the last tick weights its curvature in this QP's
        # Hessian (λ ≥ 0 keeps the Hessian positive semi-definite; a failed tick restarts from 0)
        lam_prev = max(previous.multiplier, 0.0) if previous is not None and previous.success else 0.0
        if hasattr(b.fast, "solve_plan"):  # fastrti: the whole tick in C, failure by the QP's status
            plan: Plan = b.fast.solve_plan(xfull, p, w0, t_s, lam_prev)
            if plan.success or plan.status != "qp_max_iter" or not self.ctrl.fastrti_retry_rti:
                return plan
            # the active set did not settle (rare, far from the path with the box active at many
            # stages): this tick by rti (hpipm); the daemon prebuilds it (prebuild), an in-process
            # run builds it on first need
            b = self._retry_solver(n)
        nw = w0.size
        qp_residual = 0.0
        multiplier = 0.0
        try:
            if b.fast is not None:
                out = np.asarray(b.fast(np.concatenate([xfull, p, w0, [lam_prev]]))).ravel()
                wopt, cost = out[0:nw], float(out[nw])
                k = nw + 1
                xr0, acc0 = out[k: k + NX], out[k + NX: k + NX + NU]
                xr1, acc1 = out[k + NX + NU: k + 2 * NX + NU], out[k + 2 * NX + NU: k + 2 * NX + 2 * NU]
                multiplier = float(out[k + 2 * NX + 2 * NU])
                qp_residual = self._qp_residual(out[k + 2 * NX + 2 * NU + 1:], b)
                status, iters, solve_s, ok_status = "rti", 1, math.nan, True
            else:
                lbx, ubx = b.lbx.copy(), b.ubx.copy()
                lbx[0:nx] = xfull
                ubx[0:nx] = xfull
                if self.progress:  # the rate's box top: the cap s_cap
                    ubx[self._rate_index(b)] = cap
                assert b.solver is not None
                extra: dict[str, Any] = {}
                if self.ctrl.solver == "sqp" and self.mode != "off":
                    # the Gauss–Newton Hessian's certificate curvature starts from the last multiplier
                    lam0 = np.zeros(b.lbg.shape[0])
                    lam0[nx] = lam_prev
                    extra["lam_g0"] = lam0
                sol = b.solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=b.lbg, ubg=b.ubg, **extra)
                stats = b.solver.stats()
                wopt, cost = np.asarray(sol["x"]).ravel(), float(sol["f"])
                if self.mode != "off":
                    multiplier = float(np.asarray(sol["lam_g"]).ravel()[nx])
                r0 = float(wopt[b.layout.u_at(0) + NU]) if self.progress else 1.0
                xr0, acc0, xr1, acc1 = self.ref_pair_np(t_s, r0, timing)
                status = str(stats.get("return_status", "unknown"))
                iters = int(stats.get("iter_count", 0))
                solve_s = float(stats["t_wall_total"]) if "t_wall_total" in stats else float(
                    sum(v for k, v in stats.items() if k.startswith("t_wall_")))
                ok_status = self._status_ok(status, stats)
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN in a Function)
            return self._failed(xm, t_s, n, f"error: {exc}".splitlines()[0])
        xf, uf, slack = b.layout.unpack(wopt)
        x, u = xf[:, 0:NX].copy(), uf[:, 0:NU].copy()
        finite = bool(np.all(np.isfinite(wopt)))
        contraction = (bs.contraction(xm, u[0], xr0, acc0, self.model, self.ctrl.alpha1, self.ctrl.alpha2)
                       if finite else math.nan)
        # the whole plan, every stage: a failed QP leaves garbage anywhere, and the plan is the
        # next tick's warm start
        in_box = finite and bool(np.all(np.abs(u) <= self.ctrl.u_max * (1.0 + 1e-6) + 1e-9))
        if self.progress and in_box:
            rates = uf[:, NU]
            in_box = bool(np.all(rates >= -1e-9) and np.all(rates <= self.rate_max * (1.0 + 1e-6) + 1e-9))
        if not finite:
            status = "nonfinite"
        elif not in_box:
            status = "outside_box"
        elif b.fast is not None and not qp_residual <= QP_RESIDUAL_TOL * (1.0 + float(np.max(np.abs(wopt)))):
            # the QP's own (linearised) dynamics and contraction row at its solution, all stages
            status, ok_status = "qp_failed", False
        elif self.stability and (contraction > slack + self._margin(xm, xr0, acc0)
                                 + 1e-6 * (1.0 + abs(contraction))):
            # (7e) is linear in û₀ for the pinned x̂₀, so any solved QP step satisfies it up to
            # the slack; a violation means the QP did not solve
            status = "qp_failed" if b.fast is not None else f"{status}, (7e) violated"
            ok_status = False
        elif b.fast is not None and self.first_stage_defect(xf, uf) > self._defect_tol:
            # with x̂₀ pinned, the Euler step is linear in û₀, so a solved QP meets the first
            # stage's dynamics to round-off (measured ≤ 1e-12 in every scenario); a larger
            # defect means the QP did not solve (the rti path has no solver status to read)
            status, ok_status = "qp_failed", False
        success = finite and in_box and ok_status
        cert = None
        if success and self.mode == "discrete":
            u0, cert = self.certify(xm, u[0], xr0, acc0, xr1, acc1, centers, params=rp)
            if cert.scale < 1.0:
                # the flown û₀ is the projected one (the rate ŝ₀ kept); keep the plan consistent
                # for the warm start
                u[0] = u0
                x[1] = step_np(xm, u0, self.model, self.ctrl.dt_s, self.ctrl.integrator)
                contraction = bs.contraction(xm, u0, xr0, acc0, self.model, *self._alpha)
        extra_plan: dict[str, Any] = {}
        if self.progress:
            taus = xf[:, NX].copy()
            taus[0] = t_s  # pinned (the solver returns it to round-off)
            extra_plan = {"progress_s": taus, "rate": np.clip(uf[:, NU], 0.0, self.rate_max)}
        return Plan(
            status=status, success=success, u=u, x=x, t_s=t_s, horizon=n,
            iterations=iters, solve_s=solve_s, slack=max(slack, 0.0), contraction=contraction,
            cost=cost if finite else math.nan, xr0=xr0, acc0=acc0, xr1=xr1, acc1=acc1, certificate=cert,
            multiplier=multiplier if math.isfinite(multiplier) else 0.0, **extra_plan,
        )

    def ref_pair_np(self, t_s: float, rate: float, timing: tuple[float, float] | None = None
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                               NDArray[np.float64]]:
        """Numeric :meth:`_ref_pair`: (x_r, η̈_r) at ``t_s`` and one step later, the reference
        advancing at ``rate`` (dτ/dt; ignored for a clock NMPC, which advances at 1), with the
        timing law ``timing`` = (v_t, φ) (default the configured one)."""
        dt = self.ctrl.dt_s
        if not self.progress:
            rate = 1.0
        xr0, acc0 = self.reference.at_rate(t_s, rate, timing=timing)
        xr1, acc1 = self.reference.at_rate(t_s + dt * rate, rate, timing=timing)
        return xr0, acc0, xr1, acc1

    @property
    def _defect_tol(self) -> float:
        # RK4 is not linear in û₀ (ψ moves inside the step): allow its linearisation error
        return 1e-6 if self.ctrl.integrator == "euler" else 1e-3

    def first_stage_defect(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> float:
        """max |x̂₁ − F_δ(x̂₀, û₀)| of a plan (yaw difference wrapped): the (8b) residual of stage 0
        (with τ̂₁ − τ̂₀ − δŝ₀ under progress timing when ``x``, ``u`` carry τ̂ and ŝ)."""
        d = x[1, 0:NX] - step_np(x[0, 0:NX], u[0, 0:NU], self.model, self.ctrl.dt_s, self.ctrl.integrator)
        d[3] = math.remainder(float(d[3]), 2.0 * math.pi)
        out = float(np.max(np.abs(d)))
        if x.shape[1] > NX and u.shape[1] > NU:
            out = max(out, abs(float(x[1, NX] - x[0, NX] - self.ctrl.dt_s * u[0, NU])))
        return out

    def _qp_residual(self, lin: NDArray[np.float64], b: _Built) -> float:
        """Largest violation of the QP's linearised constraints at its solution (``lin`` = g(w₀) +
        ∂g/∂w(w₀)·(w* − w₀), one entry per row of g): |row| for the dynamics rows, the excess over
        the bounds for the contraction row (row ``nx`` when there is one).  NaN propagates."""
        if lin.size == 0:
            return 0.0
        viol = np.abs(lin)
        if self.mode != "off":
            k = self.nx
            lo, hi = float(b.lbg[k]), float(b.ubg[k])
            viol[k] = max(lin[k] - hi, lo - lin[k], 0.0)
        return float(np.max(viol))

    def _margin(self, x0: NDArray[np.float64], xr0: NDArray[np.float64], acc0: NDArray[np.float64]) -> float:
        """(1 − β)(α₁‖z₁‖² + α₂‖z₂‖²): how far above 0 the contraction may be (β = contraction_rate)."""
        beta = self.ctrl.contraction_rate
        if beta >= 1.0:
            return 0.0
        a1, a2 = self.ctrl.alpha1, self.ctrl.alpha2
        z1, z2, _ = bs.errors(x0, xr0, acc0, a1, a2)
        return float((1.0 - beta) * (a1 * z1 @ z1 + a2 * z2 @ z2))

    def _status_ok(self, status: str, stats: dict[str, Any]) -> bool:
        """Whether the ``sqp`` / ``ipopt`` outcome is usable (``rti`` never gets here: its fast
        path has no stats).  An iteration cap counts as usable (a sub-optimal plan is
        acceptable, Remark 3.3); the box, finiteness and (7e) are checked separately in
        :meth:`solve`."""
        if self.ctrl.solver == "ipopt":
            return bool(stats.get("success")) or status in (
                "Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
        return bool(stats.get("success")) or status == "Maximum_Iterations_Exceeded"

    def _failed(self, x0: NDArray[np.float64], t_s: float, n: int, status: str) -> Plan:
        return Plan(
            status=status, success=False, u=np.full((n, NU), np.nan), x=np.tile(x0, (n + 1, 1)),
            t_s=t_s, horizon=n, iterations=0, solve_s=math.nan, slack=math.nan,
            contraction=math.nan, cost=math.nan,
        )
