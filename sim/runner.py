"""The one in-process closed loop: a plant, a controller, a fixed sampling period, a trace.

Scenarios (``mavguide scenario``), the solve-time benchmark (``mavguide bench``), the sweep
(``mavguide sweep``) and the tests fly through :func:`fly`; :func:`summarize` turns its
:class:`RunTrace` into the ``summary.json`` entry (:func:`mavguide.control.metrics.summarize`,
the same definitions as the daemon's flight summary).

Contracts (ENU/FLU frame, SI units):

- a :class:`Plant` has a true ``state`` (8,), ``measure()`` (what the controller sees, noise
  included), ``step(u, dt_s)`` and ``wind()`` (m/s, ENU) — :class:`mavguide_sim.vehicle.TruthVehicle`;
- a :class:`LoopController` has ``reset(x0)`` and ``step(x, t_s) -> Tick``; :class:`GuidanceLoop`
  is mavguide's guidance law (NMPC or h(x)) with Algorithm 1 and the previous plan as warm start.

Over a simulated link (``mavguide evaluate``) the plant is :class:`mavguide_sim.linked.LinkedPlant`
(its ``measure()`` is the telemetry samples that arrived, rows ``[t_taken_s, state (8,)]``) and
the controller :class:`CompensatedLoop` (the :class:`DelayCompensator` in front of the guidance
law), both built from one :class:`mavguide_sim.linked.LinkSpec` by :func:`linked_loop`.

At sample k (t = k·δ): measure, step the controller, record the true state, then advance the
plant by δ under the command (not after the last sample).  Nothing here reads a clock: the
controller's solve time comes from the injected ``clock`` of :class:`GuidanceLoop`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Hashable, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mavguide.config import Config, ModelParams, ObstacleConfig, RunConfig
from mavguide.control.estimation import DelayCompensator
from mavguide.control.guidance import Guidance
from mavguide.control.horizon import HorizonPolicy
from mavguide.control.metrics import SUMMARY_KEYS, certificate_summary, progress_summary
from mavguide.control.metrics import summarize as summarize_arrays
from mavguide.control.nmpc import Plan
from mavguide.control.obstacles import clearance
from mavguide.control.progress import ProgressClock
from mavguide.control.reference import Reference, contour_lag
from mavguide_sim.linked import LinkedPlant, LinkSpec
from mavguide_sim.vehicle import TruthVehicle

__all__ = [
    "SUMMARY_KEYS",
    "CompensatedLoop",
    "GuidanceLoop",
    "LoopController",
    "Plant",
    "RunTrace",
    "Tick",
    "estimate_rmse",
    "fly",
    "link_spec",
    "linked_loop",
    "make_plant",
    "run_config",
    "run_variant",
    "summarize",
]


@dataclass(frozen=True, slots=True)
class Tick:
    """What a controller did at one sample.

    ``command`` (4,) FLU (m/s, rad/s); ``horizon`` N used (0 for h(x) alone); ``fallback`` it flew
    h(x) (or failed); ``slack`` of (7e) (NaN: none); ``solve_s`` wall time of the step (s, NaN
    when not timed); ``iterations`` of the solver.  ``progress_s``: the reference time τ (s, θ =
    v_t·τ) of the step under ``reference.timing = "progress"`` (NaN: the clock, τ = t), ``rate``
    the dτ/dt it flies until the next sample.
    """

    command: NDArray[np.float64]
    horizon: int = 0
    fallback: bool = False
    slack: float = math.nan
    lyapunov: float = math.nan
    lyapunov_rate: float = math.nan
    status: str = ""
    iterations: int = 0
    solve_s: float = math.nan
    cert_bound: float = math.nan   # the discrete certificate's bound on V(x̂₁)
    cert_v1: float = math.nan      # the model's V(x̂₁) under the command
    cert_scale: float = math.nan   # projection factor toward sat h (NaN: none)
    progress_s: float = math.nan   # the reference time τ the command was computed for (NaN: the tick's t)
    rate: float = 1.0              # dτ/dt flown during the step (v_θ/v_t; 1 under the clock)
    estimate_pos_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # the front end's p̂(t)


class LoopController(Protocol):
    """A controller of the closed loop."""

    def reset(self, x0: NDArray[np.float64]) -> None:
        """Forget the previous plan / warm start before a run from state ``x0`` (8,)."""

    def step(self, x: NDArray[np.float64], t_s: float) -> Tick:
        """The command for measured state ``x`` (8,) at reference time ``t_s`` (s)."""
        ...


class Plant(Protocol):
    """The vehicle of the closed loop.

    ``measure()`` is what the controller sees at a sample: the measured state (8,) for a direct
    plant, the telemetry samples that arrived (n, 9) for :class:`mavguide_sim.linked.LinkedPlant`.
    """

    @property
    def state(self) -> NDArray[np.float64]:
        """True state (8,)."""
        ...

    def measure(self) -> NDArray[np.float64]:
        """What the controller sees now, noise included (the same until the next ``step``)."""
        ...

    def step(self, u: Any, dt_s: float) -> None:
        """Advance by ``dt_s`` (s) under command ``u`` (4,)."""

    def wind(self, t_s: float | None = None) -> NDArray[np.float64]:
        """Wind velocity (3,) (m/s, ENU) now."""
        ...


class GuidanceLoop:
    """:class:`Guidance` as a :class:`LoopController`: previous plan as warm start, Algorithm 1.

    The step is timed with ``clock`` (s; e.g. ``time.perf_counter``; None: not timed and N
    stays fixed); the time feeds Algorithm 1 when the configuration leaves the horizon adaptive.
    """

    def __init__(self, guidance: Guidance, *, clock: Callable[[], float] | None = None) -> None:
        self.guidance = guidance
        c = guidance.cfg
        self._clock = clock
        self._policy = HorizonPolicy.from_config(c.horizon, c.controller.dt_s)
        self._n0 = c.controller.horizon
        self._n = self._n0
        self._plan: Plan | None = None
        self.progress = ProgressClock(c.reference.timing, c.reference.duration_s)

    def reset(self, x0: NDArray[np.float64]) -> None:
        """Start without a previous plan at the configured N (and τ = 0 at rest)."""
        self._plan = None
        self._n = self._n0
        self.progress.reset()

    def step(self, x: NDArray[np.float64], t_s: float) -> Tick:
        """One ``Guidance.step`` with the previous plan; then Algorithm 1 with the step's time.
        Progress timing: at τ(t_s) with the last rate, which the step's rate then replaces."""
        g = self.guidance
        n = self._n
        pc = self.progress
        tau = pc.tau(t_s)
        t0 = self._clock() if self._clock else 0.0
        if pc.progress:
            res = g.step(x, tau, self._plan, horizon=n, rate_prev=pc.rate)
        else:
            res = g.step(x, t_s, self._plan, horizon=n)
        t_p = self._clock() - t0 if self._clock else math.nan
        self._plan = res.plan
        pc.set_rate(t_s, res.rate)
        d = res.diag
        if g.nmpc is not None and math.isfinite(t_p):
            self._n = self._policy.next_n(n, t_p)
        return Tick(command=res.command, horizon=n if g.nmpc is not None else 0, fallback=d.fallback,
                    slack=d.slack, lyapunov=d.lyapunov, lyapunov_rate=d.lyapunov_rate, status=d.status,
                    iterations=d.iterations, solve_s=t_p, cert_bound=d.certificate_bound,
                    cert_v1=d.certificate_v1, cert_scale=d.certificate_scale,
                    progress_s=tau if pc.progress else math.nan, rate=res.rate)


class CompensatedLoop:
    """:class:`Guidance` behind a :class:`DelayCompensator`, for :class:`mavguide_sim.linked.LinkedPlant`.

    ``step(samples, t_s)``: every arrived sample (rows ``[t_taken_s, state (8,)]``) is observed,
    the compensator gives the state at the instant the command acts (its ``lead_s`` added to the
    reference time) and the guidance law steps with the previous plan at a fixed N; the command
    leaves ``solve_s`` (s) after the tick and is recorded with the uplink latency ``link_latency_s``
    (s; the compensator's configured value wins).  Before the first sample it commands zero
    (flagged fallback).  Not timed: solve_s of the tick is NaN.
    """

    def __init__(self, guidance: Guidance, compensator: DelayCompensator, *, solve_s: float,
                 link_latency_s: float) -> None:
        self.guidance = guidance
        self.compensator = compensator
        self.solve_s = solve_s
        self.link_latency_s = link_latency_s
        self._plan: Plan | None = None
        c = guidance.cfg
        self.progress = ProgressClock(c.reference.timing, c.reference.duration_s)

    def reset(self, x0: NDArray[np.float64]) -> None:
        """Forget the plan, the estimate and the commands (``x0``: the samples, observed at the step)."""
        self._plan = None
        self.compensator.reset()
        self.progress.reset()

    def step(self, x: NDArray[np.float64], t_s: float) -> Tick:
        """Observe the samples ``x`` (n, 9), then one compensated guidance step at tick ``t_s`` (s)."""
        comp = self.compensator
        for row in np.asarray(x, dtype=float).reshape(-1, 9):
            comp.observe(row[1:], float(row[0]))
        latency = comp.link_latency(self.link_latency_s)
        xs, lead = comp.state_for_tick(t_s, solve_s=self.solve_s, link_latency_s=latency)
        est = self._estimate(t_s)
        pc = self.progress
        if not np.all(np.isfinite(xs)):
            u = np.zeros(4)
            pc.set_rate(t_s, 0.0)
            tick = Tick(command=u, horizon=0, fallback=True, status="no state",
                        progress_s=pc.tau(t_s) if pc.progress else math.nan, rate=pc.rate, estimate_pos_m=est)
        else:
            if pc.progress:  # τ moved by the same lead, at the rate in force
                tau = pc.tau(t_s) + pc.rate * lead
                res = self.guidance.step(xs, tau, self._plan, rate_prev=pc.rate)
            else:
                res = self.guidance.step(xs, t_s + lead, self._plan)
            self._plan = res.plan
            pc.set_rate(t_s, res.rate)
            u = res.command
            d = res.diag
            tick = Tick(command=u.copy(), horizon=d.horizon, fallback=d.fallback, slack=d.slack,
                        lyapunov=d.lyapunov, lyapunov_rate=d.lyapunov_rate, status=d.status,
                        iterations=d.iterations, cert_bound=d.certificate_bound,
                        cert_v1=d.certificate_v1, cert_scale=d.certificate_scale,
                        progress_s=pc.tau(t_s) if pc.progress else math.nan, rate=res.rate,
                        estimate_pos_m=est)
        comp.command_sent(u, t_s + self.solve_s, comp.link_latency(self.link_latency_s))
        return tick


    def _estimate(self, t_s: float) -> tuple[float, float, float]:
        """The front end's position estimate for the tick's instant ``t_s`` (ENU, m)
        (:meth:`DelayCompensator.position_estimate`); its error against the truth is the
        estimator-error floor of a run (``rmse_estimate_pos_m``)."""
        p = self.compensator.position_estimate(t_s)
        return float(p[0]), float(p[1]), float(p[2])


def linked_loop(cfg: Config, link: LinkSpec, *, controller: str = "nmpc", seed: int = 0,
                true_params: ModelParams | None = None, guidance: Guidance | None = None
                ) -> tuple[CompensatedLoop, LinkedPlant, Guidance]:
    """(controller, plant, guidance law) of ``cfg`` over ``link``: its ``[truth]`` vehicle (gusts,
    one RK4 sub-step per physics step; K, τ from ``true_params`` if given) behind the link with
    ``cfg.truth.noise`` telemetry noise from ``seed``, ``[compensation]`` in front of the guidance law
    (``guidance``, or a new one of ``controller`` "nmpc" or "lbsc")."""
    tr = cfg.truth
    veh = TruthVehicle(true_params or tr.params(cfg.model), tr.initial_state, gusts=tr.gusts, substeps=1,
                       seed=seed)
    plant = LinkedPlant(veh, link, tr.noise, dt_s=cfg.controller.dt_s, seed=seed)
    g = guidance or Guidance(cfg, controller="lbsc" if controller == "lbsc" else "nmpc")
    loop = CompensatedLoop(g, DelayCompensator(cfg.model, cfg.compensation), solve_s=link.solve_s,
                           link_latency_s=link.mean_one_way_s)
    return loop, plant, g


def link_spec(cfg: Config) -> LinkSpec:
    """The simulated link of ``cfg``'s ``[truth.link]`` (the vehicle's ``truth.actuation_delay_s``)."""
    ln = cfg.truth.link
    return LinkSpec(rtt_s=ln.rtt_s, jitter_s=ln.jitter_s, telemetry_hz=ln.telemetry_hz, solve_s=ln.solve_s,
                    actuation_delay_s=cfg.truth.actuation_delay_s)


@dataclass(slots=True)
class RunTrace:
    """Arrays of one closed-loop run, one row per control step k (t = k·δ)."""

    label: str
    t_s: NDArray[np.float64]
    state: NDArray[np.float64]       # (n, 8) true state, ENU/FLU
    ref: NDArray[np.float64]         # (n, 8) reference, ψ_r unwrapped
    command: NDArray[np.float64]     # (n, 4) applied command
    horizon: NDArray[np.int64]
    solve_ms: NDArray[np.float64]    # wall time of the controller step
    fallback: NDArray[np.bool_]
    slack: NDArray[np.float64]
    lyapunov: NDArray[np.float64]
    lyapunov_rate: NDArray[np.float64]
    clearance_m: NDArray[np.float64]  # NaN without obstacles
    wind: NDArray[np.float64]         # (n, 3)
    status: list[str]
    iterations: NDArray[np.int64]
    cert_bound: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    cert_v1: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    cert_scale: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    progress_s: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))  # τ (s)
    rate: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))  # dτ/dt
    timing: str = "clock"
    speed: float = math.nan        # v_t (θ units per s): θ = speed·τ
    contouring_m: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))  # ‖e_c‖
    lag_m: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))  # e_l (> 0 ahead)
    end_s: float = math.nan        # the path's end in reference time (s)
    estimate_pos_m: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))  # p̂ (m)


def fly(controller: LoopController, plant: Plant, *, dt_s: float, samples: int, reference: Reference,
        obstacles: Sequence[ObstacleConfig] = (), label: str = "run",
        end_progress_s: float | None = None) -> RunTrace:
    """Fly ``samples`` control steps at period ``dt_s`` (s) from the plant's current state.

    The controller is reset first.  ``reference`` gives the trace's x_r(t) (the controller's
    own reference for a fair error: at the tick's τ advancing at its rate under progress timing);
    ``obstacles`` the clearance column.  ``end_progress_s``: progress timing, stop after the
    sample whose τ reached it (the path's end) even if ``samples`` are left.
    """
    controller.reset(plant.measure())
    rows: dict[str, list[Any]] = {k: [] for k in (
        "t", "x", "u", "n", "ms", "fb", "slack", "v", "vdot", "clr", "wind", "status", "it",
        "cb", "cv", "cs", "tau", "rate", "est")}
    for k in range(samples):
        t = k * dt_s
        x = plant.measure()
        tick = controller.step(x, t)
        clr = clearance(plant.state[0:3], obstacles)
        rows["t"].append(t)
        rows["x"].append(plant.state)
        rows["u"].append(tick.command)
        rows["n"].append(tick.horizon)
        rows["ms"].append(tick.solve_s * 1e3)
        rows["fb"].append(tick.fallback)
        rows["slack"].append(tick.slack if math.isfinite(tick.slack) else 0.0)
        rows["v"].append(tick.lyapunov)
        rows["vdot"].append(tick.lyapunov_rate)
        rows["clr"].append(math.nan if clr is None else clr)
        rows["wind"].append(plant.wind())
        rows["status"].append(tick.status)
        rows["it"].append(tick.iterations)
        rows["cb"].append(tick.cert_bound)
        rows["cv"].append(tick.cert_v1)
        rows["cs"].append(tick.cert_scale)
        rows["tau"].append(t if math.isnan(tick.progress_s) else tick.progress_s)
        rows["rate"].append(tick.rate)
        rows["est"].append(tick.estimate_pos_m)
        done = end_progress_s is not None and rows["tau"][-1] >= end_progress_s - 1e-9
        if k < samples - 1 and not done:
            plant.step(tick.command, dt_s)
        if done:
            break
    ts = np.asarray(rows["t"], dtype=float)
    taus = np.asarray(rows["tau"], dtype=float)
    rates = np.asarray(rows["rate"], dtype=float)
    ref, _ = reference.sample(taus)
    states = np.asarray(rows["x"]).reshape(-1, 8)
    lag_split = [contour_lag(states[k, 0:3], ref[k]) for k in range(len(ts))]  # against the clock xr
    ref[:, 4:8] *= rates[:, None]  # the reference the vehicle was asked to follow (at_rate)
    return RunTrace(
        label=label, t_s=ts, state=np.asarray(rows["x"]).reshape(-1, 8), ref=ref,
        command=np.asarray(rows["u"]).reshape(-1, 4),
        horizon=np.asarray(rows["n"], dtype=np.int64), solve_ms=np.asarray(rows["ms"], dtype=float),
        fallback=np.asarray(rows["fb"], dtype=bool), slack=np.asarray(rows["slack"], dtype=float),
        lyapunov=np.asarray(rows["v"], dtype=float), lyapunov_rate=np.asarray(rows["vdot"], dtype=float),
        clearance_m=np.asarray(rows["clr"], dtype=float), wind=np.asarray(rows["wind"]).reshape(-1, 3),
        status=rows["status"], iterations=np.asarray(rows["it"], dtype=np.int64),
        cert_bound=np.asarray(rows["cb"], dtype=float), cert_v1=np.asarray(rows["cv"], dtype=float),
        cert_scale=np.asarray(rows["cs"], dtype=float), progress_s=taus, rate=rates,
        timing=reference.cfg.timing, speed=reference.cfg.speed,
        contouring_m=np.array([float(np.linalg.norm(e)) for e, _ in lag_split]),
        lag_m=np.array([el for _, el in lag_split], dtype=float),
        end_s=float(end_progress_s if end_progress_s is not None else reference.cfg.duration_s),
        estimate_pos_m=np.asarray(rows["est"], dtype=float).reshape(-1, 3),
    )


def make_plant(cfg: Config, *, disturbances: bool = True) -> TruthVehicle:
    """The scenario's true vehicle (``[truth]``, its ``actuation_delay_s`` included); without gusts
    and noise if not ``disturbances``."""
    tr = cfg.truth
    if not disturbances:
        return TruthVehicle(tr.params(cfg.model), tr.initial_state, substeps=tr.substeps,
                            actuation_delay_s=tr.actuation_delay_s)
    return TruthVehicle(tr.params(cfg.model), tr.initial_state, gusts=tr.gusts, noise=tr.noise,
                        seed=tr.seed, substeps=tr.substeps, actuation_delay_s=tr.actuation_delay_s)


def _run_overrides(cfg: Config, run: RunConfig) -> Config:
    """The configuration of one ``[[scenario.runs]]`` entry (its overrides applied)."""
    ref = cfg.reference if run.speed is None else dataclasses.replace(cfg.reference, speed=run.speed)
    ctrl = cfg.controller if run.horizon is None else dataclasses.replace(cfg.controller, horizon=run.horizon)
    if run.r_rate_diag is not None:
        ctrl = dataclasses.replace(ctrl, r_rate_diag=run.r_rate_diag)
    hz = cfg.horizon
    if run.horizon is not None:
        hz = dataclasses.replace(hz, adaptive=False, n_min=min(hz.n_min, run.horizon),
                                 n_max=max(hz.n_max, run.horizon))
    return dataclasses.replace(cfg, reference=ref, controller=ctrl, horizon=hz)


def run_variant(cfg: Config, run: RunConfig, *, cache: MutableMapping[Hashable, Guidance] | None = None
                ) -> tuple[Config, Guidance]:
    """The configuration of one run (overrides applied) and its guidance law.

    With ``cache`` a guidance law (and its built CasADi solvers) is reused for every run whose
    controller side (model, controller, horizon, reference, obstacles, the run's switches) is
    equal; only the true vehicle may differ between such runs.
    """
    c = _run_overrides(cfg, run)
    key = (c.model, c.controller, c.horizon, c.reference, c.obstacles, run.controller,
           run.stability, run.obstacle_penalty)
    g = cache.get(key) if cache is not None else None
    if g is None:
        g = Guidance(c, controller=run.controller, stability=run.stability,
                     obstacle_penalty=run.obstacle_penalty)
        if cache is not None:
            cache[key] = g
    return c, g


def run_config(cfg: Config, run: RunConfig, duration_s: float | None = None, *,
               clock: Callable[[], float] | None = None,
               cache: MutableMapping[Hashable, Guidance] | None = None) -> RunTrace:
    """Fly one run of a scenario in-process (δ·k for k = 0 … duration/δ) and return its trace.

    ``clock`` (s) times each guidance step (solve_ms and Algorithm 1); ``cache`` see :func:`run_variant`.
    With ``truth.link.enabled`` the run flies :func:`linked_loop` over :func:`link_spec` (noise and
    vehicle seeded by ``truth.seed``; N fixed at ``controller.horizon``, not timed).
    """
    c, g = run_variant(cfg, run, cache=cache)
    dt = c.controller.dt_s
    steps = round((duration_s or c.reference.duration_s) / dt)
    end: float | None = None
    if c.reference.timing == "progress":  # until the path's end, at most the time limit
        end = duration_s or c.reference.duration_s
        limit = 3.0 * duration_s if duration_s is not None else c.reference.progress_time_limit_s
        steps = round(limit / dt)
    if c.truth.link.enabled:  # over the simulated link, the daemon's front end, fixed N
        loop, plant, _ = linked_loop(c, link_spec(c), seed=c.truth.seed, guidance=g)
        return fly(loop, plant, dt_s=dt, samples=steps + 1, reference=g.reference, obstacles=c.obstacles,
                   label=run.label, end_progress_s=end)
    return fly(GuidanceLoop(g, clock=clock), make_plant(c), dt_s=dt, samples=steps + 1,
               reference=g.reference, obstacles=c.obstacles, label=run.label, end_progress_s=end)


def estimate_rmse(t_s: NDArray[np.float64], state: NDArray[np.float64], estimate_pos_m: NDArray[np.float64]
                  ) -> float | None:
    """RMS of ‖p̂ − p‖ (m) over the second half of a run (t ≥ t_last/2, as ``rmse_pos_m``): how far
    the state the controller flies from is from the truth; None without estimates (a direct run)."""
    if estimate_pos_m.shape[0] != t_s.size or t_s.size == 0:
        return None
    half = (t_s >= 0.5 * t_s[-1]) & np.all(np.isfinite(estimate_pos_m), axis=1)
    if not np.any(half):
        return None
    err = np.linalg.norm(estimate_pos_m[half] - state[half, 0:3], axis=1)
    return float(np.sqrt(np.mean(err**2)))


def summarize(tr: RunTrace) -> dict[str, Any]:
    """The summary.json entry of one run (:data:`SUMMARY_KEYS` plus extras and ``controller``).

    ``fallback_steps`` counts NMPC steps that flew h(x); a pure LBSC run reports 0.
    """
    nmpc = bool(np.any(tr.horizon > 0))
    out = summarize_arrays(
        tr.t_s, tr.state, tr.ref, tr.command, fallback=tr.fallback if nmpc else np.zeros(len(tr.t_s), bool),
        slack=tr.slack, clearance_m=tr.clearance_m, solve_ms=tr.solve_ms, horizon=tr.horizon, label=tr.label)
    out["controller"] = "nmpc" if nmpc else "lbsc"
    out.update(certificate_summary(tr.t_s, tr.lyapunov, tr.cert_bound, tr.cert_v1, tr.cert_scale))
    out["rmse_estimate_pos_m"] = estimate_rmse(tr.t_s, tr.state, tr.estimate_pos_m)
    if tr.contouring_m.size == tr.t_s.size:
        out.update(progress_summary(tr.t_s, tr.contouring_m, tr.lag_m, tr.speed * tr.progress_s,
                                    tr.speed * tr.end_s))
        out["timing"] = tr.timing
    return out
