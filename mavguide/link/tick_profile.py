"""Where the event-loop thread's time goes, per control period, sans clock: the counter is injected.

The daemon's budget on a small computer is spent outside the solve as much as in it: decoding
100 Hz telemetry, the companion's checks, the Kalman filter, the prediction, encoding, logging.
:class:`TickProfile` splits the event-loop thread's work into named sections with one read of an
injected nanosecond counter per section boundary (:meth:`TickProfile.lap`), sums each section over
a control period (from one tick's start to the next: the telemetry handled between two ticks
belongs to the period it arrived in) and keeps the per-period sums of the guided periods in
bounded log-spaced histograms (:class:`Histogram`: 2 % bins, constant memory however long the
flight), reported as percentiles in ``summary.json`` (``profile``).

Sections (what the event-loop thread does, never the solve, which runs on the worker):

- ``decode``: MAVLink parsing of received datagrams (pymavlink);
- ``companion``: the telemetry filter and every decision on a message or a tick (sample gate,
  modes, failsafes, stream watch, commands to send);
- ``estimator``: the Kalman filter's update per accepted sample and the vehicle-clock mapping;
- ``prediction``: the delay compensation's prediction of the tick's state;
- ``law``: h(x) computed on the loop thread (a fallback tick, or ``controller.law = "lbsc"``);
- ``timesync``: TIMESYNC answers and requests;
- ``encode``: packing our frames (setpoints, commands, heartbeats);
- ``record``: building the tick's log record (reference, contouring, the summary's inputs);
- ``recorder``: writing ``guidance.csv`` and ``flight.tlog``;
- ``send``: handing datagrams to the socket;
- ``handoff``: handing a job to the worker and collecting its result.

With no counter (the default, and the unit tests' loops) every call returns at once.  The
shell's counter is :func:`time.perf_counter_ns`: wall time, so on a loaded machine a section
also counts the time the thread was preempted inside it (say "loaded" with such numbers).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

__all__ = ["SECTIONS", "Histogram", "TickProfile"]

#: The sections, in report order.
SECTIONS = ("decode", "companion", "estimator", "prediction", "law", "timesync", "encode", "record",
            "recorder", "send", "handoff")


class Histogram:
    """Counts of non-negative values in log-spaced bins (ratio ``1 + resolution``) from ``lo``
    up; the exact sum, count and maximum.  Percentiles are bin midpoints: within ``resolution/2``
    relative of the true value (values below ``lo`` read as ``lo/2``).  Units are the caller's."""

    __slots__ = ("_counts", "_inv_log", "count", "lo", "max", "sum")

    def __init__(self, lo: float = 1e-3, resolution: float = 0.02) -> None:
        self.lo = lo
        self._inv_log = 1.0 / math.log1p(resolution)
        self._counts: dict[int, int] = {}
        self.count = 0
        self.sum = 0.0
        self.max = 0.0

    def add(self, value: float) -> None:
        """Count one value (NaN and negative values are ignored)."""
        if not value >= 0.0:
            return
        k = -1 if value < self.lo else int(math.log(value / self.lo) * self._inv_log)
        self._counts[k] = self._counts.get(k, 0) + 1
        self.count += 1
        self.sum += value
        if value > self.max:
            self.max = value

    def _value(self, k: int) -> float:
        if k < 0:
            return 0.5 * self.lo
        return self.lo * math.exp((k + 0.5) / self._inv_log)

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100; NaN when empty), never above the exact maximum."""
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.count))
        seen = 0
        for k in sorted(self._counts):
            seen += self._counts[k]
            if seen >= rank:
                return min(self._value(k), self.max)
        return self.max

    def summary(self, scale: float = 1.0, digits: int = 4) -> dict[str, Any]:
        """{count, mean, p50, p90, p99, max} of the values times ``scale`` (None when empty)."""
        if self.count == 0:
            return {"count": 0, "mean": None, "p50": None, "p90": None, "p99": None, "max": None}

        def r(v: float) -> float:
            return round(v * scale, digits)

        return {"count": self.count, "mean": r(self.sum / self.count), "p50": r(self.percentile(50)),
                "p90": r(self.percentile(90)), "p99": r(self.percentile(99)), "max": r(self.max)}


class TickProfile:
    """Per-section sums of the event-loop thread's time over each control period.

    Parameters
    ----------
    counter
        A nanosecond counter (``time.perf_counter_ns`` in the daemon); ``None`` switches the
        profile off (every method returns at once).
    cpu_counter
        The event-loop thread's CPU time in ns (``time.thread_time_ns`` in the daemon), read once
        per control period: the thread's whole CPU cost of each guided period (``thread_cpu``:
        asyncio, GC and all, never the worker's solve), which preemption on a loaded machine does
        not inflate as it does the wall-time sections.  ``None``: not measured.
    """

    def __init__(self, counter: Callable[[], int] | None = None,
                 cpu_counter: Callable[[], int] | None = None) -> None:
        self.counter = counter
        self.cpu_counter = cpu_counter if counter is not None else None
        self._cpu_mark = self.cpu_counter() if self.cpu_counter is not None else 0
        self.thread_cpu = Histogram()
        self.enabled = counter is not None
        self._mark = 0
        self._period = dict.fromkeys(SECTIONS, 0)
        self._guided = False
        self.sections = {name: Histogram() for name in SECTIONS}
        self.total = Histogram()
        self.periods = 0

    def start(self) -> None:
        """An event begins (a datagram, a tick, a timer): time from here goes to the next lap."""
        if self.counter is not None:
            self._mark = self.counter()

    def lap(self, section: str) -> None:
        """The time since the last :meth:`start` or :meth:`lap` was spent in ``section``."""
        if self.counter is not None:
            now = self.counter()
            self._period[section] += now - self._mark
            self._mark = now

    def guided(self) -> None:
        """The period in progress is a guided one (its tick handed out or flew a command)."""
        self._guided = True

    def period(self) -> None:
        """A control period ends (the next tick starts): keep its sums if it was guided."""
        if self.counter is None:
            return
        cpu_ns = 0
        if self.cpu_counter is not None:
            now = self.cpu_counter()
            cpu_ns, self._cpu_mark = now - self._cpu_mark, now
        if self._guided:
            total = 0
            for name, ns in self._period.items():
                self.sections[name].add(ns * 1e-6)  # ms
                total += ns
            self.total.add(total * 1e-6)
            if self.cpu_counter is not None:
                self.thread_cpu.add(cpu_ns * 1e-6)
            self.periods += 1
        self._period = dict.fromkeys(SECTIONS, 0)
        self._guided = False

    def as_dict(self) -> dict[str, Any] | None:
        """The report for summary.json (ms per guided control period), None when off."""
        if not self.enabled:
            return None
        return {
            "clock": "wall time of the event-loop thread (perf_counter; preemption included)",
            "unit": "ms per guided control period",
            "guided_periods": self.periods,
            "total": self.total.summary(),
            "thread_cpu": self.thread_cpu.summary() if self.cpu_counter is not None else None,
            "sections": {name: h.summary() for name, h in self.sections.items()},
        }
