"""The shell's scheduling rules, pure: when a control tick and a heartbeat fall due, how long a
tick waits for its solve, and which horizons the worker builds at start.

The asyncio daemon (:mod:`mavguide.app.service`) and the virtual flight (:mod:`mavguide_sim.flight`)
both schedule :class:`~mavguide.link.loop.GuidanceLoop` with these objects; nothing else differs
between them but the sockets and the clock.  No clock is read here: every call takes ``now_s``
(monotonic seconds of the one clock of the caller).

>>> ticks = Deadlines(0.1, start_s=0.0)
>>> ticks.next(0.05)          # on time: the next deadline, nothing skipped
(0.1, 0)
>>> ticks.next(0.45)          # 0.25 s late for the deadline 0.2: skip, never bunch
(0.4, 2)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from mavguide.config import Config
from mavguide.link.loop import TickStart

__all__ = ["HEARTBEAT_PERIOD_S", "RETRY_PREBUILD_SPAN", "Deadlines", "prebuild_horizons", "prebuild_solvers",
           "tick_wait_until"]

log = logging.getLogger(__name__)

#: our HEARTBEAT's period (s): 1 Hz (MAVLINK.md, "The companion's own identity")
HEARTBEAT_PERIOD_S = 1.0
#: fastrti's rti retry solver (a tick whose active set does not settle, rare: none in the 50 Hz
#: benchmark flights) is prebuilt for the horizons within this many steps of the starting N, the
#: ones Algorithm 1 meets first; any other N builds it on its first need (that tick and the next
#: few fly h(x)).  All of them for N = 3..50 were 81 MB of RSS and 5-10 s of start-up (loaded).
RETRY_PREBUILD_SPAN = 2


class Deadlines:
    """Periodic deadlines ``start_s + k·period_s`` (s) with the skip-don't-bunch rule.

    :meth:`next` is asked once per event, after the previous one was handled: it returns the
    deadline after the previous one, unless ``now_s`` is already more than a whole period past
    it; then the missed deadlines are skipped (counted, returned) instead of fired back to back
    (``next += δ``; a bare ``sleep(δ)`` would drift, bunched ticks would send stale commands in a
    burst).
    """

    def __init__(self, period_s: float, *, start_s: float) -> None:
        if not period_s > 0:
            raise ValueError("period must be > 0")
        self.period_s = float(period_s)
        self._last_s = float(start_s)

    @property
    def last_s(self) -> float:
        """The deadline handed out last (the start before the first :meth:`next`) (s)."""
        return self._last_s

    def next(self, now_s: float) -> tuple[float, int]:
        """(the next deadline (s), how many deadlines were skipped to reach it) at ``now_s``."""
        t = self._last_s + self.period_s
        skipped = 0
        late_s = now_s - t
        if late_s > self.period_s:  # more than a whole period late: skip, do not bunch
            skipped = int(late_s / self.period_s)
            t += skipped * self.period_s
        self._last_s = t
        return t, skipped


def tick_wait_until(tick_s: float, start: TickStart) -> float:
    """When the tick started at ``tick_s`` (s) stops waiting for its solve job (s): ``tick_s +
    start.wait_s`` (the solve budget plus the margin, below δ); a result that comes earlier ends
    the wait at once; without a job the tick finishes at ``tick_s``."""
    if start.job is None:
        return tick_s
    return tick_s + start.wait_s


def prebuild_horizons(cfg: Config) -> list[int]:
    """The horizons N the worker builds before guidance (every one Algorithm 1 can pick for
    ``cfg``), nearest the starting N first."""
    h = cfg.horizon
    ns = range(h.n_min, h.n_max + 1) if h.adaptive else [cfg.controller.horizon]
    return sorted(ns, key=lambda n: abs(n - cfg.controller.horizon))


def prebuild_solvers(nmpc: Any, cfg: Config, *, stopping: Callable[[], bool] = lambda: False,
                     clock: Callable[[], float] | None = None) -> int:
    """Build the solver of every horizon of :func:`prebuild_horizons` (the worker's job at start:
    building one takes longer than a solve; doing it on first use would count as a slow solve in
    t_p and fly h(x)).  ``nmpc``: the controller's NMPC (``None``: nothing to build);
    ``stopping``: asked before each horizon (shutdown); ``clock``: for the log line only.
    Returns the number of horizons built."""
    if nmpc is None:
        return 0
    ns = prebuild_horizons(cfg)
    log.info("building the solvers of N = %s (%s); guided ticks fly h(x) until they are built",
             f"{min(ns)}..{max(ns)}" if len(ns) > 1 else ns[0], cfg.controller.solver)
    t0 = clock() if clock is not None else math.nan
    built = 0
    for n in ns:
        if stopping():
            break
        if abs(n - cfg.controller.horizon) <= RETRY_PREBUILD_SPAN:
            nmpc.prebuild(n)  # with fastrti also the rti solver of its retry
        else:
            nmpc.built(n)  # fastrti's rti retry of this N is built on its first need
        built += 1
    if clock is not None:
        log.info("solvers built: %d horizons in %.1f s", built, clock() - t0)
    return built
