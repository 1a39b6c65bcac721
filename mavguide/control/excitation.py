"""The identification flight's controller: steps and a chirp per axis inside a box. Pure.

It has the interface of :class:`mavguide.control.guidance.Guidance` (``step``, ``fallback``,
``reference``), so the daemon flies it with every failsafe of its own (stale state, pilot
takeover, Ctrl-C) in force.  Schedule, per axis of ``[identify] axes`` in order (t from engage):

- a doublet: +A for ``step_s``, −A for ``step_s``, 0 for ``step_s`` (net displacement ≈ 0);
- a linear chirp A·sin(2π(f0·τ + (f1 − f0)·τ²/(2T))) for T = ``chirp_s``;
- ``settle_s`` of position hold back to the engage point;

then position hold until the flight ends.  Before the schedule the vehicle moves to the box
centre (the engage point raised by ``climb_m``) and the schedule starts once it is within
``start_tolerance_m``.  The axes not being excited hold the centre with the P gain
``hold_gain`` (ENU error rotated into the heading frame); the yaw rate is zero unless yaw is
excited.  Leaving the box |p − centre|∞ > ``box_m`` latches an abort: zero velocity (hold) from
then on and :attr:`Excitation.aborted` says why.  The end of the flight is in every step's
``Diagnostics.finished``: :data:`COMPLETE` once the schedule and ``FINAL_HOLD_S`` of hold are
over, the abort reason ``FINAL_HOLD_S`` after an abort; the daemon's loop exits on it.

The state (box centre, start time, abort) is the instance's own: the daemon gives its worker and
its loop thread one instance each (no object is shared between the threads).  Both latch from the
states they are given; the loop thread's only sees the ticks it flies (late solves), so until it
has seen the vehicle at the centre itself it flies the hold toward the centre, which is safe and,
being a command actually sent, still identification data.  Frame ENU/FLU as the paper's model;
commands are clipped to ``controller.u_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Config, IdentifyConfig
from mavguide.control.guidance import Diagnostics, StepResult
from mavguide.control.model import NU, NX
from mavguide.control.nmpc import Plan
from mavguide.control.reference import Reference
from mavguide.control.runtime import RuntimeParams

__all__ = ["COMPLETE", "Excitation", "HoldReference", "axis_signal", "nominal_excursion", "schedule_length_s"]

#: ``Diagnostics.finished`` of the step that ends a complete excitation (the loop's exit reason).
COMPLETE = "excitation complete"

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2, "yaw": 3}


def axis_period_s(c: IdentifyConfig) -> float:
    """Time one axis takes: doublet, chirp and settle (s)."""
    return 3.0 * c.step_s + c.chirp_s + c.settle_s


def schedule_length_s(c: IdentifyConfig) -> float:
    """Length of the whole excitation (s) from engage."""
    return len(c.axes) * axis_period_s(c)


def axis_signal(c: IdentifyConfig, amplitude: float, tau_s: float) -> float | None:
    """The excitation of one axis at ``tau_s`` s into its period; None in its settle phase."""
    if tau_s < 0.0:
        return None
    if tau_s < c.step_s:
        return amplitude
    if tau_s < 2.0 * c.step_s:
        return -amplitude
    if tau_s < 3.0 * c.step_s:
        return 0.0
    tc = tau_s - 3.0 * c.step_s
    if tc < c.chirp_s:
        k = (c.chirp_f1_hz - c.chirp_f0_hz) / c.chirp_s
        return amplitude * math.sin(2.0 * math.pi * (c.chirp_f0_hz * tc + 0.5 * k * tc * tc))
    return None


def nominal_excursion(c: IdentifyConfig, gain: float, axis: int) -> float:
    """Largest displacement (m) the open-loop excitation of ``axis`` (0..2) moves a vehicle of gain ``gain``.

    The doublet moves A·K·step_s, the chirp's slowest half-cycle A·K/(π f0) at most.
    """
    a = c.amplitude[axis] * gain
    chirp = a / (math.pi * c.chirp_f0_hz) if c.chirp_s > 0.0 else 0.0
    return max(a * c.step_s, chirp)


class HoldReference(Reference):
    """The "reference" the daemon logs during the flight: the engage point, zero velocity.

    Numeric only (no CasADi path: nothing solves an NMPC over it); :meth:`at` and
    :meth:`sample` as :class:`Reference`'s, yaw reference NaN.
    """

    def __init__(self) -> None:  # no path to build: deliberately not Reference.__init__
        pass

    @property
    def function(self) -> Any:
        """No symbolic form: raises ``NotImplementedError``."""
        raise NotImplementedError("the identification hold point has no CasADi reference")

    def expr(self, t: Any, offset: Any = (0.0, 0.0, 0.0),
             timing: tuple[Any, Any] | None = None) -> tuple[Any, Any]:
        """No symbolic form: raises ``NotImplementedError``."""
        raise NotImplementedError("the identification hold point has no CasADi reference")

    def sample(self, ts_s: ArrayLike, offset_m: ArrayLike = (0.0, 0.0, 0.0),
               timing: tuple[float, float] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x_r (n, 8) and accelerations (n, 4) at the times ``ts_s``: the hold point."""
        n = np.asarray(ts_s, float).size
        xr, acc = self.at(0.0, offset_m)
        return np.tile(xr, (n, 1)), np.tile(acc, (n, 1))

    def at(self, t_s: float, offset_m: ArrayLike = (0.0, 0.0, 0.0),
           timing: tuple[float, float] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(x_r (8,), acceleration (4,)) at ``t_s``: the engage point ``offset_m`` (ENU, m)."""
        xr = np.zeros(NX)
        xr[0:3] = np.asarray(offset_m, float)
        xr[3] = math.nan  # no yaw reference
        return xr, np.zeros(NU)


@dataclass(frozen=True, slots=True)
class _Abort:
    t_s: float
    reason: str


class Excitation:
    """The identification flight's controller (see the module docstring).

    Positions are in the daemon's path frame, in which the vehicle engaged at
    ``reference.engage_point_m``.  State: the box centre and the start time, latched when first
    known, and the abort latch; times are the ``t_s`` arguments (s since engage).

    Parameters
    ----------
    cfg : Config
        ``[identify]`` (schedule, box, hold gain, altitude) and ``controller.u_max`` are read.
    """

    #: position hold after the schedule before the flight is reported done (s)
    FINAL_HOLD_S = 2.0

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.ident = cfg.identify
        self.u_max = cfg.controller.u_max
        self.reference: Reference = HoldReference()
        self.nmpc = None  # no solver to build
        self._abort: _Abort | None = None
        self._centre: NDArray[np.float64] | None = None
        self._t_start: float | None = None
        self._done = False

    @property
    def aborted(self) -> str:
        """Why the excitation was aborted ("" while it is not)."""
        return "" if self._abort is None else self._abort.reason

    @property
    def done(self) -> bool:
        """The schedule and the final hold are over."""
        return self._done

    @property
    def t_start_s(self) -> float | None:
        """Reference time (s since engage) at which the excitation started; None before."""
        return self._t_start

    @property
    def duration_s(self) -> float:
        """Length of the excitation (s), without the climb to the centre."""
        return schedule_length_s(self.ident)

    def centre(self) -> NDArray[np.float64]:
        """The box centre (ENU, m, the daemon's path frame): the engage point raised by ``climb_m``.

        The engage point is ``reference.engage_point_m``: the daemon hands positions in the path
        frame, in which the vehicle engaged there.  Latched at the first call.
        """
        if self._centre is None:
            c = np.array(self.cfg.reference.engage_point_m, dtype=float)
            c[2] += self.ident.climb_m
            self._centre = c
        return self._centre

    def phase(self, t_s: float) -> tuple[str, str]:
        """(axis, part) at ``t_s`` s into the excitation (part: doublet, chirp, settle; "hold" after)."""
        c = self.ident
        if t_s < 0.0:
            return "", "hold"
        k = int(t_s // axis_period_s(c))
        if k >= len(c.axes):
            return "", "hold"
        tau = t_s - k * axis_period_s(c)
        if tau < 3.0 * c.step_s:
            part = "doublet"
        else:
            part = "chirp" if tau < 3.0 * c.step_s + c.chirp_s else "settle"
        return c.axes[k], part

    def _latch_abort(self, t_s: float, reason: str) -> tuple[NDArray[np.float64], str]:
        self._abort = _Abort(t_s, reason)
        return np.zeros(NU), "identify_abort"

    def command(self, x: ArrayLike, t_s: float) -> tuple[NDArray[np.float64], str]:
        """(command u (4,) FLU m/s, rad/s CCW; status) at state x (8,), ``t_s`` s since engage."""
        xm = np.asarray(x, float).reshape(NX)
        c = self.ident
        if self._abort is not None:
            return np.zeros(NU), "identify_abort"
        p0 = self.centre()
        dev = np.abs(xm[0:3] - p0)
        if self._t_start is None:  # climbing / moving to the centre: the box holds for x, y and above
            if max(dev[0], dev[1]) > c.box_m or xm[2] - p0[2] > c.box_m:
                return self._latch_abort(t_s, f"left the {c.box_m:g} m box while moving to its centre "
                                              f"at t = {t_s:.2f} s: aborted, holding")
            if t_s > c.climb_timeout_s:
                return self._latch_abort(t_s, f"box centre not reached within {c.climb_timeout_s:g} s: "
                                              "aborted, holding")
            if float(np.max(dev)) <= c.start_tolerance_m:
                self._t_start = t_s
        elif float(np.max(dev)) > c.box_m:
            return self._latch_abort(t_s, f"left the {c.box_m:g} m box around its centre at t = {t_s:.2f} s "
                                          f"({float(np.max(dev)):.2f} m): excitation aborted, holding")
        psi = float(xm[3])
        err_enu = c.hold_gain * (p0 - xm[0:3])
        if self._t_start is None:
            err_enu = p0 - xm[0:3]  # reach the centre at up to u_max (hold_gain may be small)
        cs, sn = math.cos(psi), math.sin(psi)
        u = np.array([cs * err_enu[0] + sn * err_enu[1], -sn * err_enu[0] + cs * err_enu[1], err_enu[2], 0.0])
        if self._t_start is None:
            return np.clip(u, -self.u_max, self.u_max), "identify_climb"
        te = t_s - self._t_start
        axis, part = self.phase(te)
        if axis and part != "settle":
            i = _AXIS_INDEX[axis]
            k = int(te // axis_period_s(c))
            e = axis_signal(c, c.amplitude[i], te - k * axis_period_s(c))
            if e is not None:
                u[i] = e
        if te >= self.duration_s + self.FINAL_HOLD_S:
            self._done = True
        return np.clip(u, -self.u_max, self.u_max), f"identify_{axis or 'hold'}_{part}"

    def finished(self, t_s: float) -> str:
        """Why the flight is over at ``t_s`` (s since engage), "" while it is not: :data:`COMPLETE`
        after the schedule and its final hold, the abort reason ``FINAL_HOLD_S`` after an abort
        (zero velocity that long first)."""
        if self._abort is not None:
            return self._abort.reason if t_s - self._abort.t_s >= self.FINAL_HOLD_S else ""
        return COMPLETE if self._done else ""

    def _result(self, x: ArrayLike, t_s: float, fallback: bool, reason: str,
                horizon: int) -> StepResult:
        xm = np.asarray(x, float).reshape(NX)
        nan = math.nan
        if not (np.all(np.isfinite(xm)) and math.isfinite(t_s)):
            u, status, reason = np.zeros(NU), "invalid_state", "non-finite state or time: zero command"
            finished = ""
        else:
            u, status = self.command(xm, t_s)
            if self._abort is not None:
                reason = self._abort.reason
            finished = self.finished(t_s)
        return StepResult(u, None, Diagnostics(
            t_s=t_s, status=status, fallback=fallback, horizon=horizon, iterations=0, t_p_s=nan, slack=nan,
            lyapunov=nan, lyapunov_rate=nan, contraction=nan, clearance_m=None, reason=reason,
            finished=finished))

    def step(self, x: ArrayLike, t_s: float, previous: Plan | None = None, *,
             horizon: int | None = None, u_prev: ArrayLike | None = None,
             params: RuntimeParams | None = None) -> StepResult:
        """One tick, as :meth:`Guidance.step` (no plan: ``previous``, ``u_prev`` and ``params`` unused)."""
        return self._result(x, t_s, False, "", horizon or 0)

    def fallback(self, x: ArrayLike, t_s: float, *,
                 status: str = "lbsc", reason: str = "", horizon: int = 0,
                 params: RuntimeParams | None = None) -> StepResult:
        """As :meth:`Guidance.fallback`: the same law (it cannot fail), flagged as a fallback."""
        return self._result(x, t_s, True, reason, horizon)
