"""The link's one-way latency from TIMESYNC round trips (pure; times passed in).

The MAVLink timesync protocol: a request has ``tc1 = 0`` and ``ts1`` = the sender's time (ns);
the autopilot answers with ``tc1`` = its own time and ``ts1`` echoed (PX4
``src/modules/mavlink/mavlink_timesync.cpp`` ``MavlinkTimesync::handle_message``, ArduPilot
``libraries/GCS_MAVLink/GCS_Common.cpp`` ``GCS_MAVLINK::handle_timesync``).  The round trip is
the time from our request to the answer on our clock; half of it is the one-way latency the delay
compensation uses when ``compensation.link_latency_s`` is not set.  The median of the last few round
trips is used (a single slow answer, queued behind a burst, does not move it), and only answers
to requests we sent and still wait for count: a reply echoing anything else is ignored.

The vehicle asks too: PX4 streams TIMESYNC requests (``tc1 = 0``, ``ts1`` = its boot time in ns)
at 10 Hz on an onboard link (``src/modules/mavlink/mavlink_main.cpp``
``configure_streams_to_default``, ``MAVLINK_MODE_ONBOARD``: ``TIMESYNC`` 10 Hz;
``streams/TIMESYNC.hpp``) and uses the answers for its offset to the companion's clock
(``src/lib/timesync/Timesync.cpp`` ``Timesync::update``); ArduPilot sends one every 10 s
(``GCS_Common.cpp`` ``GCS_MAVLINK::update_receive``, ``send_timesync``) and logs the round trip.
:class:`TimesyncAnswerer` answers them as the protocol says: ``tc1`` = our time (ns since the
daemon started, the clock of our setpoints' ``time_boot_ms``), ``ts1`` echoed.
"""

from __future__ import annotations

import math
import statistics
from collections import deque

__all__ = ["LinkLatency", "TimesyncAnswerer"]


class LinkLatency:
    """Round trips of our TIMESYNC requests; ``one_way_s`` = median round trip / 2 (s).

    Parameters
    ----------
    window : int, optional
        Round trips kept for the median (8).
    max_rtt_s : float, optional
        An answer later than this (s) is dropped and its request forgotten (2 s).
    max_pending : int, optional
        Requests awaiting an answer; the oldest is forgotten first (a vehicle that never answers).

    Examples
    --------
    A request at t = 10 s answered 40 ms later: a 20 ms one-way latency.

    >>> lat = LinkLatency()
    >>> ts1 = lat.request(10.0)
    >>> round(lat.handle(tc1=123, ts1=ts1, now_s=10.04), 3), round(lat.one_way_s, 3)
    (0.04, 0.02)
    """

    def __init__(self, *, window: int = 8, max_rtt_s: float = 2.0, max_pending: int = 8) -> None:
        self.max_rtt_s = max_rtt_s
        self.max_pending = max_pending
        self._rtts: deque[float] = deque(maxlen=window)
        self._one_way: float | None = None  # the median's half, kept: read on every telemetry sample
        self._pending: dict[int, float] = {}
        self._last_ts1 = 0
        self.requests = 0
        self.answers = 0
        self.ignored = 0

    def request(self, now_s: float) -> int:
        """A new request.

        Parameters
        ----------
        now_s : float
            Time of the request on the loop's clock (s).

        Returns
        -------
        int
            The ``ts1`` to send with ``tc1 = 0`` (ns; unique and increasing).
        """
        ts1 = max(int(now_s * 1e9), self._last_ts1 + 1)
        self._last_ts1 = ts1
        self._pending[ts1] = now_s
        while len(self._pending) > self.max_pending:
            del self._pending[next(iter(self._pending))]
        self.requests += 1
        return ts1

    def handle(self, tc1: int, ts1: int, now_s: float) -> float | None:
        """A TIMESYNC from the vehicle.

        Parameters
        ----------
        tc1 : int
            Its ``tc1`` (ns): the vehicle's time in an answer, 0 in a request.
        ts1 : int
            Its ``ts1`` (ns): our request's echo in an answer.
        now_s : float
            Arrival time on the loop's clock (s).

        Returns
        -------
        float or None
            The round trip (s) when it answers one of our pending requests; None for a request of the
            vehicle's own (``tc1 = 0``), an unknown echo, or a round trip outside [0, ``max_rtt_s``].
        """
        if tc1 == 0:
            return None
        sent = self._pending.pop(int(ts1), None)
        if sent is None:
            self.ignored += 1
            return None
        rtt = now_s - sent
        if not (0.0 <= rtt <= self.max_rtt_s):
            self.ignored += 1
            return None
        self._rtts.append(rtt)
        self._one_way = 0.5 * statistics.median(self._rtts)
        self.answers += 1
        return rtt

    @property
    def one_way_s(self) -> float | None:
        """Half the median of the recent round trips (s); None before the first answer."""
        return self._one_way

    def reset(self) -> None:
        """Forget the round trips (e.g. the vehicle's address changed: another route)."""
        self._rtts.clear()
        self._one_way = None
        self._pending.clear()

    def as_dict(self) -> dict[str, float | int | None]:
        """Counters and the current estimate, for summary.json (ms)."""
        ow = self.one_way_s
        return {
            "requests": self.requests,
            "answers": self.answers,
            "ignored": self.ignored,
            "rtt_ms_median": None if ow is None else 2e3 * ow,
            "one_way_ms": None if ow is None or not math.isfinite(ow) else 1e3 * ow,
        }


class TimesyncAnswerer:
    """Answers to the vehicle's TIMESYNC requests (pure: times passed in).

    A token bucket of ``burst`` answers refilled at ``rate_hz``: PX4's 10 Hz requests are all
    answered, also when a link delivers a few of them at once; a flood is not (the rest are
    counted in ``dropped``).
    """

    def __init__(self, *, rate_hz: float = 50.0, burst: int = 5) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self._tokens = float(burst)
        self._last_s = -math.inf
        self.answered = 0
        self.dropped = 0

    def answer(self, tc1: int, ts1: int, now_s: float, boot_s: float) -> tuple[int, int] | None:
        """Our answer to a TIMESYNC from the vehicle, if it is a request and the bucket allows.

        Parameters
        ----------
        tc1 : int
            Its ``tc1`` (ns); 0 marks a request.
        ts1 : int
            Its ``ts1`` (ns), echoed unchanged.
        now_s : float
            Arrival time on the loop's clock (s).
        boot_s : float
            The loop clock's time (s) that our ``tc1`` counts from (the clock of our setpoints'
            ``time_boot_ms``).

        Returns
        -------
        tuple of (int, int) or None
            ``(tc1, ts1)`` to send: ``tc1`` = (``now_s`` − ``boot_s``) in ns, at least 1 (0 would make
            the answer a request). None when it is not a request or the token bucket is empty (counted
            in ``dropped``).
        """
        if tc1 != 0:
            return None
        if math.isfinite(self._last_s):
            refill = max(0.0, now_s - self._last_s) * self.rate_hz
            self._tokens = min(float(self.burst), self._tokens + refill)
        self._last_s = now_s
        if self._tokens < 1.0:
            self.dropped += 1
            return None
        self._tokens -= 1.0
        self.answered += 1
        return max(1, round((now_s - boot_s) * 1e9)), int(ts1)
