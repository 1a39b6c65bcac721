"""Configuration: TOML files in ``configs/`` loaded into frozen, typed dataclasses.

Every tunable of the paper is a key.  :func:`load` reads a file; :func:`from_dict` builds
from a mapping (tests).  Unknown keys, wrong types and out-of-range values raise
:class:`ConfigError` naming the file, the dotted key and the allowed range.

Ranges live in each field's ``metadata`` (``gt``, ``ge``, ``lt``, ``le``; applied to every
element of a tuple) so the check and the documentation are one thing.

The defaults are the daemon's, chosen for a real vehicle (telemetry filter, delay prediction,
input-rate weights, N in 3..20): a file that names only its ``[reference]`` flies safely.  A
top-level ``profile`` changes the defaults the file's keys then override: ``profile = "paper"``
(:data:`PROFILES`) is the paper's section-5 setting (no filter, no prediction, no rate weights,
N in 2..50), which the section-5 scenario configs select to reproduce the paper.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.errors import ConfigError

__all__ = [
    "PROFILES",
    "CompensationConfig",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "Gust",
    "HorizonConfig",
    "IdentifyConfig",
    "MissionConfig",
    "ModelParams",
    "NoiseSpec",
    "ObstacleConfig",
    "ReferenceConfig",
    "RunConfig",
    "ScenarioConfig",
    "ServiceConfig",
    "SimConfig",
    "StabilityMode",
    "TruthConfig",
    "VirtualConfig",
    "find_config",
    "from_dict",
    "load",
    "non_default_keys",
    "profile_keys",
    "shipped_configs",
    "solve_timing",
]


def _r(default: Any = dataclasses.MISSING, doc: str = "", **bounds: float) -> Any:
    """A dataclass field with range metadata (gt/ge/lt/le) and a one-line doc."""
    md = {"doc": doc, **bounds}
    if default is dataclasses.MISSING:
        return field(metadata=md)
    if isinstance(default, list | dict):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=md)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True, slots=True, kw_only=True)
class ModelParams:
    """First-order velocity response per axis: gain K (–) and time constant τ (s).

    Order: forward x, sideways y, vertical z, yaw ψ.  The defaults are placeholders
    (the vertical pair is a public Parrot Bebop 2 identification); identify them per vehicle.
    """

    gain: tuple[float, float, float, float] = field(
        default=(1.0, 1.0, 1.227, 1.0), metadata={"doc": "K_x, K_y, K_z, K_ψ (–)", "gt": 0.0, "le": 100.0}
    )
    tau_s: tuple[float, float, float, float] = field(
        default=(0.5, 0.5, 0.337, 0.2), metadata={"doc": "τ_x, τ_y, τ_z, τ_ψ (s)", "gt": 0.0, "le": 100.0}
    )

    @property
    def s_diag(self) -> NDArray[np.float64]:
        """Diagonal of S (1/s): −1/τ."""
        return -1.0 / np.asarray(self.tau_s, dtype=float)

    @property
    def f_diag(self) -> NDArray[np.float64]:
        """Diagonal of F (1/s): K/τ."""
        return np.asarray(self.gain, dtype=float) / np.asarray(self.tau_s, dtype=float)

    def scaled_gain(self, factor: float) -> ModelParams:
        """The same model with every gain multiplied by ``factor`` (e.g. 1.3: 30 % gain error)."""
        g = tuple(float(k) * factor for k in self.gain)
        return ModelParams(gain=g, tau_s=self.tau_s)  # type: ignore[arg-type]


StabilityMode = Literal["discrete", "paper", "off"]


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerConfig:
    """The NMPC (8) and the backstepping law (17)–(18); section 5.1 values by default, except Q's x, y
    weights and R_Δ (``profile = "paper"`` restores the paper's)."""

    law: Literal["nmpc", "lbsc"] = _r(
        "nmpc", "what the daemon flies: nmpc = the NMPC (8) with the h(x) fallback; lbsc = sat h(x) of "
        "(17)–(18) alone, the fallback's law (the paper's baseline; every failsafe unchanged)"
    )
    dt_s: float = _r(0.1, "sampling period δ (s)", gt=0.0, le=1.0)
    horizon: int = _r(7, "prediction steps N at start", ge=1, le=200)
    u_max: float = _r(1.0, "input box ‖u‖∞ ≤ u_max (m/s, rad/s)", gt=0.0, le=20.0)
    q_diag: tuple[float, float, float, float, float, float, float, float] = _r(
        (500.0, 500.0, 1e3, 1e3, 100.0, 100.0, 100.0, 100.0),
        "state weights Q (the paper's 1000 on x and y: profile = paper; half of it follows the vehicle "
        "estimator's slow position error and the telemetry noise less, benchmarks/README quality grid)",
        ge=0.0, le=1e7,
    )
    r_diag: tuple[float, float, float, float] = _r((1.0, 1.0, 1.0, 1.0), "input weights R", gt=0.0, le=1e7)
    r_rate_diag: tuple[float, float, float, float] = _r(
        (50.0, 50.0, 500.0, 500.0), "weights R_Δ on û₀ − (the last command sent) (not in the paper; 0 = off; "
        "heavier on z and yaw, whose noise buys no tracking on level paths)",
        ge=0.0, le=1e7,
    )
    rate_speed_m_s: float | None = _r(
        None, "R_Δ scheduled on the path's speed v (the configured path's mean speed over a period or "
        "its duration, m/s): the x, y weights of r_rate_diag times (rate_speed_m_s / v)^rate_speed_exponent, "
        "clipped to 1 .. rate_speed_max_factor (exponent > 0: heavier below this speed; < 0: heavier "
        "above it); unset: as configured", gt=0.0, le=100.0,
    )
    rate_speed_exponent: float = _r(1.0, "the exponent of that schedule", ge=-4.0, le=4.0)
    rate_speed_max_factor: float = _r(10.0, "the largest factor of that schedule", ge=1.0, le=1e3)
    alpha1: float = _r(0.45, "backstepping gain α₁", gt=0.0, le=100.0)
    alpha2: float = _r(1.0, "backstepping gain α₂", gt=0.0, le=100.0)
    stability: StabilityMode = _r(
        "discrete",
        "contraction constraint on û₀: discrete = V(x̂₁) ≤ bound certificate (below), paper = (7e) on V̇ "
        "at the sampling instant (chatters, README), off = none",
    )
    certificate_beta: float = _r(
        0.5, "discrete: β, the fraction of sat h(x)'s one-step decrease of V the plan must achieve",
        ge=0.0, le=1.0,
    )
    certificate_kappa: float = _r(
        0.2, "discrete: κ, allowed increase of the bound per unit of Σρ_j/λ_j at x (near obstacles only)",
        ge=0.0, le=1e3,
    )
    certificate_v_min: float = _r(
        1e-3, "discrete: V_min, the bound never goes below it (½‖z‖², m² units)", ge=0.0, le=1e3
    )
    contraction_rate: float = _r(
        1.0, "paper: β of V̇(x, û₀) ≤ β·V̇(x, h(x)); 1 = the paper's (7e), < 1 keeps V̇ < 0 with room",
        gt=0.0, le=1.0,
    )
    slack_weight: float = _r(1e5, "paper: weight on the constraint's slack (soft (7e))", gt=0.0, le=1e12)
    solver: Literal["rti", "fastrti", "sqp", "ipopt"] = _r(
        "fastrti", "rti: one Gauss–Newton SQP step (hpipm) per tick; fastrti: the same step as compiled C "
        "(Riccati + active set; rti without a C compiler); sqp: iterate; ipopt: reference"
    )
    max_iter: int = _r(20, "iteration cap for solver = sqp / ipopt", ge=1, le=1000)
    fastrti_max_iter: int = _r(
        200, "solver = fastrti: active-set iterations (one Riccati pass each) before the QP counts as failed "
        "and h(x) flies", ge=1, le=10000,
    )
    fastrti_retry_rti: bool = _r(
        True, "solver = fastrti: a tick whose active set does not settle within fastrti_max_iter is "
        "solved by rti instead (built on first need); false: h(x) flies",
    )
    integrator: Literal["euler", "rk4"] = _r("euler", "discretisation of (3) in the NMPC (8b)")
    time_limit_s: float | None = _r(
        None, "ipopt's max_wall_time (s); default 0.8·δ (the daemon's deadline caps every solver)", gt=0.0
    )
    lag_weight: float = _r(
        1e4, "reference.timing = progress: weight on the lag (the position error along the path's tangent "
        "at θ, m) beyond lag_deadband_m behind the reference: it keeps θ with a vehicle held back; "
        "within the deadband (and ahead) the along-track error has q_diag's x, y, z weights",
        gt=0.0, le=1e9,
    )
    lag_deadband_m: float = _r(
        0.1, "reference.timing = progress: how far the reference may run ahead of the vehicle before "
        "lag_weight holds it (m)", ge=0.0, le=10.0,
    )
    progress_weight: float = _r(
        1000.0, "reference.timing = progress: q_v, the reward per metre of path the reference advances "
        "(pulls the vehicle along like a clock lag of q_v/(2·q_diag[x]) m)", ge=0.0, le=1e9,
    )
    progress_rate_weight: float = _r(
        25000.0, "reference.timing = progress: q_Δ, weight on the change of the reference's path speed "
        "(m/s) from the last tick (first stage); it speeds up by ≈ progress_weight/(2·q_Δ) m/s per tick",
        ge=0.0, le=1e12,
    )
    progress_patience_s: float = _r(
        1.0, "reference.timing = progress: how long the obstacle penalty may hold the reference back (below "
        "half the path's speed, the vehicle more than lag_deadband_m behind) where the path ahead is clear "
        "of every r_s, before the reference moves on at the path's speed until the vehicle catches up "
        "(longer than the flight: it waits for good). Where the path ahead enters an r_s it always waits",
        ge=0.0, le=1e4,
    )
    progress_boost: float = _r(
        2.0, "reference.timing = progress: the largest dθ/dt as a multiple of the path's speed while the "
        "obstacle penalty acts at the vehicle and the path ahead is clear (the vehicle passes an obstacle "
        "it is pushed off the path by faster instead of dwelling beside it; 1 = off, max_speed alone)",
        ge=1.0, le=10.0,
    )
    hold_lookahead_m: float = _r(
        1.0, "reference.timing = progress: how far along the path ahead of θ (m) an entry into an r_s "
        "counts as a blocked path (the reference waits, no patience)", gt=0.0, le=100.0,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CompensationConfig:
    """mavguide's own state filter and delay compensation in front of the NMPC
    (:mod:`mavguide.control.estimation`); not the vehicle's estimator (its EKF), which mavguide only
    watches (:mod:`mavguide.link.estimate_monitor`).

    On by default (a real vehicle's telemetry is noisy and late); ``profile = "paper"`` turns both
    off (the section-5 scenarios measure the true state at the tick).
    """

    filter: bool = _r(True, "Kalman filter on the model (3) fed with the telemetry and the commands sent")
    predict: bool = _r(
        True, "fly the state predicted to the instant the command takes effect (telemetry age + solve "
        "+ link latency + actuation delay) under the commands in flight",
    )
    measurement_sigma: tuple[float, float, float, float, float, float, float, float] = _r(
        (0.01, 0.01, 0.01, 0.01, 0.02, 0.02, 0.02, 0.02),
        "filter: σ of the measured [x, y, z, ψ, u, v, w, r] (m, rad, m/s, rad/s)", gt=0.0, le=100.0,
    )
    process_sigma: tuple[float, float, float, float, float, float, float, float] = _r(
        (0.02, 0.02, 0.02, 0.02, 0.2, 0.2, 0.2, 0.2),
        "filter: process noise σ per √s of each state (model error: gain, wind)", gt=0.0, le=1e3,
    )
    disturbance: bool = _r(
        True, "filter: also estimate what the model (3) does not know as slow random walks, an input "
        "disturbance d per axis (the vehicle answers K·(u + d): gain error, a velocity-loop bias) and a "
        "velocity w over ground beyond the vehicle's own (ENU, m/s: the position moves at R(ψ)·v + w "
        "and the telemetry's velocity, over ground as autopilots report it, measures v + Rᵀ(ψ)·w; "
        "the wind, or what the vehicle's velocity loop has not yet rejected of it); the command sent "
        "is the plan's minus d and minus w's body velocity over K, the guidance law sees the velocity "
        "over ground (integral action: no steady tracking error from either)",
    )
    disturbance_sigma: tuple[float, float, float, float] = _r(
        (0.02, 0.02, 0.02, 0.02), "filter, disturbance: random-walk σ of d per √s (m/s, m/s, m/s, rad/s)",
        gt=0.0, le=100.0,
    )
    drift_sigma: tuple[float, float, float] = _r(
        (0.005, 0.005, 0.005), "filter, disturbance: random-walk σ per √s of w, the velocity over "
        "ground beyond the vehicle's own (m/s, ENU: the wind); small: slow winds (a faster w follows "
        "the vehicle EKF's own slow position error and adds input variation)", gt=0.0, le=100.0,
    )
    adaptive_noise: bool = _r(
        False, "filter: estimate the position and velocity σ of measurement_sigma on line (a robust scale "
        "over noise_window_s, by noise_method, bounded by noise_min_factor and noise_max_factor times "
        "the configured σ) instead of using the configured σ as typed in",
    )
    noise_method: Literal["difference", "innovation"] = _r(
        "difference", "filter, adaptive_noise: difference = each sample against the line through its two "
        "neighbours (the telemetry alone, whatever process_sigma); innovation = the innovations' "
        "covariance minus the filter's prior variance (Mehra; too small when process_sigma exceeds the "
        "model's real error)",
    )
    noise_window_s: float = _r(
        5.0, "filter, adaptive_noise: the span of innovations the σ estimate uses (s)", gt=0.1, le=600.0,
    )
    noise_warmup_s: float = _r(
        2.0, "filter, adaptive_noise: the configured σ until the innovations span this long (s; at most "
        "noise_window_s)", ge=0.0, le=600.0,
    )
    noise_min_factor: float = _r(
        0.25, "filter, adaptive_noise: the estimated σ is at least this times measurement_sigma",
        gt=0.0, le=1.0,
    )
    noise_max_factor: float = _r(
        8.0, "filter, adaptive_noise: the estimated σ is at most this times measurement_sigma",
        ge=1.0, le=1e3,
    )
    reset_innovation: float = _r(
        12.0, "filter: restart at the measurement when the innovation exceeds this many σ (an "
        "EKF reset on the vehicle)", gt=1.0, le=1e6,
    )
    actuation_delay_s: float = _r(
        0.0, "predict: the vehicle's delay from setpoint received to response (s; mavguide identify "
        "estimates it)", ge=0.0, le=1.0,
    )
    link_latency_s: float | None = _r(
        None, "predict: one-way uplink latency (s); default: half the TIMESYNC round trip the daemon "
        "measures (0 in-process)", ge=0.0, le=1.0,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class HorizonConfig:
    """Algorithm 1: N − ΔN if t_p > budget, N + ΔN if t_p < ω·budget, clamped.

    The budget is the daemon's one solve budget: a tick waits ``budget_s`` +
    ``service.solve_margin_s`` for the worker, so a solve Algorithm 1 judges on time is flown, and N
    shrinks while a slow solve is still flown, before solves become late."""

    adaptive: bool = _r(True, "adapt N to the measured solve time")
    n_min: int = _r(3, "smallest N", ge=1, le=200)
    n_max: int = _r(20, "largest N (bounds the solve time and the solvers built at start)", ge=1, le=200)
    delta_n: int = _r(1, "ΔN", ge=1, le=50)
    omega: float = _r(0.5, "ω ∈ (0, 1)", gt=0.0, lt=1.0)
    budget_s: float | None = _r(
        None, "the solve budget, Algorithm 1's δ (s): N shrinks when t_p exceeds it, grows below ω·budget; "
        "a tick waits budget + service.solve_margin_s for the solve (≤ 0.95·δ); default 0.6·controller.dt_s",
        gt=0.0,
    )


PathKind = Literal["circle", "ellipse", "sinusoid", "line", "figure8", "helix", "spline", "polyline"]


@dataclass(frozen=True, slots=True, kw_only=True)
class ReferenceConfig:
    """Path S(θ) (ENU, m) and timing law θ = speed·t.  Keys that a path does not use are ignored.

    - circle/ellipse: x = cx + rx·cos(θ+φ), y = cy + ry·sin(θ+φ), z = cz + z_cos·cos(θ+φ)
      (the paper's 3-D circle: center (0, 0, 3), radius (0.5, 0.5), z_cos = −2, speed = π/20);
    - sinusoid: x = sx + θ, y = sy + amplitude·sin(wavenumber·θ), z = sz;
    - line: p = start + θ·direction;
    - figure8: x = cx + rx·sin θ, y = cy + ry·sin θ·cos θ, z = cz;
    - helix: x = cx + rx·cos θ, y = cy + ry·sin θ, z = cz + climb·θ;
    - spline: natural cubic spline through ``waypoints_m``, θ = arc length along the chords (m);
    - polyline: straight legs through ``waypoints_m`` whose corners are rounded by circular arcs of
      ``corner_radius_m`` tangent to both legs (a line with turns: heading continuous, the yaw rate
      steps to speed/radius on each arc), θ = arc length along the rounded path (m).
    """

    path: PathKind = _r("circle", "path family")
    speed: float = _r(math.pi / 20.0, "timing law v_t: dθ/dt (θ units per s)", gt=0.0, le=100.0)
    center_m: tuple[float, float, float] = _r((0.0, 0.0, 3.0), "circle/ellipse/figure8/helix centre")
    radius_m: tuple[float, float] = _r((0.5, 0.5), "semi-axes (x, y)", gt=0.0)
    z_cos_m: float = _r(0.0, "circle/ellipse vertical cosine term")
    phase_rad: float = _r(0.0, "circle/ellipse phase φ")
    start_m: tuple[float, float, float] = _r((0.0, 0.0, 1.0), "line/sinusoid start")
    direction: tuple[float, float, float] = _r((1.0, 0.0, 0.0), "line: displacement per unit θ")
    amplitude_m: float = _r(1.0, "sinusoid amplitude")
    wavenumber: float = _r(1.0, "sinusoid wavenumber (1/θ)", gt=0.0)
    climb_m: float = _r(0.1, "helix climb per radian")
    waypoints_m: tuple[tuple[float, float, float], ...] = _r((), "spline / polyline waypoints (≥ 2)")
    corner_radius_m: float = _r(
        0.5, "polyline: radius of the arc that rounds each corner (m); it must fit in half of each leg",
        gt=0.0, le=1e3,
    )
    origin: Literal["absolute", "engage"] = _r(
        "absolute", "daemon: path as given, or translated to start where the vehicle engages"
    )
    duration_s: float = _r(
        40.0, "length of the run / flight (s); timing = progress: the path ends at θ = speed·duration_s",
        gt=0.0, le=1e5,
    )
    timing: Literal["clock", "progress"] = _r(
        "clock", "timing law: clock = the paper's θ = speed·t; progress = θ a state of the NMPC, dθ/dt = "
        "v_θ ∈ [0, max_speed] chosen each tick (contouring control: the reference waits for the vehicle)"
    )
    max_speed: float | None = _r(
        None, "timing = progress: v_max, the largest dθ/dt (θ units per s) and the progress reward's "
        "target; default: speed", gt=0.0, le=100.0,
    )
    time_limit_s: float | None = _r(
        None, "timing = progress: end the run / flight this long after engage even when θ has not reached "
        "the path's end (s); default 3·duration_s", gt=0.0, le=1e6,
    )
    engage_point_m: tuple[float, float, float] = _r(
        (0.0, 0.0, 0.0), "daemon, origin = engage: where the vehicle is at engage in the path's (and "
        "obstacles') coordinates (ENU, m)", ge=-1e4, le=1e4,
    )
    max_start_distance_m: float = _r(
        2.0, "daemon, origin = absolute: refuse to engage farther than this from S(0) (m)", gt=0.0, le=1e4
    )
    source: Literal["config", "mission"] = _r(
        "config", "daemon: the path from this section, or the vehicle's mission ([mission]: downloaded "
        "with the mission protocol, a spline through its waypoints from the takeoff point, absolute)"
    )

    @property
    def rate_max(self) -> float:
        """timing = progress: the largest dτ/dt = max_speed / speed of the reference time τ = θ/v_t
        (1: the clock's rate)."""
        return 1.0 if self.max_speed is None else self.max_speed / self.speed

    @property
    def progress_time_limit_s(self) -> float:
        """timing = progress: how long after engage a run or flight ends at the latest (s)."""
        return self.time_limit_s if self.time_limit_s is not None else 3.0 * self.duration_s


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleConfig:
    """Obstacle penalty (6): λ / (1 + exp(−k·d)); d = r_s² − dist² (sphere, cylinder) or
    d = r_s² − σ·√(σ² + ε²) with σ the smooth signed distance to a polygon (or, for an
    ``inclusion``, from inside to its boundary): :mod:`mavguide.control.obstacles`."""

    shape: Literal["sphere", "cylinder", "polygon"] = _r(
        "sphere", "sphere (3-D distance), vertical cylinder, or vertical prism over a convex polygon")
    center_m: tuple[float, float, float] = _r(doc="centre (ENU, m); a cylinder or a polygon ignores z")
    safe_radius_m: float = _r(
        0.25, "safety distance r_s (m): from the centre (sphere, cylinder) or from the polygon's sides",
        gt=0.0, le=1000.0)
    weight: float = _r(2000.0, "λ", ge=0.0, le=1e9)
    sharpness: float = _r(5.0, "k", gt=0.0, le=1e4)
    vertices_m: tuple[tuple[float, float], ...] = _r(
        (), "polygon: convex polygon's vertices (ENU x, y, m) relative to center_m, in order (>= 3)",
        ge=-1e5, le=1e5)
    inclusion: bool = _r(
        False, "cylinder or polygon: keep inside it (a soft boundary: the penalty rises within r_s of "
        "the edge and beyond it) instead of out of it")
    radius_m: float = _r(0.0, "inclusion cylinder: radius R of the allowed circle (m; r_s is the margin)",
                         ge=0.0, le=1e5)


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionConfig:
    """``reference.source = "mission"``: the vehicle's mission as the path, its fence as obstacles.

    The path is a natural cubic spline (θ = length along the chords) through the takeoff point
    (home at the NAV_TAKEOFF altitude, else at the first waypoint's) and every position item, in
    the estimator's local frame through the EKF origin; its speed is DO_CHANGE_SPEED's ground
    speed where the mission sets one, else ``speed_m_s``; the flight ends at the last waypoint
    (``service.on_finish`` = land when the mission ends with NAV_LAND or RTL).  Fence exclusion
    circles become vertical cylinders, exclusion polygons polygonal prisms (non-convex ones split
    into triangles), the inclusion zone a soft boundary (convex polygons and circles).
    """

    speed_m_s: float = _r(0.5, "path speed where the mission sets none (m/s)", gt=0.0, le=20.0)
    max_speed_m_s: float | None = _r(
        None, "cap on a mission's speeds (m/s); default 0.8·controller.u_max", gt=0.0, le=20.0)
    fence: bool = _r(True, "take the vehicle's fence as obstacles")
    fence_margin_m: float = _r(0.5, "r_s of every fence obstacle: the distance kept from its edge (m)",
                               gt=0.0, le=100.0)
    fence_weight: float = _r(1e4, "λ of every fence obstacle", gt=0.0, le=1e9)
    fence_steepness_per_m: float = _r(
        10.0, "penalty steepness across a fence edge (1/m): each obstacle's k = this / (2·r_s)",
        gt=0.0, le=100.0)
    timeout_s: float = _r(1.5, "mission protocol: a request without answer is sent again after (s)",
                          gt=0.0, le=30.0)
    retries: int = _r(5, "mission protocol: re-sends before a download fails", ge=0, le=50)
    check_s: float = _r(5.0, "download the plans again this often to notice a change (s)", gt=0.0, le=600.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class Gust:
    """One wind gust of eq. (30): peak/2 · (1 − cos(2π (t − start)/duration)), inertial ENU axis."""

    axis: Literal["x", "y", "z"] = _r("y", "ENU axis")
    start_s: float = _r(doc="t₁ (s)", ge=0.0)
    duration_s: float = _r(3.0, "t_p (s)", gt=0.0)
    peak_m_s: float = _r(0.2, "V_max (m/s)", ge=-50.0, le=50.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class NoiseSpec:
    """Measurement noise standard deviations (0 = none)."""

    pos_m: float = _r(0.0, "position σ (m)", ge=0.0)
    vel_m_s: float = _r(0.0, "velocity σ (m/s)", ge=0.0)
    yaw_rad: float = _r(0.0, "yaw σ (rad)", ge=0.0)
    yaw_rate_rad_s: float = _r(0.0, "yaw-rate σ (rad/s)", ge=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class TruthConfig:
    """The simulated vehicle's *true* model and disturbances (scenarios and mavguide-sim)."""

    gain_factor: float = _r(1.3, "true K = factor·model K (1.3: the paper's 30 % error)", gt=0.0, le=10.0)
    gain: tuple[float, float, float, float] | None = _r(
        None, "true K per axis (x, y, z, ψ); overrides gain_factor", gt=0.0, le=100.0
    )
    tau_s: tuple[float, float, float, float] | None = _r(None, "true τ (s); default: model's", gt=0.0)
    initial_state: tuple[float, float, float, float, float, float, float, float] = _r(
        (0.0,) * 8, "x₀ = [x, y, z, ψ, u, v, w, r] (ENU/FLU)"
    )
    gusts: tuple[Gust, ...] = _r((), "wind gusts (30)")
    noise: NoiseSpec = _r(NoiseSpec(), "measurement noise")
    seed: int = _r(0, "random seed", ge=0)
    substeps: int = _r(4, "RK4 sub-steps per δ (scenarios) or per physics step (mavguide-sim)", ge=4, le=1000)
    actuation_delay_s: float = _r(
        0.0, "pure delay between a command and its effect on the truth model (s), exact (not rounded to "
        "the step); 0 = none",
        ge=0.0, le=1.0
    )

    def params(self, model: ModelParams) -> ModelParams:
        """The true K, τ given the controller's model."""
        gain = self.gain or model.scaled_gain(self.gain_factor).gain
        return ModelParams(gain=gain, tau_s=self.tau_s or model.tau_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class RunConfig:
    """One controller run of a scenario; ``None`` keeps the file's value."""

    label: str = _r(doc="name in the summary and plots")
    controller: Literal["nmpc", "lbsc"] = _r("nmpc", "NMPC (8) or the backstepping law h(x) alone")
    horizon: int | None = _r(None, "fixed N for this run (disables adaptation)", ge=1, le=200)
    stability: StabilityMode | None = _r(None, "override controller.stability")
    obstacle_penalty: bool = _r(True, "include the obstacle penalty (6)")
    speed: float | None = _r(None, "override reference.speed", gt=0.0)
    r_rate_diag: tuple[float, float, float, float] | None = _r(
        None, "override controller.r_rate_diag", ge=0.0, le=1e7
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class ScenarioConfig:
    """A section-5 scenario: the runs to compare, in-process."""

    name: str = _r("custom", "scenario name")
    runs: tuple[RunConfig, ...] = _r((), "controller runs")


@dataclass(frozen=True, slots=True, kw_only=True)
class ServiceConfig:
    """The daemon's failsafes and link behaviour."""

    state_timeout_s: float = _r(0.3, "state older than this is never used (s)", gt=0.0, le=10.0)
    hold_s: float = _r(2.0, "send zero velocity this long without fresh state, then stop (s)", ge=0.0)
    setpoint_frame: Literal["body_ned", "local_ned"] = _r("body_ned", "MAV_FRAME 8 or 1")
    on_finish: Literal["hold", "land"] = _r("hold", "at the end of the trajectory")
    on_lost: Literal["brake", "loiter", "land", "none"] = _r(
        "loiter", "ArduCopter: mode requested when the daemon gives up (lost, refused) or is stopped "
        "while it flies GUIDED for us (ArduCopter has no setpoint-loss failsafe); PX4 leaves OFFBOARD itself"
    )
    telemetry_rate_hz: float = _r(50.0, "requested LOCAL_POSITION_NED / ATTITUDE rate", ge=30.0, le=500.0)
    link_baud: int | None = _r(
        None, "the serial line's baud rate between the companion and the autopilot when the daemon cannot "
        "see it (UDP through a radio bridge or a router on a TELEM port; --serial DEVICE:BAUD sets it): "
        "the requested telemetry rates are fitted to it, with one warning when they had to be lowered "
        "(mavguide/link/bandwidth.py); unset: not fitted", ge=1200, le=12_000_000,
    )
    takeoff_alt_m: float = _r(
        1.0, "climb this far before the path starts when engaging on the ground (m): ArduCopter's "
        "NAV_TAKEOFF altitude with --engage auto; PX4 (auto, or the pilot selecting OFFBOARD on the "
        "ground) a climb setpoint in OFFBOARD until airborne and following", gt=0.0,
    )
    takeoff_speed_m_s: float = _r(
        0.5, "PX4: the largest climb rate of that climb (m/s)", gt=0.0, le=5.0,
    )
    takeoff_timeout_s: float = _r(
        20.0, "PX4: refuse to engage when not airborne and following this long after the first climb "
        "setpoint (s)", gt=0.0, le=300.0,
    )
    event_loop: Literal["auto", "asyncio", "uvloop"] = _r(
        "asyncio", "the daemon's event loop: the standard library's asyncio, uvloop (libuv; pip install "
        "'mavguide[fast]'; an error when not installed) or auto (uvloop when installed, else asyncio); "
        "on uvloop the daemon did not re-pin a vehicle address that changed (a restarted MAVProxy)",
    )
    solve_margin_s: float | None = _r(
        None, "a tick waits horizon.budget_s + this for the worker's solve, then flies h(x): the worker "
        "thread's hand-off and wake-up (s); default 0.1·controller.dt_s", ge=0.0,
    )
    position_jump_m: float = _r(
        0.5, "a LOCAL_POSITION_NED this far from the previous sample's prediction is a jump: "
             "re-anchored with a reset flag, else held as a glitch (m)", gt=0.0, le=100.0,
    )
    yaw_jump_deg: float = _r(
        10.0, "an ATTITUDE heading this far (deg) from the previous one and from it advanced by their "
              "yawspeed is an estimator heading reset: zero velocity for yaw_reset_hold_s, then guidance "
              "resumes from the new heading", gt=0.0, le=180.0,
    )
    yaw_reset_hold_s: float = _r(
        0.3, "after a heading reset, hold (zero velocity) until the heading has been consistent with its "
             "yawspeed this long (s); longer than hold_s stops the setpoints", ge=0.0, le=10.0,
    )
    rate_watch_fraction: float = _r(
        0.5, "re-send SET_MESSAGE_INTERVAL when a stream's rate over 1 s drops below this fraction "
             "of telemetry_rate_hz", gt=0.0, le=1.0,
    )
    time_ahead_max_s: float = _r(
        0.1, "a LOCAL_POSITION_NED / ATTITUDE whose time_boot_ms maps this much after its arrival on the "
             "vehicle-clock mapping (the fastest arrival seen) is ignored as forged or corrupt; 5 in a row "
             "that agree move the mapping (the link got faster) (s); < state_timeout_s", gt=0.0, le=5.0,
    )
    reboot_backjump_s: float = _r(
        1.0, "time_boot_ms going back more than this (3 samples in a row, a new heartbeat) is a reboot (s)",
        gt=0.0, le=3600.0,
    )
    serial_queue_bytes: int = _r(
        1024, "--serial: bytes queued for the device beyond its own buffer; whole frames only, a new "
              "setpoint replaces a queued one, when full the oldest unsent frames are dropped (counted)",
        ge=256, le=65536,
    )
    repin_silence_s: float = _r(
        2.0, "the vehicle's address changes only after the old one was silent this long (s)", gt=0.0, le=600.0
    )
    repin_heartbeats: int = _r(
        2, "... and this many vehicle HEARTBEATs (distinct sequence numbers) came from the new one",
        ge=1, le=20,
    )
    engage_attempts: int = _r(
        3, "--engage auto: refuse (phase refused, the vehicle's STATUSTEXT quoted) after this many arm or "
        "mode requests the vehicle refused or left unanswered", ge=1, le=20,
    )
    status_rate_hz: float = _r(
        2.0, "NAMED_VALUE_FLOAT to the ground station (solve time, N, tracking error, progress; Hz; 0 = off)",
        ge=0.0, le=50.0,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """mavguide-sim: the autopilot it imitates and its rates."""

    autopilot: Literal["px4", "ardupilot"] = _r("px4", "autopilot flavour")
    physics_rate_hz: float = _r(100.0, "integration rate (Hz)", ge=50.0, le=2000.0)
    local_position_rate_hz: float = _r(
        30.0, "PX4: LOCAL_POSITION_NED rate at boot (Hz); ArduCopter: sim.sr_rates_hz", gt=0.0, le=500.0
    )
    attitude_rate_hz: float = _r(
        50.0, "PX4: ATTITUDE rate at boot (Hz); ArduCopter: sim.sr_rates_hz", gt=0.0, le=500.0
    )
    sr_rates_hz: tuple[float, float, float, float] = _r(
        (0.0, 0.0, 0.0, 0.0), "ArduCopter SRn_EXT_STAT, SRn_POSITION, SRn_EXTRA1, SRn_EXTRA3 of the link "
        "(Hz): its stream groups at boot (SYS_STATUS, GPS_RAW_INT | GLOBAL_POSITION_INT, LOCAL_POSITION_NED "
        "| ATTITUDE | EKF_STATUS_REPORT); 0 = off until REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL, "
        "ArduCopter's default; EXTENDED_SYS_STATE is in no group (only SET_MESSAGE_INTERVAL turns it on)",
        ge=0.0, le=50.0,
    )
    offboard_loss_s: float = _r(1.0, "PX4 COM_OF_LOSS_T (s)", gt=0.0)
    guided_timeout_s: float = _r(3.0, "ArduCopter GUID_TIMEOUT (s)", gt=0.0)
    guided_shaping: bool = _r(
        True, "ArduCopter GUIDED velocity through AC_PosControl's jerk-limited shaping and position "
        "controller (holds the integrated position against wind; sim/guided.py); false = the first-order "
        "plant (PX4 with its velocity integral off)"
    )
    guided_accel_m_s2: float = _r(2.5, "ArduCopter WPNAV_ACCEL: horizontal acceleration limit of the shaping "
                                  "(m/s²); 1.0 before 4.1", ge=0.5, le=5.0)
    guided_accel_z_m_s2: float = _r(1.0, "ArduCopter WPNAV_ACCEL_Z: vertical acceleration limit (m/s²)",
                                    ge=0.5, le=5.0)
    guided_jerk_m_s3: float = _r(5.0, "ArduCopter PSC_JERK_XY: horizontal jerk limit (m/s³)", ge=1.0, le=20.0)
    guided_jerk_z_m_s3: float = _r(5.0, "ArduCopter PSC_JERK_Z: vertical jerk limit (m/s³)", ge=5.0, le=50.0)
    guided_pos_p: float = _r(1.0, "ArduCopter PSC_POSXY_P, PSC_POSZ_P: position controller gain (1/s)",
                             ge=0.5, le=3.0)
    guided_yaw_accel_rad_s2: float = _r(4.712, "ArduCopter ATC_ACCEL_Y_MAX: yaw-rate slew (rad/s²; 27000 "
                                        "cdeg/s²)", gt=0.0, le=20.0)
    guided_options: int = _r(0, "ArduCopter GUID_OPTIONS bitmask: 16 = do not stabilise position xy (the "
                             "wind pushes), 32 = nor velocity xy", ge=0, le=255)
    start_on_ground: bool = _r(True, "start landed at the initial position's x, y")
    home_lat_deg: float = _r(47.397742, "latitude of the local origin (deg); PX4 SITL's", ge=-90.0, le=90.0)
    home_lon_deg: float = _r(8.545594, "longitude of the local origin (deg)", ge=-180.0, le=180.0)
    home_alt_m: float = _r(488.0, "altitude AMSL of the local origin and of home (m)", ge=-500.0, le=9000.0)
    takeoff_alt_m: float = _r(2.5, "PX4 MIS_TAKEOFF_ALT, if NAV_TAKEOFF param7 is NaN (m)", gt=0.0, le=100.0)
    takeoff_speed_m_s: float = _r(1.0, "climb rate commanded during a takeoff (m/s)", gt=0.0, le=10.0)
    land_speed_m_s: float = _r(0.7, "descent rate in LAND, RTL (m/s); PX4 MPC_LAND_SPEED", gt=0.0, le=5.0)
    hold_gain: float = _r(1.0, "P gain of the position hold and position targets (1/s)", gt=0.0, le=10.0)
    max_speed_m_s: float = _r(5.0, "speed limit of the autopilot's own position loops (m/s)", gt=0.0, le=20.0)
    auto_disarm_s: float = _r(
        10.0, "disarm when armed this long on the ground (s); 0 = never (COM_DISARM_PRFLT, DISARM_DELAY)",
        ge=0.0, le=600.0,
    )
    pilot_mode_events: tuple[tuple[float, str], ...] = _r(
        (), "scripted pilot mode switches [[t_s, \"MODE\"], ...], t from simulator start"
    )
    # --- realism (issue 8); each models the real stack named in the doc (see sim/ for sources)
    origin_offset_m: tuple[float, float] = _r(
        (4.0, -3.0), "start point in the estimator's local frame, (north, east) m: the EKF origin is "
        "the first GPS fix / boot point, not the takeoff point", ge=-1e4, le=1e4,
    )
    ground_z_m: float = _r(
        0.6, "LOCAL_POSITION_NED z (m, down) of the ground under the start point: not 0 (baro origin)",
        ge=-1000.0, le=1000.0,
    )
    uplink_delay_s: float = _r(0.002, "link delay, companion -> vehicle (s)", ge=0.0, le=5.0)
    uplink_jitter_s: float = _r(0.001, "extra uniform delay in [0, jitter], -> vehicle (s)", ge=0.0, le=5.0)
    uplink_loss: float = _r(0.0, "probability a datagram to the vehicle is lost", ge=0.0, le=1.0)
    downlink_delay_s: float = _r(0.002, "link delay, vehicle -> companion (s)", ge=0.0, le=5.0)
    downlink_jitter_s: float = _r(0.001, "extra uniform delay in [0, jitter], vehicle -> (s)", ge=0.0, le=5.0)
    downlink_loss: float = _r(0.0, "probability a datagram from the vehicle is lost", ge=0.0, le=1.0)
    baud: int = _r(
        0, "the companion link is a serial line (a TELEM port, a radio) at this baud rate: baud/10 bytes/s "
        "each way (8N1), the vehicle's transmit buffer drains at that rate (sim/bandwidth.py); 0 = not a "
        "serial link (UDP, Ethernet): no byte limit", ge=0, le=12_000_000,
    )
    stream_scaling: bool | None = _r(
        None, "with sim.baud: PX4 scales every stream down to its data rate baud/20 "
        "(Mavlink::update_rate_mult); false = it does not, and frames that do not fit its buffer are "
        "dropped; default: on for PX4. ArduPilot never scales: it defers a message until the port has "
        "room (HAVE_PAYLOAD_SPACE)",
    )
    burst_good_s: float = _r(
        0.0, "bursty loss (Gilbert-Elliott, both directions): mean time between bursts, exponential (s); "
        "0 = i.i.d. loss only", ge=0.0, le=3600.0,
    )
    burst_bad_s: float = _r(0.2, "mean length of a loss burst, exponential (s); Wi-Fi drops 0.1-0.3 s",
                            gt=0.0, le=60.0)
    burst_loss: float = _r(1.0, "probability a datagram is lost during a burst", ge=0.0, le=1.0)
    seed: int = _r(0, "seed of the simulator's own randomness: link jitter and loss, estimator error", ge=0)
    estimator_events: tuple[tuple[float, str, float, float, float], ...] = _r(
        (), "scripted estimator jumps [[t_s, \"reset\" | \"glitch\", north_m, east_m, down_m], ...]: a reset "
        "is flagged (reset_counter), a glitch is not and lasts glitch_duration_s"
    )
    glitch_duration_s: float = _r(2.0, "how long a glitch shifts the estimate (s)", gt=0.0, le=600.0)
    yaw_resets: tuple[tuple[float, float], ...] = _r(
        (), "scripted EKF heading resets [[t_s, delta_deg], ...] (NED, + toward east): the reported "
        "heading starts off by minus their sum and each reset jumps it by delta_deg toward the truth; "
        "the vehicle does not turn; PX4 counts each in ODOMETRY.reset_counter, ArduPilot says so in a "
        "STATUSTEXT"
    )
    ekf_noise_pos_m: float = _r(
        0.01, "σ of the estimator's correlated (first-order Gauss-Markov) position error (m)", ge=0.0, le=10.0
    )
    ekf_noise_tau_s: float = _r(1.0, "correlation time of that error (s)", gt=0.0, le=1000.0)
    reboot_at_s: float | None = _r(
        None, "reboot the autopilot at this time from start (s): silent, then time_boot_ms, modes, "
        "stream rates, heartbeat sequence and the EKF origin start over", ge=0.0,
    )
    reboot_duration_s: float = _r(3.0, "how long a reboot keeps the vehicle silent (s)", gt=0.0, le=120.0)
    signing_key_file: str | None = _r(
        None, "MAVLink 2 signing key file (64 hex characters, or a passphrase: key = SHA-256): sign "
        "everything sent, refuse and count unsigned or wrongly signed input"
    )
    gps: bool = _r(
        True, "global position; false = indoor flight: PX4 refuses Hold and arming in it, ArduPilot sends no "
        "LOCAL_POSITION_NED and refuses GUIDED/LOITER until SET_GPS_GLOBAL_ORIGIN"
    )
    timesync_rate_hz: float | None = _r(
        None, "rate of the vehicle's own TIMESYNC requests (Hz; 0 = none); default the flavour's: PX4 10 "
        "(onboard link), ArduPilot 0.1", ge=0.0, le=100.0,
    )
    offboard_loss_action: Literal["position", "altitude", "stabilized", "return", "land", "hold"] = _r(
        "position", "PX4 COM_OBL_RC_ACT: failsafe after offboard loss (0 Position, 1 Altitude, 2 Stabilized, "
        "3 Return, 4 Land, 5 Hold); Position/Altitude/Stabilized need RC, else rc_loss_action"
    )
    # --- PX4 behaviours of issue 18 (sim/px4.py has the sources)
    rc_link: bool = _r(
        False, "PX4: a manual control (RC) link is present; without one a Position/Altitude/Stabilized "
        "offboard-loss fallback becomes NAV_RCL_ACT's (rc_loss_action)"
    )
    rc_loss_action: Literal["disabled", "hold", "return", "land"] = _r(
        "return", "PX4 NAV_RCL_ACT (0 disabled, 1 Hold, 2 Return, 3 Land); Hold/Return fall through to Land "
        "without a global position"
    )
    # PX4's defaults: COM_SPOOLUP_TIME 1.0 (src/modules/commander/commander_params.c), MPC_TKO_RAMP_T
    # 3.0 (src/modules/mc_pos_control/multicopter_takeoff_land_params.yaml)
    spoolup_time_s: float = _r(
        1.0, "PX4 COM_SPOOLUP_TIME: no thrust this long after arming (s); 0 = none", ge=0.0, le=30.0,
    )
    takeoff_ramp_s: float = _r(
        3.0, "PX4 MPC_TKO_RAMP_T: climb-rate limit ramp of a takeoff, from -g/MPC_Z_VEL_P_ACC (s); 0 = none",
        ge=0.0, le=30.0,
    )
    takeoff_tilt_max_deg: float = _r(
        12.0, "PX4 MPC_TILTMAX_LND: tilt limit until the takeoff ramp ends (deg)", gt=0.0, le=90.0
    )
    # PX4's velocity PID integral (sim/px4.py VelocityIntegrator derives the mapping): I/P of
    # MPC_XY_VEL_I_ACC 0.4 / MPC_XY_VEL_P_ACC 1.8 and MPC_Z_VEL_I_ACC 2.0 / MPC_Z_VEL_P_ACC 4.0
    px4_vel_i_xy: float = _r(
        0.2222, "PX4 MPC_XY_VEL_I_ACC / MPC_XY_VEL_P_ACC: the velocity loop's integral on the velocity "
        "over ground, as a rate on the velocity command (1/s): rejects a steady wind and gain error; 0 = "
        "off (the plain first-order model)", ge=0.0, le=10.0,
    )
    px4_vel_i_z: float = _r(
        0.5, "PX4 MPC_Z_VEL_I_ACC / MPC_Z_VEL_P_ACC: the same vertically (1/s), limited to g / "
        "MPC_Z_VEL_P_ACC on the command; 0 = off", ge=0.0, le=10.0,
    )
    tilt_max_deg: float = _r(
        45.0, "PX4 MPC_TILTMAX_AIR: tilt limit in flight (deg); the velocity integral's anti-windup "
        "tracks it", gt=0.0, le=90.0,
    )
    disarm_land_s: float = _r(
        2.0, "PX4 COM_DISARM_LAND: disarm this long after landing, any mode (s); 0 = never", ge=0.0, le=600.0
    )
    firmware_version: tuple[int, int, int] | None = _r(
        None, "(major, minor, patch) in AUTOPILOT_VERSION; default the flavour's (PX4 1.15.0, ArduCopter "
        "4.5.7); PX4 1.12.0 rotates BODY_NED velocity by the full attitude", ge=0, le=255,
    )
    preflight_failure: str = _r(
        "", "a pre-arm check that fails (e.g. \"Accel #0 uncalibrated\"): arming is refused, PX4 says "
        "'Preflight Fail: <it>' then 'Arming denied: ...', ArduCopter 'PreArm: <it>'; '' = none"
    )
    tilt_drag_per_s: float = _r(
        0.3, "linear drag the simulated attitude balances, tilt = atan((a + c*v)/g) (ATTITUDE) (1/s)",
        ge=0.0, le=5.0,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class VirtualConfig:
    """In-process flights on the virtual clock (``mavguide scenario``, ``sweep``, ``tune``,
    ``evaluate``, ``bench``, the tests): the daemon's loop against the simulator over ``[sim]``'s
    link (:class:`mavguide_sim.flight.VirtualFlight`).

    How long a solve takes on the virtual clock: ``"fixed"`` (``solve_time_s`` every solve; the
    default, so a run is bit-for-bit reproducible on any machine and under any load, which
    sweeps, tuning and evaluation need to compare configurations), ``"drawn"`` (lognormal with
    median ``solve_time_s`` and log-σ ``solve_time_sigma``, seeded by ``seed``: reproducible, with
    the spread of a real computer), or ``"measured"`` (the wall time of each solve on this
    machine: what this computer would fly, not reproducible).  A solve longer than the tick's wait
    is late exactly as in the daemon (h(x) flies).
    """

    solve_time: Literal["fixed", "drawn", "measured"] = _r(
        "fixed", "a solve's duration on the virtual clock: fixed, drawn (lognormal) or the measured wall "
        "time")
    solve_time_s: float = _r(0.005, "fixed: every solve's duration; drawn: the median (s)", gt=0.0, le=10.0)
    solve_time_sigma: float = _r(0.3, "drawn: σ of the duration's logarithm", ge=0.0, le=3.0)
    seed: int = _r(0, "drawn: seed of the solve durations", ge=0)
    engage_timeout_s: float = _r(
        60.0, "a flight that has not finished this long after its reference duration (or progress time "
        "limit) ends anyway (s): an engage that never came, a failsafe", gt=0.0, le=1e6)


@dataclass(frozen=True, slots=True, kw_only=True)
class IdentifyConfig:
    """``mavguide identify``: the identification flight's excitation and the fit's search ranges.

    Per axis (order x, y, z, yaw; heading-frame FLU, z up, yaw CCW): a doublet of steps
    +A, −A, 0 of ``step_s`` each, then a linear chirp A·sin(2π(f0·t + (f1 − f0)·t²/(2T))) of
    T = ``chirp_s``, then ``settle_s`` of position hold back to the box centre.  The centre is the
    engage point raised by ``climb_m`` (an engage on the ground climbs first); the excitation
    starts once the vehicle is within ``start_tolerance_m`` of it.  The axes not being excited
    hold the centre with a P gain ``hold_gain``.  Leaving the box |p − centre|∞ > ``box_m``
    aborts the excitation: zero velocity (hold) and the flight ends.
    """

    axes: tuple[Literal["x", "y", "z", "yaw"], ...] = _r(("x", "y", "z", "yaw"), "axes to excite, in order")
    amplitude: tuple[float, float, float, float] = _r(
        (0.5, 0.5, 0.4, 0.6), "excitation amplitude A per axis (m/s, m/s, m/s, rad/s)", gt=0.0, le=5.0
    )
    step_s: float = _r(2.0, "duration of each level of the doublet (s)", gt=0.0, le=30.0)
    chirp_s: float = _r(12.0, "chirp duration T (s); 0 = steps only", ge=0.0, le=120.0)
    chirp_f0_hz: float = _r(0.2, "chirp start frequency f0 (Hz)", gt=0.0, le=10.0)
    chirp_f1_hz: float = _r(1.5, "chirp end frequency f1 (Hz)", gt=0.0, le=10.0)
    settle_s: float = _r(3.0, "position hold after each axis (s)", ge=0.0, le=60.0)
    climb_m: float = _r(
        2.0, "box centre this far above the engage point: climb there first (m); 0 when engaging in the air",
        ge=0.0, le=100.0,
    )
    start_tolerance_m: float = _r(
        0.2, "excitation starts once within this distance of the box centre (m)", gt=0.0, le=10.0
    )
    climb_timeout_s: float = _r(30.0, "abort if the box centre is not reached within this time (s)", gt=0.0)
    box_m: float = _r(3.0, "half-width of the box around its centre (m)", gt=0.0, le=100.0)
    hold_gain: float = _r(0.6, "P gain holding the engage point on the other axes (1/s)", ge=0.0, le=5.0)
    max_delay_s: float = _r(0.4, "largest input delay the fit searches (s)", gt=0.0, le=2.0)
    min_excitation: float = _r(
        0.05, "smallest command standard deviation the fit accepts (m/s, rad/s)", gt=0.0, le=10.0
    )


#: ``profile``: the defaults a file's keys override, as dotted keys; "default" is the code's.
PROFILES: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {
        "controller.q_diag": (1e3, 1e3, 1e3, 1e3, 100.0, 100.0, 100.0, 100.0),
        "controller.r_rate_diag": (0.0, 0.0, 0.0, 0.0),
        "compensation.filter": False,
        "compensation.predict": False,
        "horizon.n_min": 2,
        "horizon.n_max": 50,
        # the paper's vehicle measures its state exactly (truth.noise is the scenario's own noise):
        # no simulated estimator error either (the one loop flies the simulator's EKF otherwise)
        "sim.ekf_noise_pos_m": 0.0,
        # the paper's simulation is the first-order model alone: no autopilot velocity loop
        # integrating away the 30 % gain error or the gusts
        "sim.px4_vel_i_xy": 0.0,
        "sim.px4_vel_i_z": 0.0,
    },
}

Profile = Literal["default", "paper"]


def _profile_doc() -> str:
    paper = ", ".join(f"{k} = {_doc_value(v)}" for k, v in PROFILES["paper"].items())
    return ("the defaults the file's keys override: default = the daemon's, for a real vehicle; paper = the "
            f"paper's section-5 setting (the scenario configs), i.e. {paper}")


def _doc_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return "[" + ", ".join(_doc_value(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True, slots=True, kw_only=True)
class Config:
    """A whole configuration file."""

    profile: Profile = _r("default", _profile_doc())
    model: ModelParams = _r(ModelParams(), "controller's model K, τ (identify per vehicle)")
    controller: ControllerConfig = _r(ControllerConfig(), "NMPC and backstepping")
    horizon: HorizonConfig = _r(HorizonConfig(), "Algorithm 1")
    compensation: CompensationConfig = _r(
        CompensationConfig(), "mavguide's state filter and delay compensation (not the vehicle's EKF)"
    )
    reference: ReferenceConfig = _r(ReferenceConfig(), "path and timing law")
    obstacles: tuple[ObstacleConfig, ...] = _r((), "obstacles ([[obstacles]] tables)")
    truth: TruthConfig = _r(TruthConfig(), "simulated vehicle")
    scenario: ScenarioConfig = _r(ScenarioConfig(), "scenario runs")
    service: ServiceConfig = _r(ServiceConfig(), "daemon")
    sim: SimConfig = _r(SimConfig(), "simulator")
    identify: IdentifyConfig = _r(IdentifyConfig(), "mavguide identify")
    mission: MissionConfig = _r(MissionConfig(), "reference.source = 'mission': the vehicle's plans")
    virtual: VirtualConfig = _r(VirtualConfig(), "in-process flights on the virtual clock")
    source: str = field(default="<defaults>", compare=False, metadata={"internal": True})


# --------------------------------------------------------------------------- builder


def _fail(file: str, key: str, msg: str) -> typing.NoReturn:
    raise ConfigError(f"{file}: key '{key}': {msg}")


def _range_text(md: Mapping[str, Any]) -> str:
    parts = []
    for k, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if k in md:
            parts.append(f"{sym} {md[k]:g}")
    return " and ".join(parts)


def range_text(md: Mapping[str, Any]) -> str:
    """A field's allowed range as text (``"> 0 and <= 1e+07"``; "" when unbounded)."""
    return _range_text(md)


def _check_range(value: float, md: Mapping[str, Any], file: str, key: str) -> None:
    ok = math.isfinite(value)
    ok = ok and ("gt" not in md or value > md["gt"]) and ("ge" not in md or value >= md["ge"])
    ok = ok and ("lt" not in md or value < md["lt"]) and ("le" not in md or value <= md["le"])
    if not ok:
        allowed = _range_text(md) or "a finite number"
        _fail(file, key, f"value {value!r} out of range; allowed: {allowed}")


def _convert(tp: Any, value: Any, md: Mapping[str, Any], file: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, md, file, key)
    if origin is Literal:
        if value not in args:
            _fail(file, key, f"value {value!r} not allowed; allowed: {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            _fail(file, key, f"expected a table, got {type(value).__name__}")
        return _build(typing.cast(type, tp), value, file, key)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            _fail(file, key, f"expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, md, file, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(file, key, f"expected an array of {len(args)} numbers, got {len(value)}")
        return tuple(
            _convert(a, v, md, file, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            _fail(file, key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            allowed = _range_text(md) or "any integer"
            _fail(file, key, f"expected an integer, got {value!r}; allowed: {allowed}")
        _check_range(value, md, file, key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            allowed = _range_text(md) or "a finite number"
            _fail(file, key, f"expected a number, got {value!r}; allowed: {allowed}")
        _check_range(float(value), md, file, key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            _fail(file, key, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {key}")  # programming error


#: keys that existed once: what to do instead (a clearer message than "unknown key")
REMOVED_KEYS: dict[str, str] = {
    "service.solve_wait_s": "removed: a tick waits horizon.budget_s (Algorithm 1's solve budget) + "
                            "service.solve_margin_s, one budget for both",
    "estimator": "renamed [compensation] (mavguide's own Kalman filter and delay compensation; the "
                 "vehicle's EKF is not configured here): rename the table, its keys are unchanged",
    "truth.link": "removed: every in-process run flies the daemon's loop against the simulator over "
                  "one link model, [sim] uplink_delay_s / downlink_delay_s (rtt/2 each way), "
                  "uplink_jitter_s / downlink_jitter_s, uplink_loss / downlink_loss, burst_*, with "
                  "sim.local_position_rate_hz for telemetry_hz and [virtual] solve_time_s for solve_s; "
                  "delete the table",
    "service.test_faults": "removed: fault injection is not part of a flight config any more (tests "
                           "wrap the worker's controller, tests/faults.py); delete the table",
}


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints`` of a schema class, once per class (it evaluates every string
    annotation anew each call: most of a sweep's expansion time, thousands of configs)."""
    return typing.get_type_hints(cls)


def _build(cls: type, data: Mapping[str, Any], file: str, prefix: str) -> Any:
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        if key in REMOVED_KEYS:
            _fail(file, key, REMOVED_KEYS[key])
        if name not in fields:
            _fail(file, key, f"unknown key; allowed keys here: {', '.join(sorted(fields))}")
        kwargs[name] = _convert(hints[name], value, fields[name].metadata, file, key)
    missing = [
        n for n, f in fields.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        _fail(file, f"{prefix}.{missing[0]}" if prefix else missing[0], "required key is missing")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        _fail(file, prefix or "<top>", str(exc))


#: defaults of the one solve budget, as fractions of controller.dt_s (δ)
BUDGET_FRACTION = 0.6   # horizon.budget_s
MARGIN_FRACTION = 0.1   # service.solve_margin_s
MAX_WAIT_FRACTION = 0.95  # budget + margin: the command must leave before the next tick


def solve_timing(cfg: Config) -> tuple[float, float]:
    """(budget_s, wait_s): Algorithm 1's budget and how long a tick waits for the solve (s)."""
    dt = cfg.controller.dt_s
    budget = cfg.horizon.budget_s if cfg.horizon.budget_s is not None else BUDGET_FRACTION * dt
    margin = cfg.service.solve_margin_s if cfg.service.solve_margin_s is not None else MARGIN_FRACTION * dt
    return budget, budget + margin


def _check_cross(cfg: Config, file: str) -> None:
    svc = cfg.service
    if svc.time_ahead_max_s >= svc.state_timeout_s:
        _fail(file, "service.time_ahead_max_s",
              f"{svc.time_ahead_max_s:g} out of range; allowed: < service.state_timeout_s = "
              f"{svc.state_timeout_s:g} "
              "(a forged timestamp that far ahead would skip the position-jump check)")
    budget, wait = solve_timing(cfg)
    if wait > MAX_WAIT_FRACTION * cfg.controller.dt_s * (1.0 + 1e-12):
        cap = MAX_WAIT_FRACTION * cfg.controller.dt_s
        _fail(file, "horizon.budget_s",
              f"horizon.budget_s + service.solve_margin_s = {budget:g} + {wait - budget:g} s out of range; "
              f"allowed: <= {MAX_WAIT_FRACTION:g}·controller.dt_s = {cap:g} s "
              "(the tick's command must leave before the next tick)")
    h = cfg.horizon
    if h.n_min > h.n_max:
        _fail(file, "horizon.n_min", f"{h.n_min} must be <= horizon.n_max = {h.n_max}")
    if not h.n_min <= cfg.controller.horizon <= h.n_max:
        _fail(file, "controller.horizon",
              f"{cfg.controller.horizon} out of range; allowed: {h.n_min} ..= {h.n_max} "
              "(horizon.n_min/n_max)")
    ref = cfg.reference
    if ref.path in ("spline", "polyline") and len(ref.waypoints_m) < 2:
        _fail(file, "reference.waypoints_m", f"a {ref.path} needs at least 2 waypoints")
    if ref.timing == "progress" and cfg.controller.stability == "paper":
        _fail(file, "controller.stability",
              "'paper' ((7e) at the sampling instant, linear in û₀ only for a clock reference) is not "
              "available with reference.timing = 'progress'; allowed there: 'discrete', 'off'")
    for i, o in enumerate(cfg.obstacles):
        if o.sharpness * o.safe_radius_m**2 > 700.0:
            _fail(file, f"obstacles[{i}].sharpness",
                  f"k·r_s² = {o.sharpness * o.safe_radius_m**2:g} overflows exp(); allowed: <= 700")
        if o.shape == "polygon":
            why = polygon_problem(o.vertices_m)
            if why:
                _fail(file, f"obstacles[{i}].vertices_m", why)
        elif o.vertices_m:
            _fail(file, f"obstacles[{i}].vertices_m", f"only a polygon has vertices (shape = {o.shape!r})")
        if o.inclusion and o.shape == "cylinder" and not o.radius_m > o.safe_radius_m:
            _fail(file, f"obstacles[{i}].radius_m",
                  f"an inclusion cylinder needs radius_m > safe_radius_m (the margin), got {o.radius_m:g}")
        if o.inclusion and o.shape == "sphere":
            _fail(file, f"obstacles[{i}].inclusion",
                  "a sphere cannot be an inclusion; allowed: cylinder, polygon")


def polygon_problem(vertices: tuple[tuple[float, float], ...]) -> str:
    """Why ``vertices`` (x, y) do not make a convex polygon ("" when they do): at least 3, no two
    consecutive alike, every turn the same way (collinear neighbours allowed)."""
    n = len(vertices)
    if n < 3:
        return f"a polygon needs at least 3 vertices, got {n}"
    sign = 0.0
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = vertices[i], vertices[(i + 1) % n], vertices[(i + 2) % n]
        if math.hypot(x1 - x0, y1 - y0) < 1e-6:
            return f"vertices {i} and {(i + 1) % n} coincide"
        cross = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        if abs(cross) < 1e-9:
            continue
        if sign and cross * sign < 0:
            return "the polygon is not convex (split it into convex pieces, one obstacle each)"
        sign = cross
    if not sign:
        return "the vertices are collinear"
    return ""


def _with_profile(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``data`` on top of its profile's defaults (the file's keys win)."""
    name = data.get("profile", "default")
    if not isinstance(name, str) or name not in PROFILES:
        _fail(source, "profile", f"value {name!r} not allowed; allowed: {', '.join(map(repr, PROFILES))}")
    out: dict[str, Any] = dict(data)
    for dotted, value in PROFILES[name].items():
        *sections, leaf = dotted.split(".")
        node: Any = out
        for sec in sections:
            child = node.get(sec)
            if child is not None and not isinstance(child, Mapping):
                node = None  # not a table: the builder names the key
                break
            node[sec] = node = dict(child or {})
        if node is not None and leaf not in node:
            node[leaf] = list(value) if isinstance(value, tuple) else value
    return out


def profile_keys(name: str) -> dict[str, Any]:
    """The dotted keys and values profile ``name`` sets (:data:`PROFILES`)."""
    return dict(PROFILES[name])


def non_default_keys(cfg: Config) -> list[tuple[str, Any, Any]]:
    """(dotted key, value, code default) of every key whose value differs from the code's default
    (the daemon's safe one), in schema order; arrays of tables (obstacles, gusts, runs) as one key."""
    out: list[tuple[str, Any, Any]] = []

    def walk(obj: Any, ref: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            if f.metadata.get("internal"):
                continue
            key = f"{prefix}.{f.name}" if prefix else f.name
            v, d = getattr(obj, f.name), getattr(ref, f.name)
            if dataclasses.is_dataclass(v) and not isinstance(v, type) and type(v) is type(d):
                walk(v, d, key)
            elif v != d:
                out.append((key, v, d))

    walk(cfg, Config(), "")
    return out


def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> Config:
    """Build and validate a :class:`Config` from a TOML-like mapping (types, ranges, cross-key rules).

    A top-level ``profile`` (:data:`PROFILES`) sets the defaults of the keys the mapping leaves out.

    Whether the reference path is flyable (Assumption 3.1) needs the path's derivatives, which
    live in :mod:`mavguide.control.reference`; that check is
    :func:`mavguide.control.reference.validate_config`, run by ``Guidance`` and ``mavguide check``
    (so this module imports nothing of the control package but the model's parameter record)."""
    cfg = _build(Config, _with_profile(data, source), source, "")
    cfg = dataclasses.replace(cfg, source=source)
    _check_cross(cfg, source)
    return cfg


def load(path: str | Path) -> Config:
    """Read and validate a TOML configuration file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read as a config file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return from_dict(data, source=str(p))


def _type_name(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return f"{_type_name(inner[0])} or unset"
    if origin is Literal:
        return " | ".join(f'"{a}"' for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array of {_type_name(args[0])}"
        return f"{_type_name(args[0])}[{len(args)}]" if len(set(args)) == 1 else "array"
    return getattr(tp, "__name__", str(tp))


def describe(cls: type = Config, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, type, default, doc + range) rows for every key: the README's config reference."""
    rows: list[tuple[str, str, str, str]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(typing.cast(type, tp), key))
            continue
        args = typing.get_args(tp)
        if typing.get_origin(tp) is tuple and args and dataclasses.is_dataclass(args[0]):
            rows.extend(describe(typing.cast(type, args[0]), f"{key}[]"))
            continue
        default = "required" if f.default is dataclasses.MISSING else repr(f.default)
        rng = _range_text(f.metadata)
        doc = f.metadata.get("doc", "") + (f" ({rng})" if rng else "")
        rows.append((key, _type_name(tp), default, doc))
    return rows


def markdown_reference() -> str:
    """The README's configuration table (``python -m mavguide.config``)."""
    lines = ["| key | type | default | meaning (allowed range) |", "|---|---|---|---|"]
    for key, tname, default, doc in describe():
        lines.append(f"| `{key}` | {tname} | `{default}` | {doc} |")
    return "\n".join(lines)


def shipped_configs() -> Path:
    """The folder of the shipped configs (the data package ``mavguide.configs``, any install)."""
    import mavguide.configs

    return Path(mavguide.configs.__file__).resolve().parent


def find_config(name_or_path: str) -> Path:
    """A name (``circle``) -> ``./configs/circle.toml`` if present, else the shipped one; a path
    (``.toml`` suffix or an existing file) is returned as is."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return p
    for base in (Path.cwd() / "configs", shipped_configs()):
        cand = base / f"{name_or_path}.toml"
        if cand.exists():
            return cand
    known = sorted(q.stem for q in shipped_configs().glob("*.toml"))
    raise ConfigError(f"no scenario or config named {name_or_path!r}; known: {', '.join(known)}")


if __name__ == "__main__":
    print(markdown_reference())
