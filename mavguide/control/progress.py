"""The reference time of a run or flight: τ(e) (s) of the time since engage e (s), θ = v_t·τ.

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
from typing import Literal

__all__ = ["ProgressClock"]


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
