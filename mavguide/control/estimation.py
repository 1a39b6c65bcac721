"""State estimation and delay compensation in front of the guidance law, on the model (3). Pure.

Two pieces, both fed with the telemetry samples and the commands actually sent, both taking
every time as an argument (seconds on one monotonic time base the caller chooses; the daemon
uses the vehicle's own timestamps mapped onto its clock):

- :class:`StateEstimator`: an extended Kalman filter on the model (3) — the kinematics rotate the
  body velocities by ψ, so the transition is linearised at the estimate.  Prediction integrates
  (3) under the commands in effect (the model's K, τ), process noise covers what the model does not
  know (gain error, wind); the update uses the full measured state (position and velocity from
  LOCAL_POSITION_NED, yaw and yaw rate from ATTITUDE) with the yaw innovation wrapped.  With the
  disturbance states the position moves at η̇ = R(ψ)·v + w and the measured velocity is over ground,
  as an autopilot's EKF reports it: v + Rᵀ(ψ)·w in the heading frame (w ENU; v the velocity the
  vehicle's velocity loop follows, heading-frame FLU).
- :func:`predict`: the state at the instant the next command takes effect, by integrating (3)
  from the estimate's time under the commands still in flight (:class:`CommandHistory`).  That
  instant is the measurement time + telemetry age + solve time + link latency + actuation delay;
  :func:`effect_time` writes it out.

Both run compiled (``ekf.c`` beside this module, built on first use through fastrti's compile
cache) when a C compiler is there, else in their pure-Python form; the two agree to 1e-12.

ENU/FLU frame, SI units, state x = [x, y, z, ψ, u, v, w, r], command u = [u_x, u_y, u_z, u_ψ].
"""

from __future__ import annotations

import bisect
import ctypes
import functools
import itertools
import logging
import math
import threading
from dataclasses import dataclass
from importlib import resources

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import CompensationConfig, ModelParams
from mavguide.control.model import NU, NX
from mavguide.control.noise import MeasurementNoise

__all__ = ["CommandHistory", "DelayCompensator", "StateEstimator", "VehicleClock", "compiled_filter",
           "effect_time", "predict"]

log = logging.getLogger(__name__)

try:  # np.linalg.inv's own LAPACK gufunc, without the wrapper's checks and errstate (same result)
    from numpy.linalg import _umath_linalg

    def _inv(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return _umath_linalg.inv(a, signature="d->d")  # type: ignore[no-any-return]
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _inv = np.linalg.inv  # type: ignore[assignment]

MAX_STEP_S = 0.01  # integration sub-step of the prediction (s): RK4, well below the smallest τ
_HEADING = [3, 7]  # ψ and r in the state: what an ATTITUDE sample measures

#: The shipped C of the filter step (package data of ``mavguide.control``): see :func:`compiled_filter`.
EKF_SOURCE_FILE = "ekf.c"
_EKF: list[ctypes.CDLL | None] = []  # the loaded library (or None: not available), once per process
_EKF_LOCK = threading.Lock()
_DEFERRED = [False]  # defer_compile(): compiled_filter() does not build until asked with build=True
_P = ctypes.c_void_p
_D = ctypes.c_double
_I = ctypes.c_int


def _ekf_not_used(cause: str) -> None:
    log.warning("the Kalman filter's C is not used, its Python form runs instead: %s", cause)


def defer_compile() -> None:
    """From now on :func:`compiled_filter` builds only when called with ``build=True`` (the daemon:
    its solver thread builds the library after the solvers, where a slow compiler is cancellable
    and does not hold up the start); until then filters run their Python form, and each switches
    to the C at its next sample once the library is there."""
    _DEFERRED[0] = True


def compiled_filter(build: bool = False) -> ctypes.CDLL | None:
    """The filter step compiled from ``ekf.c`` (the system C compiler, fastrti's compile cache);
    None without a compiler or when the build fails (one WARNING names the cause; the filter then
    runs its pure-Python form, the same filter).  Built or loaded once per process; after
    :func:`defer_compile` only when ``build`` (None before that)."""
    if not _EKF and _DEFERRED[0] and not build:
        return None
    with _EKF_LOCK:
        if not _EKF:
            from mavguide.control.fastrti import _compile  # casadi: imported only when needed

            src = resources.files("mavguide.control").joinpath(EKF_SOURCE_FILE).read_text(encoding="utf-8")
            lib = _compile(src, _ekf_not_used)
            if lib is not None:
                lib.ekf_predict.argtypes = [_P, _I, _P, _P, _P, _P, _P, _P, _D]
                lib.ekf_predict.restype = None
                lib.ekf_propagate.argtypes = [_I, _P, _P, _P, _P, _P, _D]
                lib.ekf_propagate.restype = None
                lib.ekf_update.argtypes = [_I, _P, _P, _P, _P, _D]
                lib.ekf_update.restype = _I
                lib.ekf_update_heading.argtypes = [_I, _P, _P, _D, _D, _D, _D, _D]
                lib.ekf_update_heading.restype = _I
            _EKF.append(lib)
        return _EKF[0]


class CommandHistory:
    """Commands sent, each with the instant it takes effect on the vehicle (s).

    ``add(t_effect_s, u)`` in non-decreasing time; :meth:`at` gives the command in effect at a
    time (the latest whose effect time is ≤ it; ``initial`` before the first).  Keeps the
    commands of the last ``keep_s`` seconds of effect times, and the one in effect at their start:
    a time window, not a count, so the history spans the same time whatever the control rate
    (a 64-command window was 6.4 s at 10 Hz but 0.64 s at 100 Hz, shorter than a slow link's
    telemetry age plus latency).  Look-ups bisect (the window holds hundreds of commands at 50 Hz).
    """

    def __init__(self, initial: ArrayLike = (0.0, 0.0, 0.0, 0.0), keep_s: float = 10.0) -> None:
        self._initial = np.asarray(initial, float).reshape(NU).copy()
        self.keep_s = keep_s
        self._t: list[float] = []
        self._u: list[NDArray[np.float64]] = []
        self._uf: list[tuple[float, ...]] = []  # the same commands as float tuples (the prediction's)
        self._initial_f = tuple(self._initial.tolist())

    def add(self, t_effect_s: float, u: ArrayLike) -> None:
        """Record that command ``u`` (4,) acts from ``t_effect_s`` on; non-finite entries are ignored."""
        uu = np.asarray(u, float).reshape(NU)
        if not (math.isfinite(t_effect_s) and np.isfinite(uu).all()):
            return
        t = float(t_effect_s)
        k = bisect.bisect_right(self._t, t)  # out of order: the newer wins over later ones
        del self._t[k:], self._u[k:], self._uf[k:]
        self._t.append(t)
        self._u.append(uu.copy())
        self._uf.append(tuple(uu.tolist()))
        old = bisect.bisect_left(self._t, t - self.keep_s) - 1  # keep the one in effect at the start
        if old > 0:
            del self._t[:old], self._u[:old], self._uf[:old]

    def __len__(self) -> int:
        """How many commands are remembered."""
        return len(self._t)

    def clear(self, initial: ArrayLike = (0.0, 0.0, 0.0, 0.0)) -> None:
        """Forget every command (e.g. after an engage or a stale-state hold)."""
        self._initial = np.asarray(initial, float).reshape(NU).copy()
        self._initial_f = tuple(self._initial.tolist())
        self._t.clear()
        self._u.clear()
        self._uf.clear()

    def at(self, t_s: float) -> NDArray[np.float64]:
        """The command in effect at ``t_s``."""
        k = bisect.bisect_right(self._t, t_s)
        return self._u[k - 1] if k else self._initial

    def at_floats(self, t_s: float) -> tuple[float, ...]:
        """:meth:`at` as a tuple of floats (kept with each command: the prediction's hot path)."""
        k = bisect.bisect_right(self._t, t_s)
        return self._uf[k - 1] if k else self._initial_f

    def switches(self, t0_s: float, t1_s: float) -> list[float]:
        """Effect times strictly inside (t0_s, t1_s), ascending."""
        return self._t[bisect.bisect_right(self._t, t0_s):bisect.bisect_left(self._t, t1_s)]


@functools.lru_cache(maxsize=16)
def _rates(params: ModelParams) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(S diagonal −1/τ, F diagonal K/τ) of (3) as floats, computed as ModelParams does (cached:
    the parameters are frozen)."""
    return (tuple(-1.0 / float(t) for t in params.tau_s),
            tuple(float(k) / float(t) for k, t in zip(params.gain, params.tau_s, strict=True)))


@functools.lru_cache(maxsize=16)
def _rates_c(params: ModelParams) -> tuple[ctypes.Array[ctypes.c_double], ctypes.Array[ctypes.c_double]]:
    """:func:`_rates` as C arrays (4,) each, for the compiled filter (cached, read-only by the C)."""
    sd, fd = _rates(params)
    return (ctypes.c_double * 4)(*sd), (ctypes.c_double * 4)(*fd)


class _Segments:
    """A prediction's spans for the C (``ekf_predict``): the edges [t0, switches..., t1] and the
    command in effect on each span, in buffers kept between calls (grown when a span has more
    switches than they hold)."""

    def __init__(self, cap: int = 32) -> None:
        self._alloc(cap)

    def _alloc(self, cap: int) -> None:
        self.cap = cap
        self.edges = (ctypes.c_double * (cap + 1))()
        self.us = (ctypes.c_double * (4 * cap))()
        self.edges_a = ctypes.addressof(self.edges)
        self.us_a = ctypes.addressof(self.us)

    def fill(self, t0_s: float, t1_s: float, commands: CommandHistory) -> int:
        """The spans of (t0_s, t1_s) under ``commands``; returns their number."""
        sw = commands.switches(t0_s, t1_s)
        k = len(sw) + 1
        if k > self.cap:
            self._alloc(2 * k)
        e, us, at = self.edges, self.us, commands.at_floats
        e[0] = t0_s
        e[k] = t1_s
        us[0:4] = at(t0_s)  # type: ignore[call-overload]  # a tuple of floats: ctypes takes any sequence
        for j, t in enumerate(sw, 1):
            e[j] = t
            us[4 * j:4 * j + 4] = at(t)  # type: ignore[call-overload]
        return k


_LOCAL = threading.local()  # predict()'s spans, one buffer per thread


def _rk4(x: list[float], u: tuple[float, ...], sd: tuple[float, ...], fd: tuple[float, ...],
         h: float) -> list[float]:
    """One RK4 step of (3) on plain floats (x (8,) ENU/FLU, u (4,) FLU, h in s).

    The same arithmetic, operation for operation, as RK4 of :func:`mavguide.control.model.dynamics`
    on numpy arrays (η̇ = R(ψ) v_b, v̇_b = S v_b + F u): at 50 Hz control and 100 Hz telemetry
    the filter and the prediction take tens of these steps per tick, and numpy's per-call cost
    on an 8-vector was most of the daemon's tick (``tests/unit/test_estimation.py`` pins the
    two to each other).
    """
    s0, s1, s2, s3 = sd
    f0, f1, f2, f3 = fd[0] * u[0], fd[1] * u[1], fd[2] * u[2], fd[3] * u[3]
    cos, sin = math.cos, math.sin
    x3, x4, x5, x6, x7 = x[3:]

    def f(p: float, a: float, b: float, w: float, r: float) -> tuple[float, ...]:
        c, s = cos(p), sin(p)
        return (c * a - s * b, s * a + c * b, w, r,
                s0 * a + f0, s1 * b + f1, s2 * w + f2, s3 * r + f3)

    k1 = f(x3, x4, x5, x6, x7)
    hh = 0.5 * h
    k2 = f(x3 + hh * k1[3], x4 + hh * k1[4], x5 + hh * k1[5], x6 + hh * k1[6], x7 + hh * k1[7])
    k3 = f(x3 + hh * k2[3], x4 + hh * k2[4], x5 + hh * k2[5], x6 + hh * k2[6], x7 + hh * k2[7])
    k4 = f(x3 + h * k3[3], x4 + h * k3[4], x5 + h * k3[5], x6 + h * k3[6], x7 + h * k3[7])
    h6 = h / 6.0
    return [xi + h6 * (a + 2.0 * b + 2.0 * c + d)
            for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)]


def predict(x: ArrayLike, t0_s: float, t1_s: float, commands: CommandHistory,
            params: ModelParams, *, input_disturbance: ArrayLike | None = None,
            drift_m_s: ArrayLike | None = None) -> NDArray[np.float64]:
    """The state at ``t1_s`` from the state at ``t0_s`` under the model (3) and the commands in flight.

    RK4 with sub-steps of at most 10 ms, split at every instant a command takes effect.

    Parameters
    ----------
    x : array_like, shape (8,)
        x(t0) = [x, y, z, ψ, u, v, w, r], ENU/FLU, SI units.
    t0_s, t1_s : float
        From and to (s, one time base with ``commands``); ``t1_s <= t0_s`` returns ``x`` unchanged.
    commands : CommandHistory
        The commands sent, each with the instant it takes effect on the vehicle.
    params : ModelParams
        K and τ (s) per axis of the model.
    input_disturbance : array_like, shape (4,), optional
        d: the vehicle answers K·(u + d) (m/s, rad/s; constant over the span).
    drift_m_s : array_like, shape (3,), optional
        w: the position moves at R(ψ)·v + w (ENU, m/s; constant): added as w·(t1 − t0), exact
        since no state depends on the position.

    Returns
    -------
    ndarray, shape (8,)
        x(t1), ENU/FLU.

    Examples
    --------
    At rest with a 1 m/s forward command acting from t = 0 (K = 1, τ = 0.5 s), 1 s later the
    forward speed is 1 − e⁻² ≈ 0.86 m/s:

    >>> from mavguide.config import ModelParams
    >>> h = CommandHistory()
    >>> h.add(0.0, [1.0, 0.0, 0.0, 0.0])
    >>> x1 = predict(np.zeros(8), 0.0, 1.0, h, ModelParams(gain=(1, 1, 1, 1), tau_s=(0.5, 0.5, 0.5, 0.5)))
    >>> round(float(x1[4]), 3), round(float(x1[0]), 3)
    (0.865, 0.568)
    """
    xx = np.asarray(x, float).reshape(NX).copy()
    if not t1_s > t0_s:
        return xx
    lib = _EKF[0] if _EKF else compiled_filter()
    if lib is not None:
        seg = getattr(_LOCAL, "seg", None)
        if seg is None:
            seg = _LOCAL.seg = _Segments()
        k = seg.fill(t0_s, t1_s, commands)
        sdc, fdc = _rates_c(params)
        dc = None if input_disturbance is None else np.asarray(input_disturbance, float).reshape(NU).copy()
        wc = None if drift_m_s is None else np.asarray(drift_m_s, float).reshape(3).copy()
        lib.ekf_predict(xx.ctypes.data, k, seg.edges_a, seg.us_a, None if dc is None else dc.ctypes.data,
                        None if wc is None else wc.ctypes.data, ctypes.addressof(sdc), ctypes.addressof(fdc),
                        MAX_STEP_S)
        return xx
    sd, fd = _rates(params)
    dist = None if input_disturbance is None else np.asarray(input_disturbance, float).reshape(NU).tolist()
    drift = None if drift_m_s is None else np.asarray(drift_m_s, float).reshape(3).tolist()
    return np.array(_predict_floats(xx.tolist(), t0_s, t1_s, commands, sd, fd, dist, drift), dtype=float)


def _predict_floats(xs: list[float], t0_s: float, t1_s: float, commands: CommandHistory,
                    sd: tuple[float, ...], fd: tuple[float, ...], dist: list[float] | None,
                    drift: list[float] | None) -> list[float]:
    """:func:`predict` on plain floats: ``xs`` (8,), ``sd``, ``fd`` of :func:`_rates`, ``dist`` d
    (4,) and ``drift`` w (3,) or None; the same arithmetic, operation for operation."""
    if not t1_s > t0_s:
        return xs
    edges = [t0_s, *commands.switches(t0_s, t1_s), t1_s]
    for a, b in itertools.pairwise(edges):
        ua = commands.at_floats(a)
        u = ua if dist is None else tuple(ui + di for ui, di in zip(ua, dist, strict=True))
        n = max(1, math.ceil((b - a) / MAX_STEP_S - 1e-9))
        h = (b - a) / n
        for _ in range(n):
            xs = _rk4(xs, u, sd, fd, h)
    if drift is not None:
        span = t1_s - t0_s
        xs = [xs[0] + drift[0] * span, xs[1] + drift[1] * span, xs[2] + drift[2] * span, *xs[3:]]
    return xs


def effect_time(t_meas_s: float, *, solve_s: float, link_latency_s: float, actuation_delay_s: float,
                now_s: float | None = None) -> float:
    """When a command computed from a sample taken at ``t_meas_s`` takes effect on the vehicle.

    effect = now + solve time + uplink latency + actuation delay; the telemetry age is
    ``now_s − t_meas_s``, so the prediction spans ``effect − t_meas_s`` in all.

    Parameters
    ----------
    t_meas_s : float
        When the sample was taken (s, on the local clock).
    solve_s : float
        The solve time (s; the daemon's running mean).
    link_latency_s : float
        One-way uplink latency (s; half the TIMESYNC round trip, or ``compensation.link_latency_s``).
    actuation_delay_s : float
        The vehicle's delay from setpoint received to response (s; ``compensation.actuation_delay_s``).
    now_s : float, optional
        The tick (s); default ``t_meas_s`` (no telemetry age).

    Returns
    -------
    float
        The effect time (s, same clock). Negative inputs count as 0.
    """
    now = t_meas_s if now_s is None else now_s
    return now + max(solve_s, 0.0) + max(link_latency_s, 0.0) + max(actuation_delay_s, 0.0)


class VehicleClock:
    """The vehicle's sample timestamps (``time_boot_ms``) on the local clock, from arrivals alone.

    offset = min over samples of (arrival − vehicle time): the sample that arrived fastest
    fixes it (the minimum filter of NTP), so queueing and jitter do not make a sample look
    fresher than it is; what stays unknown is the link's minimum one-way delay, which the caller
    subtracts (the TIMESYNC half round trip, or ``compensation.link_latency_s``).  The minimum ages
    by ``drift`` (s per s of vehicle time, 200 ppm: crystal clocks differ by tens of ppm) so a
    vehicle clock running slow does not make samples look ever older.  A vehicle time going back
    by more than ``reboot_s`` (a reboot restarts ``time_boot_ms``) starts over.  Times in s.
    """

    def __init__(self, reboot_s: float = 1.0, drift: float = 2e-4) -> None:
        self.reboot_s = reboot_s
        self.drift = drift
        self._offset = math.inf
        self._last = -math.inf

    @property
    def offset_s(self) -> float:
        """min(arrival − vehicle time) so far (s; inf before a sample)."""
        return self._offset

    def observe(self, vehicle_s: float, arrival_s: float) -> None:
        """One sample: its vehicle time and its arrival on the local clock."""
        if not (math.isfinite(vehicle_s) and math.isfinite(arrival_s)):
            return
        if vehicle_s < self._last - self.reboot_s:
            self._offset = math.inf
        elif math.isfinite(self._offset) and vehicle_s > self._last:
            self._offset += self.drift * (vehicle_s - self._last)
        self._last = max(self._last, vehicle_s) if math.isfinite(self._offset) else vehicle_s
        self._offset = min(self._offset, arrival_s - vehicle_s)

    def local(self, vehicle_s: float) -> float:
        """When a sample with vehicle time ``vehicle_s`` would have arrived over the fastest path
        seen (local clock, s; NaN before a sample)."""
        return vehicle_s + self._offset if math.isfinite(self._offset) else math.nan


@functools.lru_cache(maxsize=32)
def _transition_template(params: ModelParams, n: int) -> NDArray[np.float64]:
    """The identity part of Φ (n×n; n = 8, or 15 with the disturbance states): the entries of
    :func:`_transition` that are 1 whatever x and δ (read-only)."""
    phi = np.zeros((n, n))
    for i in (0, 1, 2, 3, *range(NX, n)):
        phi[i, i] = 1.0
    phi.flags.writeable = False
    return phi


def _transition(x: list[float], params: ModelParams, dt: float, n: int,
                rates: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
                template: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Φ = I + δ·A + δ²/2·A² of (3) linearised at x (n×n), written entry by entry.

    A = ∂f/∂x: the kinematics' rotation (ẋ, ẏ on ψ, u, v), ż = w, ψ̇ = r, the S block; with the
    disturbance states (n = 15) v̇ = S v + F (u + d) and ṗ = R v + w add the F block and I.  Every
    entry of A² is a single product (row x of A²: ∂ẋ/∂ψ at r, c·s_u at u, −s·s_v at v, c·f_u at
    d_u, −s·f_v at d_v), so each entry here is the float numpy's 8×8 (15×15) form computes, at a
    fraction of its cost (four array operations and a 15×15 product per sample at 100 Hz).
    ``rates`` (:func:`_rates`) and ``template`` (:func:`_transition_template`) may be passed in
    (the filter keeps them: a frozen dataclass's hash costs more than the look-up saves).
    """
    sd, fd = rates if rates is not None else _rates(params)
    psi, u, v = x[3], x[4], x[5]
    c, s = math.cos(psi), math.sin(psi)
    s0, s1, s2, s3 = sd
    c2 = 0.5 * dt * dt
    a_xp, a_yp = -s * u - c * v, c * u - s * v  # ∂ẋ/∂ψ, ∂ẏ/∂ψ
    phi = (template if template is not None else _transition_template(params, n)).copy()
    phi[0, 3], phi[0, 7] = dt * a_xp, c2 * a_xp
    phi[0, 4], phi[0, 5] = dt * c + c2 * (c * s0), dt * -s + c2 * (-s * s1)
    phi[1, 3], phi[1, 7] = dt * a_yp, c2 * a_yp
    phi[1, 4], phi[1, 5] = dt * s + c2 * (s * s0), dt * c + c2 * (c * s1)
    phi[2, 6] = dt + c2 * s2
    phi[3, 7] = dt + c2 * s3
    phi[4, 4] = 1.0 + dt * s0 + c2 * (s0 * s0)
    phi[5, 5] = 1.0 + dt * s1 + c2 * (s1 * s1)
    phi[6, 6] = 1.0 + dt * s2 + c2 * (s2 * s2)
    phi[7, 7] = 1.0 + dt * s3 + c2 * (s3 * s3)
    if n > NX:
        f0, f1, f2, f3 = fd  # F of (3): K/τ per axis
        phi[0, 8], phi[0, 9] = c2 * (c * f0), c2 * (-s * f1)
        phi[1, 8], phi[1, 9] = c2 * (s * f0), c2 * (c * f1)
        phi[2, 10] = c2 * f2
        phi[3, 11] = c2 * f3
        phi[4, 8] = dt * f0 + c2 * (s0 * f0)
        phi[5, 9] = dt * f1 + c2 * (s1 * f1)
        phi[6, 10] = dt * f2 + c2 * (s2 * f2)
        phi[7, 11] = dt * f3 + c2 * (s3 * f3)
        phi[0, 12] = phi[1, 13] = phi[2, 14] = dt
    return phi


def _measurement_jacobian(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The velocity rows' extra terms of H at the augmented state x (15,) (ENU/FLU): the measured
    heading-frame velocity is v + Rᵀ(ψ)·w, so (∂(Rᵀ(ψ)·w)/∂ψ (3,), Rᵀ(ψ) (3×3)) with w = x[12:15]
    ENU m/s; Rᵀ(ψ) takes an ENU vector into the heading frame (z unrotated)."""
    c, s = math.cos(float(x[3])), math.sin(float(x[3]))
    wx, wy = float(x[NX + NU]), float(x[NX + NU + 1])
    return np.array([-s * wx + c * wy, -c * wx - s * wy, 0.0]), _heading_rotation(c, s)


def _heading_rotation(c: float, s: float) -> NDArray[np.float64]:
    """Rᵀ(ψ) (3×3) from c = cos ψ, s = sin ψ: an ENU vector into the heading frame of yaw ψ
    (rad, CCW from east), z unrotated; :func:`_to_body` is this matrix applied to one vector."""
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(slots=True)
class _Estimate:
    x: NDArray[np.float64]
    p: NDArray[np.float64]
    t_s: float
    xa: int = 0  # the addresses of x and p (C-contiguous) for the compiled filter, which writes in place
    pa: int = 0

    def bind(self) -> None:
        """Take the addresses of x and p again (after they were replaced)."""
        self.xa, self.pa = self.x.ctypes.data, self.p.ctypes.data


class StateEstimator:
    """Extended Kalman filter on the model (3) with the commands sent as its input.

    ``update(z, t_s, commands)`` predicts the estimate from its time to ``t_s`` under the commands
    in effect, then corrects it with the measured state ``z`` (8,); it returns the filtered state.
    A sample older than the estimate is ignored (out of order); a non-finite one is ignored; a jump
    of the innovation beyond ``cfg.reset_innovation`` standard deviations re-initialises the
    filter at the measurement (an estimator reset on the vehicle, a reboot) so it never trails a
    teleported state.

    Written for numpy's per-call cost (a small matrix operation costs about what an 8-element
    one does, and at 100 Hz telemetry the filter was the largest part of the daemon's tick):
    Φ entry by entry (:func:`_transition`), and the updates in their closed forms for the
    optimal gain K = C S⁻¹ (C = P Hᵀ): x⁺ = x + C S⁻¹ ν, P⁺ = P − K Cᵀ symmetrised, which is the
    Joseph form's value in exact arithmetic.  ``tests/unit/test_estimation_fast.py`` pins it to
    the Joseph-form filter it replaced, with and without the disturbance states.

    With a C compiler the step runs compiled (``ekf.c``, :func:`compiled_filter`: Φ P Φᵀ, the
    prediction and both updates in place on the estimate's buffers, two C calls per sample);
    ``compiled=False``, or no compiler, runs the Python form below.
    ``tests/unit/test_estimation_c.py`` pins the two to each other (1e-12; the prediction bit for bit).
    """

    def __init__(self, params: ModelParams, cfg: CompensationConfig, *, compiled: bool = True) -> None:
        self.params = params
        self.cfg = cfg
        self._r = np.diag(np.square(np.asarray(cfg.measurement_sigma, float)))
        self._r_psi, self._r_r = float(self._r[3, 3]), float(self._r[7, 7])  # the heading rows' R
        q = np.square(np.asarray(cfg.process_sigma, float))  # spectral densities (per s)
        #: with cfg.disturbance the state is [x (8), d (4), w (3)]: the input disturbance and the drift
        self.augmented = bool(cfg.disturbance)
        if self.augmented:
            q = np.concatenate([q, np.square(np.asarray(cfg.disturbance_sigma, float)),
                                np.square(np.asarray(cfg.drift_sigma, float))])
        self._q = q
        self._q_diag = np.diag(q)
        self._n = len(q)
        self._rates = _rates(params)
        self._phi_template = _transition_template(params, self._n)
        self._est: _Estimate | None = None
        self.resets = 0
        self._gate2 = float(cfg.reset_innovation) ** 2 * NX
        self._gate2_heading = float(cfg.reset_innovation) ** 2 * len(_HEADING)
        #: the compiled filter step (``ekf.c``), or None: the Python form below (the same filter)
        self.lib: ctypes.CDLL | None = None
        self._wants_c = compiled
        #: with ``cfg.adaptive_noise``: the σ of R estimated from the innovations (else None, R as typed in)
        self.noise: MeasurementNoise | None = None
        if cfg.adaptive_noise:
            self.noise = MeasurementNoise(cfg.measurement_sigma, method=cfg.noise_method,
                                          window_s=cfg.noise_window_s,
                                          warmup_s=cfg.noise_warmup_s,
                                          bounds=(cfg.noise_min_factor, cfg.noise_max_factor))
        if compiled:
            self._adopt(compiled_filter())

    def _adopt(self, lib: ctypes.CDLL | None) -> None:
        """Run the compiled step from now on (``lib`` None: stay in Python); the estimate's
        buffers are the C's from here."""
        if lib is None:
            return
        self._c_bufs = ((ctypes.c_double * self._n)(*self._q.tolist()),
                        (ctypes.c_double * NX)(*np.diag(self._r).tolist()), *_rates_c(self.params))
        self._q_a, self._r_a, self._sd_a, self._fd_a = (ctypes.addressof(b) for b in self._c_bufs)
        self._z = np.zeros(NX)
        self._z_a = self._z.ctypes.data
        self._seg = _Segments()
        if self._est is not None:
            self._est.bind()
        self.lib = lib

    @property
    def initialised(self) -> bool:
        """Whether a first sample has been taken."""
        return self._est is not None

    @property
    def t_s(self) -> float:
        """Time of the estimate (s; NaN before the first sample)."""
        return math.nan if self._est is None else self._est.t_s

    @property
    def x(self) -> NDArray[np.float64]:
        """The current estimate (8,) (NaN before the first sample)."""
        return np.full(NX, np.nan) if self._est is None else self._est.x[:NX].copy()

    @property
    def input_disturbance(self) -> NDArray[np.float64]:
        """d (4,): the vehicle answers K·(u + d) (m/s, rad/s); zeros without ``cfg.disturbance``."""
        if self._est is None or not self.augmented:
            return np.zeros(NU)
        return self._est.x[NX:NX + NU].copy()

    @property
    def drift_m_s(self) -> NDArray[np.float64]:
        """w (3,): the velocity over ground beyond R(ψ)·v, the wind (ENU, m/s); zeros without
        ``cfg.disturbance``."""
        if self._est is None or not self.augmented:
            return np.zeros(3)
        return self._est.x[NX + NU:].copy()

    @property
    def covariance(self) -> NDArray[np.float64]:
        """The estimate's covariance (8×8; with ``cfg.disturbance`` 15×15, d and w after x)."""
        return np.full((self._n, self._n), np.nan) if self._est is None else self._est.p.copy()

    def reset(self, z: ArrayLike, t_s: float) -> None:
        """Start (again) at the measurement ``z`` with the measurement covariance; d and w keep
        their estimate (a position reset does not change the wind), zero at the first start, with
        the variance of one second of their random walk.  With w kept, the state's velocity is the
        measured one (over ground) minus Rᵀ(ψ)·w at the measured ψ: v, heading-frame FLU."""
        zz = np.asarray(z, float).reshape(NX).copy()
        if not self.augmented:
            self._est = _Estimate(zz, self._r.copy(), float(t_s))
        else:
            extra = self._est.x[NX:].copy() if self._est is not None else np.zeros(self._n - NX)
            zz[4:7] -= _to_body(extra[NU:], float(zz[3]))
            p = np.diag(np.concatenate([np.diag(self._r), self._q[NX:]]))
            self._est = _Estimate(np.concatenate([zz, extra]), p, float(t_s))
        self._est.bind()

    def _propagate(self, t_s: float, commands: CommandHistory) -> None:
        est = self._est
        assert est is not None
        dt = t_s - est.t_s
        if dt <= 0.0:
            return
        if self.lib is None and self._wants_c and _EKF and _EKF[0] is not None:
            self._adopt(_EKF[0])  # built meanwhile (the daemon's solver thread): the C from here
        lib = self.lib
        if lib is not None:  # P first: Φ is linearised at the state before the prediction
            lib.ekf_propagate(self._n, est.xa, est.pa, self._q_a, self._sd_a, self._fd_a, dt)
            k = self._seg.fill(est.t_s, t_s, commands)
            d, w = (est.xa + 8 * NX, est.xa + 8 * (NX + NU)) if self.augmented else (None, None)
            lib.ekf_predict(est.xa, k, self._seg.edges_a, self._seg.us_a, d, w, self._sd_a, self._fd_a,
                            MAX_STEP_S)
            est.t_s = t_s
            return
        xs = est.x.tolist()
        phi = _transition(xs, self.params, dt, self._n, self._rates, self._phi_template)
        sd, fd = self._rates
        if not self.augmented:
            est.x = np.array(_predict_floats(xs, est.t_s, t_s, commands, sd, fd, None, None))
        else:
            x8 = _predict_floats(xs[:NX], est.t_s, t_s, commands, sd, fd, xs[NX:NX + NU], xs[NX + NU:])
            est.x = np.array(x8 + xs[NX:])
        est.p = phi @ est.p @ phi.T + self._q_diag * dt
        est.t_s = t_s
        est.bind()

    def update(self, z: ArrayLike, t_s: float, commands: CommandHistory) -> NDArray[np.float64]:
        """Filtered state at ``t_s`` after the measurement ``z`` (8,) taken at ``t_s``; with
        ``cfg.adaptive_noise`` a sample the update did not reset on feeds :attr:`noise`, whose σ is
        R from then on."""
        zz = np.asarray(z, float).reshape(NX)
        if not (math.isfinite(t_s) and np.isfinite(zz).all()):
            return self.x
        if self._est is None:
            self.reset(zz, t_s)
            return self.x
        if t_s < self._est.t_s:
            return self.x
        self._propagate(t_s, commands)
        if self.noise is None:
            return self._update(zz, t_s)
        nu = pv = None
        pre = None
        if self.noise.method == "innovation":  # before the update writes x and P: z − h(x), diag H P Hᵀ
            pre = self._innovation(zz)
            nu, pv = pre[0], np.diagonal(pre[2]).copy()
        resets = self.resets
        out = self._update(zz, t_s, pre)
        if self.resets != resets:
            self.noise.restart()
        elif self.noise.add(zz, t_s, nu, pv):
            self._set_r(self.noise.sigma)
        return out

    def _set_r(self, sigma: NDArray[np.float64]) -> None:
        """R = diag(σ²) (8,) from the next update on, in both forms of the filter."""
        r = np.square(np.asarray(sigma, float).reshape(NX))
        self._r = np.diag(r)
        self._r_psi, self._r_r = float(r[3]), float(r[7])
        if self.lib is not None:
            buf = self._c_bufs[1]
            for i in range(NX):
                buf[i] = float(r[i])

    def _update(self, zz: NDArray[np.float64], t_s: float,
                pre: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None
                ) -> NDArray[np.float64]:
        """The update of the estimate (already predicted to ``t_s``) with ``zz`` (8,); ``pre`` is
        :meth:`_innovation` of ``zz`` at this estimate if the caller already formed it (the numpy form
        then does not form it again)."""
        est = self._est
        assert est is not None
        if self.lib is not None:
            self._z[:] = zz
            rc = self.lib.ekf_update(self._n, est.xa, est.pa, self._z_a, self._r_a, self._gate2)
            if rc == 0:
                return self.x
            if rc == 1:
                self.resets += 1
                self.reset(zz, t_s)
                return self.x
            # rc 2: S not positive definite or a non-finite result: the numpy form decides, from
            # ν, C and H P Hᵀ formed afresh (the C call may have touched the estimate)
            pre = None
        self._correct(zz, t_s, pre)
        return self.x

    def _innovation(self, zz: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                          NDArray[np.float64]]:
        """(ν (8,), C = P Hᵀ (n×8), H P Hᵀ (8×8)) of a full sample ``zz`` at the estimate: ν = z − h(x),
        ψ's wrapped; h and H as :meth:`_correct` states them."""
        est = self._est
        assert est is not None
        innov = zz - est.x[:NX]
        innov[3] = math.remainder(float(innov[3]), 2.0 * math.pi)
        if not self.augmented:
            return innov, est.p[:, :NX], est.p[:NX, :NX]  # H = [I 0]
        hpsi, rt = _measurement_jacobian(est.x)
        innov[4:7] -= rt @ est.x[NX + NU:]
        p = est.p
        c = p[:, :NX].copy()
        c[:, 4:7] += np.outer(p[:, 3], hpsi) + p[:, NX + NU:] @ rt.T
        hph = c[:NX, :].copy()  # H C
        hph[4:7, :] += np.outer(hpsi, c[3, :]) + rt @ c[NX + NU:, :]
        return innov, c, hph

    def _correct(self, zz: NDArray[np.float64], t_s: float,
                 pre: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None
                 ) -> None:
        """The full-state update of the estimate (already at ``t_s``) with ``zz`` (8,), in numpy.

        h(x) = x[:8] except the velocity rows with the disturbance states: the telemetry's
        velocity is over ground (PX4 and ArduPilot report their EKF's velocity), so its heading-
        frame FLU components measure v + Rᵀ(ψ)·w (w ENU, m/s): H = [I 0 0] plus, on those rows,
        Rᵀ(ψ) on the w columns and ∂(Rᵀ(ψ)·w)/∂ψ on the ψ column (:func:`_measurement_jacobian`);
        ``pre``: :meth:`_innovation` of ``zz`` at this estimate, if already formed."""
        est = self._est
        assert est is not None
        innov, c, hph = self._innovation(zz) if pre is None else pre
        s = hph + self._r
        s_inv = _inv(s)
        w_nu = s_inv @ innov
        d2 = float(innov @ w_nu)  # the innovation's squared Mahalanobis length
        if not math.isfinite(d2):  # never for P ⪰ 0 and R ≻ 0; np.linalg.inv raises if singular
            s_inv = np.linalg.inv(s)
            w_nu = s_inv @ innov
            d2 = float(innov @ w_nu)
        if d2 > self._gate2:
            self.resets += 1
            self.reset(zz, t_s)
            return
        # the optimal gain K = C S⁻¹ (C = P Hᵀ): K ν = C (S⁻¹ ν) and the Joseph form
        # (I − K H) P (I − K H)ᵀ + K R Kᵀ is P − K Cᵀ, symmetrised (two products, not four)
        est.x = est.x + c @ w_nu
        est.x[3] = math.remainder(float(est.x[3]), 2.0 * math.pi)
        p = est.p - (c @ s_inv) @ c.T
        est.p = 0.5 * (p + p.T)
        est.bind()

    def update_heading(self, psi_rad: float, r_rad_s: float, t_s: float,
                       commands: CommandHistory) -> NDArray[np.float64]:
        """Filtered state at ``t_s`` after a measurement of the heading alone: ψ (rad, ENU, CCW
        from east) and r (rad/s) taken at ``t_s`` (an ATTITUDE sample between two position
        samples).  The same filter with H the rows of ψ and r (their σ of
        ``cfg.measurement_sigma``), ψ's innovation wrapped; ignored before the first full sample,
        when older than the estimate or non-finite, and when its innovation is beyond
        ``cfg.reset_innovation`` standard deviations (the next full sample decides a reset)."""
        est = self._est
        if est is None or not (math.isfinite(psi_rad) and math.isfinite(r_rad_s) and math.isfinite(t_s)):
            return self.x
        if t_s < est.t_s:
            return self.x
        self._propagate(t_s, commands)
        if self.lib is not None:
            self.lib.ekf_update_heading(self._n, est.xa, est.pa, psi_rad, r_rad_s, self._r_psi, self._r_r,
                                        self._gate2_heading)
            return self.x
        p = est.p
        n0 = math.remainder(psi_rad - float(est.x[3]), 2.0 * math.pi)
        n1 = r_rad_s - float(est.x[7])
        a, b = p.item(3, 3) + self._r_psi, p.item(3, 7)  # S = H P Hᵀ + R (2×2), on floats
        c, d = p.item(7, 3), p.item(7, 7) + self._r_r
        det = a * d - b * c
        i00, i01, i10, i11 = d / det, -b / det, -c / det, a / det
        w0, w1 = i00 * n0 + i01 * n1, i10 * n0 + i11 * n1  # S⁻¹ ν
        if n0 * w0 + n1 * w1 > self._gate2_heading:
            return self.x
        pc = p[:, 3:8:4]                          # P Hᵀ (n×2): the ψ and r columns (a view)
        est.x = est.x + pc @ np.array([w0, w1])   # K ν = P Hᵀ S⁻¹ ν
        est.x[3] = math.remainder(float(est.x[3]), 2.0 * math.pi)
        k = pc @ np.array([[i00, i01], [i10, i11]])  # the gain (n×2)
        pn = p - k @ pc.T                         # the Joseph form's P for this gain, as update()
        est.p = 0.5 * (pn + pn.T)
        est.bind()
        return self.x

    def estimate_at(self, t_s: float, commands: CommandHistory) -> NDArray[np.float64]:
        """The estimate predicted to ``t_s`` (≥ its time) without changing the filter."""
        if self._est is None:
            return np.full(NX, np.nan)
        if not self.augmented:
            return predict(self._est.x, self._est.t_s, t_s, commands, self.params)
        return predict(self._est.x[:NX], self._est.t_s, t_s, commands, self.params,
                       input_disturbance=self.input_disturbance, drift_m_s=self.drift_m_s)


def _to_body(w_enu: NDArray[np.float64], psi: float) -> NDArray[np.float64]:
    """An ENU vector (3,) in the heading frame of yaw ``psi`` (rad): Rᵀ(ψ)·w, the product with
    :func:`_heading_rotation` written out (the same rows, without forming the matrix)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * w_enu[0] + s * w_enu[1], -s * w_enu[0] + c * w_enu[1], w_enu[2]])


class DelayCompensator:
    """What the guidance law sees at a tick: the filtered state, predicted to when the command acts.

    Feed every telemetry sample with :meth:`observe` (its measurement time on the caller's time
    base: the vehicle's timestamp mapped onto the local clock) and every command sent with
    :meth:`command_sent`; at a tick :meth:`state_for_tick` returns (x, lead_s): the state to hand to
    ``Guidance.step`` and how far ahead of ``now`` it is (add ``lead_s`` to the reference time, so
    state and reference refer to the same instant).  With ``cfg.filter`` off the latest raw sample
    is used; with ``cfg.predict`` off nothing is extrapolated (lead 0, the sample as it is).
    """

    def __init__(self, params: ModelParams, cfg: CompensationConfig) -> None:
        self.params = params
        self.cfg = cfg
        self.filter = StateEstimator(params, cfg)
        self.commands = CommandHistory()
        self._raw: tuple[NDArray[np.float64], float] | None = None

    def reset(self) -> None:
        """Forget the estimate and the commands (a new engage, fresh state after a stale hold)."""
        self.filter = StateEstimator(self.params, self.cfg)
        self.commands.clear()
        self._raw = None

    def observe(self, z: ArrayLike, t_meas_s: float) -> None:
        """One telemetry sample ``z`` (8,) taken at ``t_meas_s`` (s)."""
        zz = np.asarray(z, float).reshape(NX)
        if not (math.isfinite(t_meas_s) and np.isfinite(zz).all()):
            return
        if self._raw is None or t_meas_s >= self._raw[1]:
            self._raw = (zz.copy(), float(t_meas_s))
        if self.cfg.filter:
            self.filter.update(zz, t_meas_s, self.commands)

    def observe_heading(self, z: ArrayLike, t_meas_s: float) -> None:
        """A heading sample taken at ``t_meas_s`` (s) between two full samples: ``z`` (8,) is the
        state built from it and the latest position sample; only its ψ and r are new.  The filter
        fuses ψ and r (:meth:`StateEstimator.update_heading`); without the filter the raw state
        takes the new heading at the position sample's time (the prediction starts there)."""
        zz = np.asarray(z, float).reshape(NX)
        if not (math.isfinite(t_meas_s) and np.isfinite(zz).all()):
            return
        if self._raw is not None:
            self._raw = (zz.copy(), self._raw[1])
        if self.cfg.filter:
            self.filter.update_heading(float(zz[3]), float(zz[7]), t_meas_s, self.commands)

    def command_sent(self, u: ArrayLike, t_sent_s: float, link_latency_s: float = 0.0) -> None:
        """Command ``u`` (4,) left at ``t_sent_s``; it acts after the uplink latency and the
        actuation delay."""
        self.commands.add(t_sent_s + max(link_latency_s, 0.0) + self.cfg.actuation_delay_s, u)

    def link_latency(self, measured_s: float | None) -> float:
        """The one-way uplink latency to use (s): the configured one, else ``measured_s``, else 0."""
        if self.cfg.link_latency_s is not None:
            return self.cfg.link_latency_s
        return measured_s if measured_s is not None and math.isfinite(measured_s) else 0.0

    def position_estimate(self, t_s: float) -> NDArray[np.float64]:
        """The best position estimate (3,) (ENU, m) for the instant ``t_s`` (s): the filter's
        predicted to ``t_s`` (not before its own time) under the commands sent, or without the
        filter the latest sample as it is; NaN before the first sample."""
        if self.cfg.filter and self.filter.initialised:
            est = self.filter.estimate_at(max(t_s, self.filter.t_s), self.commands)
            return np.asarray(est[0:3], dtype=float)
        if self._raw is None:
            return np.full(3, np.nan)
        return self._raw[0][0:3].copy()

    def state_for_tick(self, now_s: float, *, solve_s: float = 0.0,
                       link_latency_s: float = 0.0) -> tuple[NDArray[np.float64], float]:
        """(x (8,), lead_s): the state for the guidance law and its time minus ``now_s`` (s).
        NaN state before the first sample."""
        if self._raw is None:
            return np.full(NX, np.nan), 0.0
        filt = self.filter
        if self.cfg.filter and filt.initialised:
            x, t_x = filt.x, filt.t_s
        else:
            x, t_x = self._raw[0].copy(), self._raw[1]
        if not self._corrects:
            if not self.cfg.predict:
                return x, 0.0
            t_eff = effect_time(t_x, solve_s=solve_s, link_latency_s=link_latency_s,
                                actuation_delay_s=self.cfg.actuation_delay_s, now_s=max(now_s, t_x))
            return predict(x, t_x, t_eff, self.commands, self.params), t_eff - now_s
        lead = 0.0
        if self.cfg.predict:
            t_eff = effect_time(t_x, solve_s=solve_s, link_latency_s=link_latency_s,
                                actuation_delay_s=self.cfg.actuation_delay_s, now_s=max(now_s, t_x))
            x = predict(x, t_x, t_eff, self.commands, self.params,
                        input_disturbance=filt.input_disturbance, drift_m_s=filt.drift_m_s)
            lead = t_eff - now_s
        x[4:7] += _to_body(filt.drift_m_s, float(x[3]))  # the velocity over ground, heading frame
        return x, lead

    @property
    def _corrects(self) -> bool:
        """Whether the disturbance estimate is in force (filter with ``disturbance``, started)."""
        return bool(self.cfg.filter and self.filter.augmented and self.filter.initialised)

    def command_to_send(self, u: ArrayLike, u_max: float) -> NDArray[np.float64]:
        """The command (4,) FLU to send for the guidance law's ``u`` (4,): with the disturbance
        estimate in force ``u − d − [K⁻¹·Rᵀ(ψ)·w, 0]`` clipped to ±``u_max``, so that the vehicle
        answers the model's K·u over ground (:meth:`state_for_tick` hands the guidance law the
        velocity over ground, v + Rᵀw); else ``u`` unchanged."""
        uu = np.asarray(u, float).reshape(NU).copy()
        if not self._corrects:
            return uu
        filt = self.filter
        out = uu - filt.input_disturbance
        out[0:3] -= _to_body(filt.drift_m_s, float(filt.x[3])) / np.asarray(self.params.gain[0:3], float)
        return np.clip(out, -u_max, u_max)
