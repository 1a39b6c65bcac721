"""Identification of the per-axis first-order model (3) plus a pure input delay. Pure numpy.

Model of one axis (x, y, z: heading-frame FLU velocity in m/s; yaw: rate in rad/s)::

    u̇(t) = (K · c(t − d) − u(t)) / τ

with c the commanded value (zero-order held between commands), K the gain (–), τ the time
constant (s) and d the pure input delay (s).

Method: output error with variable projection.  For a trial (τ, d) the response to the logged
commands is simulated exactly for a piecewise-constant input (the command averaged over each step
of a fine grid of ``grid_s``, which makes the cost continuous in d); the response is linear in K
and in the initial velocity of each command segment, so those come from one linear least-squares
solve.  τ is found by golden-section search in log τ for each d, d by a coarse grid then a
golden-section refinement.  Output error (not ARX equation error) because the telemetry noise is
on the measured output: an equation-error fit of noisy data biases τ low; here the noise only
enters the residual.  Confidence intervals are the linearised 95 % intervals
1.96·√diag(s²(JᵀJ)⁻¹), inflated by (1 + ρ)/(1 − ρ) for the lag-1 autocorrelation ρ of the residual
(an AR(1) correction for coloured residuals).

Whether the first-order model fits: the residual RMS is compared with the measurement's own
noise floor σ_n (from the second differences of the measurements, var(Δ²y) = 6σ_n² for white
noise on a smooth response); the structured error √(RMS² − σ_n²) above ``FitOptions.max_model_error``
of the response's standard deviation means the vehicle is not a first-order lag plus delay (e.g.
ArduCopter GUIDED, whose velocity commands are acceleration- and jerk-limited and whose position
controller flies their integral).  The fit then also reports what it fitted instead: a first-order
model with an acceleration limit, u̇ = sat((K·c(t − d) − u)/τ, ±a_max), by output error (a small
Nelder-Mead over log K, log τ, d, log a_max; each segment starting at its first measurement).

Times are seconds on one clock (the logger's); nothing here reads a clock or a file.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.errors import MavguideError

__all__ = [
    "AXES",
    "AccelLimitedFit",
    "AxisData",
    "AxisFit",
    "ExcitationError",
    "FitOptions",
    "MixedVehiclesError",
    "NoCommandsError",
    "SysidError",
    "fit_axis",
    "noise_floor",
    "segments",
    "simulate",
    "simulate_accel_limited",
]

#: axis names, in the order of the model's K, τ tuples
AXES = ("x", "y", "z", "yaw")

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class SysidError(MavguideError, ValueError):
    """Identification impossible from the given data; the message says why."""


class NoCommandsError(SysidError):
    """The log holds no velocity commands (or none for the requested axes/window)."""


class ExcitationError(SysidError):
    """The commands do not move the axis enough to identify K, τ and d."""


class MixedVehiclesError(SysidError):
    """The log holds telemetry or commands of more than one vehicle."""


@dataclass(frozen=True, slots=True)
class FitOptions:
    """Numerical choices of the fit.

    ``grid_s``: simulation step (s); ``max_delay_s``: largest delay searched (s);
    ``tau_bounds_s``: (min, max) τ searched (s); ``segment_gap_s``: a gap between commands longer
    than this starts a new segment with its own initial velocity (s); ``min_excitation``:
    smallest acceptable standard deviation of the command (m/s or rad/s); ``max_rel_ci``: a fit
    whose K or τ 95 % half-width exceeds this fraction of the value is flagged "poorly determined";
    ``max_model_error``: largest structured error (residual above the noise floor) as a fraction
    of the response's standard deviation for which the first-order model is said to fit.
    """

    grid_s: float = 0.005
    max_delay_s: float = 0.4
    tau_bounds_s: tuple[float, float] = (0.02, 5.0)
    segment_gap_s: float = 0.5
    min_excitation: float = 0.05
    max_rel_ci: float = 0.2
    max_model_error: float = 0.1


@dataclass(frozen=True, slots=True)
class AxisData:
    """One axis's logged commands and measured response, on one clock.

    ``t_cmd_s`` (n,) increasing times at which each command was sent (s); ``cmd`` (n,) its value
    (m/s heading-frame FLU, or rad/s CCW for yaw); ``t_meas_s`` (m,) increasing times of the
    measurements (s); ``meas`` (m,) the measured velocity (same units and frame).
    """

    axis: str
    t_cmd_s: NDArray[np.float64]
    cmd: NDArray[np.float64]
    t_meas_s: NDArray[np.float64]
    meas: NDArray[np.float64]

    @staticmethod
    def build(axis: str, t_cmd_s: ArrayLike, cmd: ArrayLike, t_meas_s: ArrayLike,
              meas: ArrayLike) -> AxisData:
        """Sorted, finite-only copy of the arrays; raises :class:`NoCommandsError` if no command."""
        tc, c = np.asarray(t_cmd_s, float).ravel(), np.asarray(cmd, float).ravel()
        tm, m = np.asarray(t_meas_s, float).ravel(), np.asarray(meas, float).ravel()
        if tc.shape != c.shape or tm.shape != m.shape:
            raise SysidError(f"axis {axis}: times and values differ in length")
        ok_c = np.isfinite(tc) & np.isfinite(c)
        ok_m = np.isfinite(tm) & np.isfinite(m)
        tc, c, tm, m = tc[ok_c], c[ok_c], tm[ok_m], m[ok_m]
        if tc.size == 0:
            raise NoCommandsError(f"axis {axis}: no commands")
        oc, om = np.argsort(tc, kind="stable"), np.argsort(tm, kind="stable")
        return AxisData(axis, tc[oc], c[oc], tm[om], m[om])


@dataclass(frozen=True, slots=True)
class AccelLimitedFit:
    """What was fitted instead of the first-order model: u̇ = sat((K·c(t − d) − u)/τ, ±a_max).

    ``accel_max`` in m/s² (rad/s² for yaw); ``r2``, ``residual_rms`` as in :class:`AxisFit`;
    ``model_error_rms`` the residual above the noise floor; ``fits`` whether that is within
    ``FitOptions.max_model_error`` of the response.
    """

    gain: float
    tau_s: float
    delay_s: float
    accel_max: float
    r2: float
    residual_rms: float
    model_error_rms: float
    fits: bool

    def as_dict(self) -> dict[str, object]:
        """The scalar results (for JSON reports)."""
        return {"model": "first order + acceleration limit", "gain": self.gain, "tau_s": self.tau_s,
                "delay_s": self.delay_s, "accel_max": self.accel_max, "r2": self.r2,
                "residual_rms": self.residual_rms, "model_error_rms": self.model_error_rms, "fits": self.fits}


@dataclass(frozen=True, slots=True)
class AxisFit:
    """Result for one axis.

    ``gain``, ``tau_s``, ``delay_s`` with 95 % half-widths ``*_ci``; ``r2`` the coefficient of
    determination of the simulated vs measured response, ``residual_rms`` its RMS (m/s or
    rad/s), ``samples`` the measurements used, ``excitation`` the command's standard deviation;
    ``t_s``, ``measured``, ``predicted`` the samples used (for plots), ``t_cmd_s``/``cmd`` the
    commands; ``warnings`` human-readable doubts about the fit.  ``noise_rms`` the measurement's
    noise floor, ``model_error_rms`` the residual above it, ``residual_rho`` the residual's lag-1
    autocorrelation, ``first_order_fits`` whether the model error is within
    ``FitOptions.max_model_error`` of the response's standard deviation; ``alternative`` what was
    fitted instead when it is not (None when it fits).
    """

    axis: str
    gain: float
    tau_s: float
    delay_s: float
    gain_ci: float
    tau_ci_s: float
    delay_ci_s: float
    r2: float
    residual_rms: float
    samples: int
    excitation: float
    t_s: NDArray[np.float64] = field(repr=False)
    measured: NDArray[np.float64] = field(repr=False)
    predicted: NDArray[np.float64] = field(repr=False)
    t_cmd_s: NDArray[np.float64] = field(repr=False)
    cmd: NDArray[np.float64] = field(repr=False)
    warnings: tuple[str, ...] = ()
    noise_rms: float = math.nan
    model_error_rms: float = math.nan
    residual_rho: float = math.nan
    first_order_fits: bool = True
    alternative: AccelLimitedFit | None = None

    @property
    def ok(self) -> bool:
        """No doubts about the fit."""
        return not self.warnings

    def as_dict(self) -> dict[str, object]:
        """The scalar results (for JSON reports)."""
        return {
            "axis": self.axis, "gain": self.gain, "gain_ci95": self.gain_ci, "tau_s": self.tau_s,
            "tau_ci95_s": self.tau_ci_s, "delay_s": self.delay_s, "delay_ci95_s": self.delay_ci_s,
            "r2": self.r2, "residual_rms": self.residual_rms, "samples": self.samples,
            "excitation_std": self.excitation, "warnings": list(self.warnings),
            "noise_rms": self.noise_rms, "model_error_rms": self.model_error_rms,
            "residual_rho": self.residual_rho, "first_order_fits": self.first_order_fits,
            "alternative": None if self.alternative is None else self.alternative.as_dict(),
        }


# --------------------------------------------------------------------------- simulation


def segments(t_cmd_s: NDArray[np.float64], gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of commands whose consecutive gaps are ≤ ``gap_s``."""
    if t_cmd_s.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(t_cmd_s) > gap_s) + 1
    starts = [0, *breaks.tolist()]
    ends = [*breaks.tolist(), int(t_cmd_s.size)]
    return list(zip(starts, ends, strict=True))


def _lag_filter(c: NDArray[np.float64], a: float) -> NDArray[np.float64]:
    """y[0] = 0, y[k+1] = a·y[k] + (1 − a)·c[k]; returns y (len(c) + 1,).

    Vectorised in chunks: within a chunk y is a scaled cumulative sum of a^(−i)·c[i]; the chunk
    length keeps a^(−L) ≤ 1e6 so the sum keeps ~10 significant digits.
    """
    n = c.size
    y = np.empty(n + 1)
    y[0] = 0.0
    if n == 0:
        return y
    la = -math.log(a)
    chunk = n if la <= 0.0 else max(1, min(n, int(13.8 / la)))
    j = np.arange(chunk, dtype=float)
    pw_neg = np.exp(la * j)        # a^(−j)
    pw_pos = np.exp(-la * (j + 1))  # a^(j+1)
    y0 = 0.0
    for s in range(0, n, chunk):
        cc = c[s:s + chunk]
        m = cc.size
        acc = np.cumsum(pw_neg[:m] * cc)
        # y[s+1+j] = a^(j+1)·y0 + (1 − a)·a^j·Σ_{i≤j} a^(−i)·c[s+i]
        out = pw_pos[:m] * y0 + (1.0 - a) * (pw_pos[:m] / a) * acc
        y[s + 1:s + 1 + m] = out
        y0 = float(out[-1])
    return y


@dataclass(slots=True)
class _Segment:
    t0: float
    grid: NDArray[np.float64]          # (M+1,) grid times from t0
    knots_t: NDArray[np.float64]       # command change times
    knots_int: NDArray[np.float64]     # ∫ c dt at the knots (piecewise linear between)
    c_last: float
    t_meas: NDArray[np.float64]
    meas: NDArray[np.float64]


def _prepare(data: AxisData, opts: FitOptions) -> list[_Segment]:
    segs: list[_Segment] = []
    for i0, i1 in segments(data.t_cmd_s, opts.segment_gap_s):
        tc, c = data.t_cmd_s[i0:i1], data.cmd[i0:i1]
        t0 = float(tc[0]) + opts.max_delay_s  # the input c(t − d) is known from here on, any d
        t1 = float(tc[-1])
        if t1 - t0 < 10.0 * opts.grid_s:
            continue
        sel = (data.t_meas_s >= t0) & (data.t_meas_s <= t1)
        if int(sel.sum()) < 5:
            continue
        integ = np.concatenate([[0.0], np.cumsum(c[:-1] * np.diff(tc))])
        m = math.ceil((t1 - t0) / opts.grid_s)
        segs.append(_Segment(t0, t0 + opts.grid_s * np.arange(m + 1, dtype=float), tc, integ, float(c[-1]),
                             data.t_meas_s[sel], data.meas[sel]))
    return segs


def _cmd_integral(seg: _Segment, t: NDArray[np.float64]) -> NDArray[np.float64]:
    """∫_{t_first}^{t} c dt of the zero-order-held command (exact, piecewise linear)."""
    out = np.interp(t, seg.knots_t, seg.knots_int)
    beyond = t > seg.knots_t[-1]
    if np.any(beyond):
        out[beyond] = seg.knots_int[-1] + seg.c_last * (t[beyond] - seg.knots_t[-1])
    return out


def _responses(seg: _Segment, tau_s: float, delay_s: float, h: float
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(unit-gain forced response, free response from u0 = 1) at the segment's measurement times."""
    ci = _cmd_integral(seg, seg.grid - delay_s)
    c_eff = np.diff(ci) / h  # command averaged over each grid step
    a = math.exp(-h / tau_s)
    forced = _lag_filter(c_eff, a)
    forced_m = np.interp(seg.t_meas, seg.grid, forced)
    free_m = np.exp(-(seg.t_meas - seg.t0) / tau_s)
    return forced_m, free_m


def _design(segs: Sequence[_Segment], tau_s: float, delay_s: float, h: float) -> NDArray[np.float64]:
    """Columns [forced response (for K), free response of segment 1..S (for u0_i)]."""
    n = sum(s.t_meas.size for s in segs)
    a = np.zeros((n, 1 + len(segs)))
    r = 0
    for j, s in enumerate(segs):
        f, g = _responses(s, tau_s, delay_s, h)
        a[r:r + f.size, 0] = f
        a[r:r + f.size, 1 + j] = g
        r += f.size
    return a


def _projected(segs: Sequence[_Segment], y: NDArray[np.float64], tau_s: float, delay_s: float,
               h: float) -> tuple[float, NDArray[np.float64]]:
    a = _design(segs, tau_s, delay_s, h)
    theta, *_ = np.linalg.lstsq(a, y, rcond=None)
    r = y - a @ theta
    return float(r @ r), np.asarray(theta, dtype=float)


def _golden(fn: Callable[[float], float], lo: float, hi: float, iters: int) -> tuple[float, float]:
    """Minimise the unimodal scalar function ``fn`` on [lo, hi]; returns (argmin, min)."""
    a, b = lo, hi
    c = b - _GOLDEN * (b - a)
    d = a + _GOLDEN * (b - a)
    fc, fd = fn(c), fn(d)
    for _ in range(iters):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - _GOLDEN * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + _GOLDEN * (b - a)
            fd = fn(d)
    return (c, fc) if fc < fd else (d, fd)


def simulate(t_cmd_s: ArrayLike, cmd: ArrayLike, t_s: ArrayLike, *, gain: float, tau_s: float,
             delay_s: float, u0: float = 0.0, grid_s: float = 0.001) -> NDArray[np.float64]:
    """Response of the model to zero-order-held commands, at times ``t_s`` (≥ first command).

    The velocity is ``u0`` at the first command time; before the first command reaches the
    vehicle (t < t_cmd[0] + d) the input is zero.  For tests and plots.
    """
    tc, c = np.asarray(t_cmd_s, float), np.asarray(cmd, float)
    tt = np.asarray(t_s, float)
    t0 = float(tc[0])
    grid = t0 + grid_s * np.arange(math.ceil((float(tt.max()) - t0) / grid_s) + 2, dtype=float)
    integ = np.concatenate([[0.0], np.cumsum(c[:-1] * np.diff(tc))])
    seg = _Segment(t0, grid, tc, integ, float(c[-1]), tt, np.zeros_like(tt))
    ci = _cmd_integral(seg, grid - delay_s)
    ci[grid - delay_s < t0] = 0.0
    forced = _lag_filter(np.diff(ci) / grid_s, math.exp(-grid_s / tau_s))
    return gain * np.interp(tt, grid, forced) + u0 * np.exp(-(tt - t0) / tau_s)


def _accel_limited(c: NDArray[np.float64], u0: float, gain: float, tau_s: float, accel_max: float,
                   h: float) -> NDArray[np.float64]:
    """u[0] = u0, u[k+1] = u[k] + h·sat((K·c[k] − u[k])/τ, ±a_max) (explicit Euler on the grid h,
    a step of at most h/τ < 1 of the way: ``tau_s`` ≥ h); returns u (len(c) + 1,)."""
    u = np.empty(c.size + 1)
    u[0] = v = u0
    k1, lim = h / tau_s, accel_max * h
    for i, ci in enumerate((gain * c).tolist()):
        dv = (ci - v) * k1
        v += lim if dv > lim else (-lim if dv < -lim else dv)
        u[i + 1] = v
    return u


def simulate_accel_limited(t_cmd_s: ArrayLike, cmd: ArrayLike, t_s: ArrayLike, *, gain: float, tau_s: float,
                           delay_s: float, accel_max: float, u0: float = 0.0,
                           grid_s: float = 0.001) -> NDArray[np.float64]:
    """Response of u̇ = sat((K·c(t − d) − u)/τ, ±a_max) to zero-order-held commands, at ``t_s``
    (≥ the first command), the velocity ``u0`` at the first command; for tests and plots."""
    tc, c = np.asarray(t_cmd_s, float), np.asarray(cmd, float)
    tt = np.asarray(t_s, float)
    t0 = float(tc[0])
    grid = t0 + grid_s * np.arange(math.ceil((float(tt.max()) - t0) / grid_s) + 2, dtype=float)
    integ = np.concatenate([[0.0], np.cumsum(c[:-1] * np.diff(tc))])
    seg = _Segment(t0, grid, tc, integ, float(c[-1]), tt, np.zeros_like(tt))
    ci = _cmd_integral(seg, grid - delay_s)
    ci[grid - delay_s < t0] = 0.0
    u = _accel_limited(np.diff(ci) / grid_s, u0, gain, max(tau_s, grid_s), accel_max, grid_s)
    return np.interp(tt, grid, u)


def noise_floor(measurements: Sequence[NDArray[np.float64]]) -> float:
    """σ of white measurement noise on a smooth response: √(var(Δ²y)/6) over the second
    differences within each series (NaN with fewer than 10 of them)."""
    d2 = [np.diff(m, 2) for m in measurements if m.size > 3]
    if sum(d.size for d in d2) < 10:
        return math.nan
    return math.sqrt(float(np.var(np.concatenate(d2))) / 6.0)


def _nelder_mead(fn: Callable[[NDArray[np.float64]], float], x0: Sequence[float], steps: Sequence[float],
                 iters: int) -> tuple[NDArray[np.float64], float]:
    """Minimise ``fn`` from ``x0`` with initial simplex steps ``steps`` (reflect, expand, contract,
    shrink); returns (argmin, min) after ``iters`` iterations."""
    n = len(x0)
    pts = [np.asarray(x0, float)] + [np.asarray(x0, float) + np.eye(n)[i] * steps[i] for i in range(n)]
    vals = [fn(p) for p in pts]
    for _ in range(iters):
        order = np.argsort(vals)
        pts, vals = [pts[i] for i in order], [vals[i] for i in order]
        centre = np.mean(pts[:-1], axis=0)
        xr = centre + (centre - pts[-1])
        fr = fn(xr)
        if fr < vals[0]:
            xe = centre + 2.0 * (centre - pts[-1])
            fe = fn(xe)
            pts[-1], vals[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < vals[-2]:
            pts[-1], vals[-1] = xr, fr
        else:
            xc = centre + 0.5 * (pts[-1] - centre)
            fc = fn(xc)
            if fc < vals[-1]:
                pts[-1], vals[-1] = xc, fc
            else:
                pts = [pts[0]] + [pts[0] + 0.5 * (p - pts[0]) for p in pts[1:]]
                vals = [vals[0]] + [fn(p) for p in pts[1:]]
    i = int(np.argmin(vals))
    return pts[i], vals[i]


def _fit_accel_limited(segs: Sequence[_Segment], y: NDArray[np.float64], first: tuple[float, float, float],
                       first_pred: NDArray[np.float64], noise: float, opts: FitOptions) -> AccelLimitedFit:
    """Output-error fit of the acceleration-limited first-order model, from the first-order fit
    (K, τ, d) and its prediction ``first_pred`` at the measurements."""
    h = opts.grid_s
    d_max = opts.max_delay_s

    def predict(p: NDArray[np.float64]) -> NDArray[np.float64]:
        gain, tau = math.exp(p[0]), max(math.exp(p[1]), h)
        delay, amax = min(max(float(p[2]), 0.0), d_max), math.exp(p[3])
        out = []
        for sg in segs:
            c = np.diff(_cmd_integral(sg, sg.grid - delay)) / h
            u = _accel_limited(c, float(sg.meas[0]), gain, tau, amax, h)
            out.append(np.interp(sg.t_meas, sg.grid, u))
        return np.concatenate(out)

    def cost(p: NDArray[np.float64]) -> float:
        r = y - predict(p)
        return float(r @ r)

    gain, tau, delay = first
    # start from the first-order fit, the limit at 70 % of the largest acceleration it predicts
    t_all = np.concatenate([sg.t_meas for sg in segs])
    dt_all = np.diff(t_all)
    ok = dt_all > 1e-6
    acc = np.abs(np.diff(first_pred)[ok] / dt_all[ok])
    amax0 = max(0.7 * float(acc.max()) if acc.size else 1.0, 0.05)
    x0 = [math.log(max(gain, 1e-3)), math.log(tau), delay, math.log(amax0)]
    p, c = _nelder_mead(cost, x0, [0.1, 0.2, 0.03, 0.5], iters=120)
    n = y.size
    rms = math.sqrt(c / n)
    tss = float(np.sum((y - y.mean()) ** 2))
    model_err = math.sqrt(max(rms * rms - noise * noise, 0.0)) if math.isfinite(noise) else rms
    return AccelLimitedFit(
        gain=math.exp(float(p[0])), tau_s=max(math.exp(float(p[1])), h),
        delay_s=min(max(float(p[2]), 0.0), d_max), accel_max=math.exp(float(p[3])),
        r2=1.0 - c / tss if tss > 0.0 else math.nan, residual_rms=rms, model_error_rms=model_err,
        fits=model_err <= opts.max_model_error * float(np.std(y)))


# --------------------------------------------------------------------------- the fit


def fit_axis(data: AxisData, opts: FitOptions | None = None) -> AxisFit:
    """Fit K, τ and d of one axis by output error (see the module docstring).

    Raises :class:`NoCommandsError` when no command segment is long enough to fit, and
    :class:`ExcitationError` when the command's standard deviation is below
    ``opts.min_excitation``.
    """
    o = opts or FitOptions()
    h = o.grid_s
    segs = _prepare(data, o)
    if not segs:
        raise NoCommandsError(
            f"axis {data.axis}: no stretch of continuous commands (gaps ≤ {o.segment_gap_s:g} s) longer than "
            f"{o.max_delay_s + 10 * h:.2f} s with measurements")
    # time-weighted standard deviation of the command over the fitted windows
    cw = np.concatenate([np.diff(_cmd_integral(s, s.grid)) / h for s in segs])
    excitation = float(np.std(cw))
    if not excitation >= o.min_excitation:
        raise ExcitationError(
            f"axis {data.axis}: too little excitation: command standard deviation {excitation:.3g} "
            f"< {o.min_excitation:g} (steps or a chirp of a few tenths of m/s or rad/s are needed)")
    y = np.concatenate([s.meas for s in segs])
    lt_lo, lt_hi = math.log(o.tau_bounds_s[0]), math.log(o.tau_bounds_s[1])

    def best_tau(d: float) -> tuple[float, float]:
        lt, cost = _golden(lambda lt: _projected(segs, y, math.exp(lt), d, h)[0], lt_lo, lt_hi, 28)
        return math.exp(lt), cost

    coarse = np.arange(0.0, o.max_delay_s + 1e-12, 0.02)
    costs = [best_tau(float(d))[1] for d in coarse]
    k = int(np.argmin(costs))
    d_lo, d_hi = float(coarse[max(k - 1, 0)]), float(coarse[min(k + 1, coarse.size - 1)])
    d_best, _ = _golden(lambda d: best_tau(d)[1], d_lo, d_hi, 16)
    tau, cost = best_tau(d_best)
    _, theta = _projected(segs, y, tau, d_best, h)
    gain = float(theta[0])

    # linearised covariance over all parameters (K, τ, d, u0_1..S)
    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        a = _design(segs, float(p[1]), float(p[2]), h)
        return y - a @ np.concatenate([[p[0]], p[3:]])

    p0 = np.concatenate([[gain, tau, d_best], theta[1:]])
    r0 = residual(p0)
    steps = np.maximum(np.abs(p0) * 1e-4, 1e-5)
    jac = np.empty((y.size, p0.size))
    for i in range(p0.size):
        dp = np.zeros_like(p0)
        dp[i] = steps[i]
        if i == 2 and p0[2] - steps[2] < 0.0:
            jac[:, i] = (residual(p0 + dp) - r0) / steps[i]
        else:
            jac[:, i] = (residual(p0 + dp) - residual(p0 - dp)) / (2.0 * steps[i])
    n, npar = y.size, p0.size
    s2 = float(r0 @ r0) / max(n - npar, 1)
    rho = 0.0
    rr = [r0[s:e] for s, e in _spans(segs)]
    num = sum(float(q[1:] @ q[:-1]) for q in rr if q.size > 1)
    den = sum(float(q @ q) for q in rr)
    if den > 0.0:
        rho = min(max(num / den, 0.0), 0.95)
    inflate = (1.0 + rho) / (1.0 - rho)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2 * inflate
        half = 1.96 * np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        half = np.full(npar, math.inf)
    tss = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - cost / tss if tss > 0.0 else math.nan
    warnings: list[str] = []
    if not half[0] <= o.max_rel_ci * abs(gain):
        warnings.append(f"K poorly determined (95 % CI ±{half[0]:.3g} on {gain:.3g}): excite the axis more")
    if not half[1] <= o.max_rel_ci * tau:
        warnings.append(f"τ poorly determined (95 % CI ±{half[1]:.3g} s on {tau:.3g} s): "
                        "excite the axis more")
    if not gain > 0.0:
        warnings.append(f"gain {gain:.3g} ≤ 0: wrong sign or frame of the logged command or response")
    for name, val, lo_b, hi_b in (("τ", tau, *o.tau_bounds_s), ("delay", d_best, 0.0, o.max_delay_s)):
        if val <= lo_b * 1.02 + 1e-9 or val >= hi_b * 0.98:
            warnings.append(f"{name} = {val:.3g} s at the edge of the searched range [{lo_b:g}, {hi_b:g}] s")
    # does the first-order model fit?  The residual against the measurement's own noise floor
    rms = math.sqrt(cost / n)
    noise = noise_floor([s.meas for s in segs])
    model_err = math.sqrt(max(rms * rms - noise * noise, 0.0)) if math.isfinite(noise) else rms
    spread = float(np.std(y))
    fits = model_err <= o.max_model_error * spread
    alt = None
    if not fits:
        alt = _fit_accel_limited(segs, y, (gain, tau, d_best), y - r0, noise, o)
        unit = "rad/s" if data.axis == "yaw" else "m/s"
        msg = (f"the first-order model does not fit: R² {r2:.3f}, residual RMS {rms:.3g} {unit} against a "
               f"noise floor of {noise:.3g} {unit} (structured error {model_err:.3g} {unit} = "
               f"{100.0 * model_err / spread:.0f} % of the response, residual lag-1 autocorrelation "
               f"{rho:.2f}); fitted instead: first order with an acceleration limit, K {alt.gain:.3g}, "
               f"τ {alt.tau_s:.3g} s, delay {alt.delay_s:.3g} s, a_max {alt.accel_max:.3g} {unit}/s, "
               f"R² {alt.r2:.3f}, residual RMS {alt.residual_rms:.3g} {unit}: ")
        if alt.fits:
            params = {"z": "WPNAV_ACCEL_Z, PSC_JERK_Z", "yaw": "ATC_ACCEL_Y_MAX"}.get(
                data.axis, "WPNAV_ACCEL, PSC_JERK_XY")
            msg += (f"that fits: the vehicle limits its acceleration (ArduCopter: {params}); keep the "
                    "commands' changes within it (controller.r_rate_diag, controller.u_max)")
        else:
            msg += ("that does not fit either: the response has structure neither model has (ArduCopter "
                    "GUIDED shapes velocity commands and its position controller flies their integral); "
                    "the first-order K, τ, delay written are the best first-order approximation")
        warnings.append(msg)
    return AxisFit(
        axis=data.axis, gain=gain, tau_s=tau, delay_s=d_best, gain_ci=float(half[0]), tau_ci_s=float(half[1]),
        delay_ci_s=float(half[2]), r2=r2, residual_rms=rms, samples=n, excitation=excitation,
        t_s=np.concatenate([s.t_meas for s in segs]), measured=y, predicted=y - r0,
        t_cmd_s=data.t_cmd_s, cmd=data.cmd, warnings=tuple(warnings), noise_rms=noise,
        model_error_rms=model_err, residual_rho=rho, first_order_fits=fits, alternative=alt,
    )


def _spans(segs: Sequence[_Segment]) -> list[tuple[int, int]]:
    out, r = [], 0
    for s in segs:
        out.append((r, r + s.t_meas.size))
        r += s.t_meas.size
    return out
