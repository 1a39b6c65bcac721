"""The reference time of a run or flight: τ(e) (s) of the time since engage e (s), θ = v_t·τ; and
when it moves on although the vehicle is held back (:class:`Patience`).

``reference.timing = "clock"``: τ = e, the paper's θ = v_t·t.  ``"progress"``: τ is a state the
NMPC decides: every tick sets the rate dτ/dt = v_θ/v_t it flies (:meth:`ProgressClock.set_rate`,
the :class:`~mavguide.control.guidance.StepResult`'s ``rate``), and τ advances at that rate until
the next tick sets another (piecewise linear in e, continuous).  It starts at rest (rate 0) at
engage, never passes the path's end ``end_s`` (τ = ``reference.duration_s``: the end of the path
ends θ) and keeps a short history, so the reference time of an instant a little in the past (the
telemetry sample a log row describes) is the one that was in force then.

Pure: no clock is read; every call takes e.

>>> c = ProgressClock("progress", end_s=2.0)
>>> c.tau(1.0), c.rate
(0.0, 0.0)
>>> c.set_rate(1.0, 0.5); c.tau(2.0), c.tau(1.5), c.rate
(0.5, 0.25, 0.5)
>>> c.set_rate(2.0, 1.0); c.tau(10.0), c.done(10.0)
(2.0, True)
>>> ProgressClock("clock", end_s=2.0).tau(1.25)
1.25
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["HOLD_RATE", "NEAR_SIGMA", "Hold", "Patience", "ProgressClock"]

#: below this rate dτ/dt (half the path's speed) a reference counts as held back
HOLD_RATE = 0.5
#: σ = Σρ_j/λ_j at the vehicle from which the obstacle penalty counts as what holds it back
#: (1 % of its saturation: a sphere of r_s 0.3 m with k = 5 reaches 0.7 m beyond its r_s)
NEAR_SIGMA = 0.01


@dataclass(frozen=True, slots=True)
class Hold:
    """What one guided tick tells :class:`Patience` (progress timing; from
    :meth:`Guidance.step <mavguide.control.guidance.Guidance.step>`).

    ``lag_m``: e_l of the vehicle against S(θ(τ)) (m, < 0 behind the reference);
    ``blocked``: the path ahead of θ (``controller.hold_lookahead_m``) enters some r_s at the
    obstacles' current positions; ``sigma``: σ = Σρ_j/λ_j of the obstacle penalty (6) at the
    vehicle (0 without obstacles)."""

    lag_m: float
    blocked: bool
    sigma: float


class Patience:
    """When the reference moves on although the vehicle is held back (progress timing).

    The reference waits for the vehicle whatever holds it back (a takeoff, a slow autopilot, an
    obstacle standing on the path), except the soft obstacle penalty (6) beside a path that is
    itself clear of every r_s: there the penalty's push can outweigh the progress reward's pull
    (at most q_v per metre of path), and the vehicle and the reference wait for each other for
    good (a 0.45 m passage between spheres of λ = 2000, k = 5: the NMPC's rate drops to 0 with the
    vehicle pushed 0.4 m off the path).  So a tick is *held* when its rate is below
    :data:`HOLD_RATE`, the penalty acts at the vehicle (σ ≥ :data:`NEAR_SIGMA`) and the path
    ahead is not blocked.  After ``patience_s`` of held ticks the floor :attr:`floor` =
    min(1, s_max) switches on: the NMPC's rate stays at or above the path's speed v_t (a stiff
    cost, :data:`mavguide.control.nmpc.FLOOR_WEIGHT`), so the reference moves on along the clear
    path as a clock's would, and the vehicle follows it with the clock's along-track stiffness
    (Q's): the lag barrier q_l is off while the floor is on (dragged through with q_l's stiffness,
    the randomised evaluation's d0040 entered an r_s by 0.03 m, its clock does not).  The floor
    stays on for at least ``patience_s`` and then until the vehicle is within the deadband behind
    the reference (it has caught up); it switches off at once when the path ahead becomes blocked
    (the reference waits again) and is never on there.

    Pure: every call takes the time since engage e (s).

    >>> p = Patience(1.0, rate_max=2.0, deadband_m=0.1)
    >>> held = Hold(lag_m=-0.05, blocked=False, sigma=0.3)
    >>> p.update(0.0, 0.0, held); p.update(0.9, 0.0, held); p.floor
    0.0
    >>> p.update(1.0, 0.0, held); p.floor
    1.0
    >>> p.update(1.5, 1.0, held); p.update(2.5, 1.0, Hold(lag_m=-0.3, blocked=False, sigma=0.3)); p.floor
    1.0
    >>> p.update(3.0, 1.0, held); p.floor
    0.0
    >>> p.update(4.0, 0.0, held); p.update(5.0, 0.0, held); p.floor
    1.0
    >>> p.update(5.1, 1.0, Hold(lag_m=-0.3, blocked=True, sigma=0.3)); p.floor
    0.0
    """

    def __init__(self, patience_s: float, *, rate_max: float, deadband_m: float) -> None:
        self.patience_s = float(patience_s)
        self.level = min(1.0, float(rate_max))
        self.deadband_m = float(deadband_m)
        self.reset()

    def reset(self) -> None:
        """Back to engage: nothing held, no floor."""
        self._since: float | None = None  # held since (floor off) or floor on since (floor on)
        self.active = False
        #: how often the floor switched on (a flight's count)
        self.moves = 0

    @property
    def floor(self) -> float:
        """The rate floor s_min for the next tick (0: none)."""
        return self.level if self.active else 0.0

    def update(self, e_s: float, rate: float, hold: Hold | None) -> None:
        """A guided tick at ``e_s`` s after engage flew ``rate`` with ``hold`` (None: a tick that
        tells nothing, e.g. h(x)'s: the state is kept)."""
        if hold is None or not math.isfinite(e_s):
            return
        if hold.blocked:
            self._since = None
            self.active = False
            return
        if self.active:
            assert self._since is not None
            caught_up = not (math.isfinite(hold.lag_m) and hold.lag_m < -self.deadband_m)
            if e_s - self._since >= self.patience_s - 1e-9 and caught_up:
                self.active = False
                self._since = None
            return
        if not (rate < HOLD_RATE and hold.sigma >= NEAR_SIGMA):
            self._since = None
            return
        if self._since is None:
            self._since = e_s
        if e_s - self._since >= self.patience_s - 1e-9:
            self.active = True
            self.moves += 1
            self._since = e_s


class ProgressClock:
    """τ(e) of one run (see the module docstring).

    Parameters
    ----------
    timing
        ``reference.timing``.
    end_s
        The path's end in reference time (s): τ stays at or below it under progress timing.
    history
        How many rate changes are remembered for :meth:`tau` of past instants.
    """

    def __init__(self, timing: Literal["clock", "progress"], end_s: float, *, history: int = 256) -> None:
        self.progress = timing == "progress"
        self.end_s = float(end_s)
        self._history = max(2, int(history))
        self.reset()

    def reset(self) -> None:
        """Back to engage: τ = 0 at rest (progress timing)."""
        self._e: list[float] = [0.0]
        self._tau: list[float] = [0.0]
        self._rate: list[float] = [0.0]

    @property
    def rate(self) -> float:
        """The rate dτ/dt in force after the latest :meth:`set_rate` (1 under the clock)."""
        return self._rate[-1] if self.progress else 1.0

    def tau(self, e_s: float) -> float:
        """τ (s) at ``e_s`` s after engage (NaN stays NaN).  Progress: from the rate in force at
        ``e_s`` (the first one before the oldest remembered change), at most ``end_s``."""
        if not self.progress or not math.isfinite(e_s):
            return e_s
        k = max(bisect.bisect_right(self._e, e_s) - 1, 0)
        tau = self._tau[k] + self._rate[k] * max(e_s - self._e[k], 0.0)
        return min(tau, self.end_s)

    def rate_at(self, e_s: float) -> float:
        """The rate dτ/dt in force at ``e_s`` s after engage (1 under the clock; 0 once τ is at the
        path's end)."""
        if not self.progress:
            return 1.0
        if not math.isfinite(e_s) or self.tau(e_s) >= self.end_s:
            return 0.0
        return self._rate[max(bisect.bisect_right(self._e, e_s) - 1, 0)]

    def set_rate(self, e_s: float, rate: float) -> None:
        """From ``e_s`` on τ advances at ``rate`` ≥ 0 (NaN or negative: 0); a later change recorded
        before (a tick whose time went back) is dropped.  No effect under the clock."""
        if not self.progress or not math.isfinite(e_s):
            return
        rate = rate if math.isfinite(rate) and rate > 0.0 else 0.0
        tau = self.tau(e_s)
        k = bisect.bisect_right(self._e, e_s)
        del self._e[k:], self._tau[k:], self._rate[k:]
        self._e.append(e_s)
        self._tau.append(tau)
        self._rate.append(rate)
        if len(self._e) > self._history:
            del self._e[0], self._tau[0], self._rate[0]

    def done(self, e_s: float) -> bool:
        """Whether τ has reached the path's end at ``e_s`` (clock: e ≥ end_s)."""
        return math.isfinite(e_s) and self.tau(e_s) >= self.end_s
