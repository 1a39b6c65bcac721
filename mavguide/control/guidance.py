"""One control step: measured state + reference time -> command, plan and diagnostics.

This is the one function the daemon calls each tick (and the scenarios in-process).  The NMPC
(8) is tried first; a failed solve, a non-finite result or an input outside the box falls
back to the backstepping law h(x) (17) saturated to u_max — always finite and in the box.
``controller = "lbsc"`` uses h(x) alone (the paper's baseline).  ENU/FLU frame.  Pure.

Timing (``reference.timing``): ``t_s`` is the reference time τ (θ = v_t·τ + φ).  Under
``"clock"`` the caller passes the time since engage and the reference advances at dτ/dt = 1.
Under ``"progress"`` the caller keeps τ (:class:`~mavguide.control.progress.ProgressClock`): each
step returns the rate dτ/dt it flies (``StepResult.rate``: the NMPC's first-stage ŝ₀; h(x) keeps
the rate it is given), and the caller advances τ by it.  Every guarantee is stated against the
reference at the current τ advancing at the step's rate: h(x) (17) gives V̇ = −α₁‖z₁‖² − α₂‖z₂‖²
(16) against it for any constant rate ≥ 0 (the augmentation of S(θ(τ + s·t)) is C² in t), and
the discrete certificate's bound is built from sat h(x) against the same reference, so the flown
command meets it.  While the rate does not change (the vehicle not held back: ŝ₀ at its bound
s_max), consecutive ticks measure V against one reference and V decreases as under the clock.
The patience floor (``rate_min``, :class:`~mavguide.control.progress.Patience`) only moves the
rate the plan picks; the reference is the same S(θ(τ)) advancing at it, so the statements hold
unchanged with it on (tests/unit/test_progress_patience.py).  So does the obstacle boost
(:meth:`Guidance.rate_cap`, ``controller.progress_boost``): it only raises the box top of the rate
the plan picks (tests/unit/test_progress_boost.py).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Config, ObstacleConfig, StabilityMode
from mavguide.control import backstepping as bs
from mavguide.control.model import NU, NX
from mavguide.control.nmpc import Nmpc, Plan
from mavguide.control.obstacles import activation, clearance
from mavguide.control.progress import NEAR_SIGMA, Hold
from mavguide.control.reference import Reference, contour_lag, mean_speed_m_s, validate_config
from mavguide.control.runtime import RuntimeParams

__all__ = ["Diagnostics", "Guidance", "StepResult"]


@dataclass(frozen=True, slots=True)
class Diagnostics:
    """What one step did.

    ``t_p_s`` is the wall time of the NMPC solve measured with the injected ``clock``
    (else the solver's own statistic, NaN for the rti fast path; NaN for h(x)).  ``lyapunov`` is V (14) at the
    state, ``lyapunov_rate`` V̇ (19) under the command actually returned, ``contraction``
    the left side of (7e) for it (≤ 0: (7e) holds).  ``clearance_m`` is min(distance − r_s)
    over the configured obstacles (None when there are none).

    The discrete contraction certificate is evaluated every tick for the command actually
    returned, whatever the stability mode: ``certificate_bound`` on V(x̂₁) (see
    :func:`mavguide.control.backstepping.certificate_bound`), ``certificate_v1`` the model's
    V(F_δ(x, u)), ``certificate_holds`` v1 ≤ bound, ``certificate_scale`` the factor s of the
    projection toward sat h(x) (1 = the plan's û₀ unchanged; NaN when nothing was projected because
    the mode is not ``"discrete"`` or h(x) flew).
    """

    t_s: float
    status: str
    fallback: bool
    horizon: int
    iterations: int
    t_p_s: float
    slack: float
    lyapunov: float
    lyapunov_rate: float
    contraction: float
    clearance_m: float | None
    reason: str = ""
    certificate_bound: float = math.nan
    certificate_v1: float = math.nan
    certificate_holds: bool = False
    certificate_scale: float = math.nan
    #: the controller's own end of the flight ("" while it goes on): non-empty, the loop exits
    #: after the tick that flew this step, with this text as the exit reason (the identification
    #: excitation's "excitation complete" or its abort after the hold)
    finished: str = ""


@dataclass(frozen=True, slots=True)
class StepResult:
    """Command u = [u_x, u_y, u_z, u_ψ] (m/s, rad/s; FLU, z up, CCW), the plan, diagnostics, and
    the rate dτ/dt at which the reference time advances while the command flies (progress timing;
    1 under the clock)."""

    command: NDArray[np.float64]
    plan: Plan | None
    diag: Diagnostics
    rate: float = 1.0  # dτ/dt of the reference time during this step (v_θ/v_t; 1 under the clock)
    #: progress timing, the NMPC's steps: what :class:`~mavguide.control.progress.Patience` needs
    hold: Hold | None = None


class Guidance:
    """The guidance law of a configuration.

    Parameters
    ----------
    cfg
        The whole configuration (model, controller, reference, obstacles).
    controller
        ``"nmpc"`` (NMPC with h(x) fallback) or ``"lbsc"`` (h(x) alone).
    stability, obstacle_penalty
        Per-run switches of the paper's comparisons (``stability`` overrides
        ``controller.stability``: "discrete", "paper" or "off").
    clock
        Optional monotonic clock (s), e.g. ``time.perf_counter``, to time the solve; the
        guidance itself never reads a clock.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        controller: Literal["nmpc", "lbsc"] = "nmpc",
        stability: StabilityMode | None = None,
        obstacle_penalty: bool = True,
        reference: Reference | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.cfg = cfg
        self._clock = clock
        self.controller = controller
        self.reference = reference or validate_config(cfg)  # ConfigError naming file/key
        c = cfg.controller
        self._alpha = (c.alpha1, c.alpha2)
        self.u_max = c.u_max
        self.nmpc: Nmpc | None = None
        if controller == "nmpc":
            self.nmpc = Nmpc(
                cfg.model, c, self.reference, cfg.obstacles if obstacle_penalty else (),
                stability=stability,
            )
        self.obstacle_penalty = obstacle_penalty
        #: the run-time parameters' configured values (weights, λ, k of ``cfg.obstacles``, timing law)
        self.default_params = RuntimeParams.of(
            c, cfg.obstacles, self.reference.cfg.speed,
            path_speed_m_s=mean_speed_m_s(self.reference) if c.rate_speed_m_s is not None else None)
        # σ of the certificate: the obstacles this law sees (the NMPC's; LBSC: the configured ones)
        if self.nmpc is not None:
            self._cert_idx: tuple[int, ...] = self.nmpc._kept if obstacle_penalty else ()
        else:
            self._cert_idx = tuple(j for j, ob in enumerate(cfg.obstacles) if ob.weight > 0.0)
        self._cert_obstacles = tuple(cfg.obstacles[j] for j in self._cert_idx)
        self.progress = cfg.reference.timing == "progress"
        self.rate_max = cfg.reference.rate_max

    @property
    def rate_top(self) -> float:
        """The largest rate a step may fly: s_max, or the obstacle boost when larger and the NMPC
        has an obstacle it can act beside (LBSC, or no obstacle: s_max)."""
        if self.nmpc is None or not self.nmpc.obstacles:
            return self.rate_max
        return max(self.rate_max, self.cfg.controller.progress_boost)

    def _params(self, params: RuntimeParams | None) -> RuntimeParams:
        rp = self.default_params if params is None else params
        if len(rp.obstacle_weight) != len(self.cfg.obstacles):
            raise ValueError(f"run-time parameters for {len(rp.obstacle_weight)} obstacles, the "
                             f"configuration has {len(self.cfg.obstacles)}")
        return rp

    def fallback(self, x: ArrayLike, t_s: float, *,
                 status: str = "lbsc", reason: str = "", horizon: int = 0,
                 params: RuntimeParams | None = None, rate: float = 1.0) -> StepResult:
        """h(x) saturated to u_max: the always-feasible command (also the LBSC controller).
        ``params``: the run-time parameters (the timing law of the reference; λ, k of the
        certificate's σ); default the configured ones.

        Progress timing: against the reference at τ = ``t_s`` advancing at ``rate`` (clamped to
        [0, max(s_max, progress_boost)]; the caller passes the last rate flown, so a late solve
        keeps the progress going as it was, boosted or not, and a waiting reference keeps waiting);
        the result carries that rate.
        Under the clock ``rate`` is ignored (1)."""
        rp = self._params(params)
        xm = np.asarray(x, float).reshape(NX)
        if not np.all(np.isfinite(xm)):
            return self._invalid(t_s)
        rate = min(max(float(rate), 0.0), self.rate_top) if self.progress else 1.0
        if not math.isfinite(rate):
            rate = 0.0
        xr, acc = self.reference.at_rate(t_s, rate, timing=rp.timing())
        u = bs.saturate(bs.h(xm, xr, acc, self.cfg.model, *self._alpha), self.u_max)
        if not np.all(np.isfinite(u)):
            return self._invalid(t_s)
        return StepResult(u, None, self._diag(xm, u, xr, acc, t_s, status, self.controller == "nmpc",
                                              horizon, 0, math.nan, 0.0, reason, params=rp, rate=rate), rate)

    def step(
        self,
        x: ArrayLike,
        t_s: float,
        previous: Plan | None = None,
        *,
        horizon: int | None = None,
        u_prev: ArrayLike | None = None,
        params: RuntimeParams | None = None,
        rate_prev: float | None = None,
        rate_min: float = 0.0,
        obstacle_centers_m: ArrayLike | None = None,
    ) -> StepResult:
        """One guidance step from state ``x`` (8,) at reference time ``t_s`` (s; the time since
        engage under the clock, the current τ under progress timing).

        ``previous``: the warm start; ``u_prev`` (4,) FLU: the last command sent, û₋₁ of the rate
        term ``controller.r_rate_diag`` (default ``previous.u0``, zero without a plan: right when
        every command sent is the plan's, as in-process; the daemon passes the one it sent).
        ``params``: the run-time parameters of this tick (Q, R, R_Δ, λ and k of each of
        ``cfg.obstacles``, the timing law), passed into the built problem (no rebuild);
        default the configured ones.
        ``rate_prev``: progress timing, the rate dτ/dt flown last (the NMPC's Δv_θ term and the
        fallback's rate; default: ``previous``'s first rate, else 0 — the reference at rest).
        ``rate_min``: progress timing, the patience floor s_min of this tick
        (:class:`~mavguide.control.progress.Patience`; 0: none); ignored where the path ahead is
        blocked (:meth:`path_blocked`: the reference waits there).  The result's ``hold`` tells
        the patience about this tick.
        The LBSC controller has no rate to decide: under progress it flies the reference
        advancing at s_max (the clock at max_speed).
        ``obstacle_centers_m`` (m, 3): where each of ``cfg.obstacles`` is now (ENU, m; default the
        configured centres): a moving obstacle, passed into the built problem (no rebuild); the
        diagnostics' clearance uses them too."""
        rp = self._params(params)
        xm = np.asarray(x, float).reshape(NX)
        if not np.all(np.isfinite(xm)) or not math.isfinite(t_s):
            return self._invalid(t_s)
        if rate_prev is None or not math.isfinite(rate_prev):
            rate_prev = previous.rate0 if previous is not None and previous.success else 0.0
        if self.nmpc is None:
            return self.fallback(xm, t_s, params=rp, rate=self.rate_max)
        n = horizon or self.cfg.controller.horizon
        nmpc_params = rp if self.obstacle_penalty else dataclasses.replace(
            rp, obstacle_weight=(), obstacle_sharpness=())
        centers = None
        obstacles = self.cfg.obstacles
        if obstacle_centers_m is not None:
            cen = np.asarray(obstacle_centers_m, float).reshape(len(self.cfg.obstacles), 3)
            centers = cen[list(self.nmpc._kept)].reshape(-1) if self.obstacle_penalty else np.zeros(0)
            obstacles = tuple(dataclasses.replace(ob, center_m=(float(c[0]), float(c[1]), float(c[2])))
                              for ob, c in zip(self.cfg.obstacles, cen, strict=True))
        hold = None
        rate_cap = None
        if self.progress:
            hold = self.hold(xm, t_s, obstacles if self.obstacle_penalty else (), rp)
            if hold.blocked:
                rate_min = 0.0
            rate_cap = self.rate_cap(hold, rate_prev, rate_min)
        t0 = self._clock() if self._clock else 0.0
        plan = self.nmpc.solve(xm, t_s, horizon=n, previous=previous, u_prev=u_prev, params=nmpc_params,
                               rate_prev=rate_prev if self.progress else None,
                               rate_min=rate_min if self.progress else 0.0, rate_cap=rate_cap,
                               obstacle_centers_m=centers)
        t_p = self._clock() - t0 if self._clock else plan.solve_s
        if not plan.success:
            return self.fallback(xm, t_s, status=plan.status,
                                 reason=f"NMPC {plan.status}: fell back to h(x)", horizon=n, params=rp,
                                 rate=rate_prev)
        u = np.clip(plan.u0, -self.u_max, self.u_max)  # remove solver round-off beyond the box
        rate = plan.rate0 if self.progress else 1.0
        return StepResult(u, plan, self._diag(xm, u, plan.xr0, plan.acc0, t_s, plan.status, False, n,
                                              plan.iterations, t_p, plan.slack, "", plan=plan, params=rp,
                                              rate=rate, obstacles=obstacles), rate, hold)

    def rate_cap(self, hold: Hold, rate_prev: float, rate_min: float = 0.0) -> float:
        """The cap s_cap on the NMPC's rate this tick (progress timing): ``controller.progress_boost``
        while the obstacle penalty acts at the vehicle (σ ≥ :data:`NEAR_SIGMA`), the path ahead is
        clear and the patience floor is off; else s_max — reached from a boosted rate no faster than
        the progress reward speeds the reference up (q_v/(2q_Δ) m/s per tick), so the reference's
        speed is not cut in one step."""
        c = self.cfg.controller
        boost = c.progress_boost
        if boost <= self.rate_max:
            return self.rate_max
        if not hold.blocked and hold.sigma >= NEAR_SIGMA and rate_min <= 0.0:
            return boost
        if c.progress_rate_weight <= 0.0:
            return self.rate_max
        slew = c.progress_weight / (2.0 * c.progress_rate_weight * self.reference.cfg.speed)
        prev = rate_prev if math.isfinite(rate_prev) else 0.0
        return min(max(prev - slew, self.rate_max), boost)

    def path_blocked(self, t_s: float, obstacles: Sequence[ObstacleConfig], *, samples: int = 41,
                     timing: tuple[float, float] | None = None) -> bool:
        """Whether the path ahead of θ(τ = ``t_s``) enters the safety region of one of
        ``obstacles`` (their current positions, the path frame, ENU m) within
        ``controller.hold_lookahead_m`` of path length (and before the path's end): ``samples``
        points of S over that stretch, the arc length summed along them; ``timing`` the timing law
        (v_t, φ), default the configured one."""
        if not obstacles:
            return False
        look = self.cfg.controller.hold_lookahead_m
        end = self.reference.cfg.duration_s
        xr, _ = self.reference.at(min(t_s, end), timing=timing)
        round_ = all(ob.shape != "polygon" and not ob.inclusion for ob in obstacles)
        if round_:
            # a point within `look` of path length from S(θ) is within `look` of it in a straight
            # line, and a sphere's or cylinder's clearance ‖p − c‖ − r_s changes by at most the
            # distance p moves: an r_s farther than `look` from S(θ) is not entered (exact; the
            # sampling below costs about a clock step, so most ticks skip it)
            c0 = clearance(xr[0:3], obstacles)
            if c0 is not None and c0 > look:
                return False
        speed = math.hypot(float(xr[4]), float(xr[6]))  # ‖ṗ_r‖ at rate 1 (m/s)
        span = min(2.0 * look / max(speed, 1e-3), max(end - t_s, 0.0))
        if span <= 0.0:
            return False
        pos = self.reference.positions(t_s + np.linspace(0.0, span, samples), timing=timing)
        # the arc length along the samples (np.linalg.norm's own sum, without its checks); the
        # first point (arc 0) is always near
        seg = pos[1:] - pos[:-1]
        seg *= seg
        near = pos[np.concatenate(([True], np.cumsum(np.sqrt(seg[:, 0] + seg[:, 1] + seg[:, 2])) <= look))]
        if round_:  # every sampled point at once: ‖q − c‖ ≤ r_s for some obstacle
            for ob in obstacles:
                d = near - ob.center_m
                d *= d
                d2 = d[:, 0] + d[:, 1] + d[:, 2] if ob.shape == "sphere" else d[:, 0] + d[:, 1]
                if (np.sqrt(d2) - ob.safe_radius_m <= 0.0).any():
                    return True
            return False
        for q in near:
            c = clearance(q, obstacles)
            if c is not None and c <= 0.0:
                return True
        return False

    def hold(self, x: NDArray[np.float64], t_s: float, obstacles: Sequence[ObstacleConfig],
             params: RuntimeParams | None = None) -> Hold:
        """The tick's :class:`~mavguide.control.progress.Hold` at state ``x`` (8,) and τ = ``t_s``:
        the lag against S(θ(τ)), whether the path ahead is blocked, σ of ``obstacles`` (at their
        current positions; λ, k of ``params``) at the vehicle."""
        rp = self.default_params if params is None else params
        xr, _ = self.reference.at(t_s, timing=rp.timing())
        _, lag = contour_lag(x[0:3], xr)
        sigma = 0.0
        if obstacles:
            sigma = float(activation(x[0:3], obstacles, weights=rp.obstacle_weight,
                                     sharpness=rp.obstacle_sharpness))
        return Hold(lag_m=float(lag), blocked=self.path_blocked(t_s, obstacles, timing=rp.timing()),
                    sigma=sigma)

    def _diag(self, x: NDArray[np.float64], u: NDArray[np.float64], xr: NDArray[np.float64],
              acc: NDArray[np.float64], t_s: float, status: str, fallback: bool, horizon: int,
              iterations: int, t_p: float, slack: float, reason: str, *, plan: Plan | None = None,
              params: RuntimeParams | None = None, rate: float = 1.0,
              obstacles: Sequence[ObstacleConfig] | None = None) -> Diagnostics:
        rp = self.default_params if params is None else params
        v, vdot, con = bs.lyapunov_summary(x, u, xr, acc, self.cfg.model, *self._alpha)
        cert = plan.certificate if plan is not None else None
        if cert is None:
            if plan is not None:
                xr1, acc1 = plan.xr1, plan.acc1
            else:
                xr1, acc1 = self.reference.at_rate(t_s + self.cfg.controller.dt_s * rate, rate,
                                                   timing=rp.timing())
            sel = rp.select(self._cert_idx)
            sigma = float(activation(x[0:3], self._cert_obstacles, weights=sel.obstacle_weight,
                                     sharpness=sel.obstacle_sharpness))
            _, cert = bs.certify(x, u, xr, acc, xr1, acc1, self.cfg.model, self.cfg.controller, sigma,
                                 project=False)
            scale = math.nan
        else:
            scale = cert.scale
        return Diagnostics(
            t_s=t_s, status=status, fallback=fallback, horizon=horizon, iterations=iterations,
            t_p_s=t_p, slack=slack, lyapunov=v, lyapunov_rate=vdot, contraction=con,
            clearance_m=clearance(x[0:3], self.cfg.obstacles if obstacles is None else obstacles),
            reason=reason, certificate_bound=cert.bound, certificate_v1=cert.v1,
            certificate_holds=cert.holds, certificate_scale=scale,
        )

    def _invalid(self, t_s: float) -> StepResult:
        """A non-finite state or time: command zero velocity, never a computed one (and, under
        progress timing, the reference waits: rate 0)."""
        nan = math.nan
        return StepResult(np.zeros(NU), None, rate=0.0 if self.progress else 1.0, diag=Diagnostics(
            t_s=t_s, status="invalid_state", fallback=True, horizon=0, iterations=0, t_p_s=nan,
            slack=nan, lyapunov=nan, lyapunov_rate=nan, contraction=nan, clearance_m=None,
            reason="non-finite state or time: zero command",
        ))
