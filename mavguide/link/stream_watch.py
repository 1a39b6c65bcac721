"""Telemetry stream rates, sans I/O: request them, watch them, request them again.

- Each wanted stream gets MAV_CMD_SET_MESSAGE_INTERVAL (through
  :class:`~mavguide.link.command_retry.CommandRetry`) until acknowledged; after 5 unanswered
  tries the daemon uses whatever rate the vehicle streams at.
- A watched stream whose accepted rate over :data:`RATE_WINDOW_S` falls below
  ``rate_watch_fraction`` of ``telemetry_rate_hz`` after its interval was acknowledged gets the
  request again (ArduPilot re-applies its SR* stream rates when a ground station sends
  REQUEST_DATA_STREAM: ``GCS_Common.cpp`` ``handle_request_data_stream``; a reboot resets them),
  at most once per two windows per stream.  A silent link (no sample of either stream for half
  a window and no heartbeat since) is a blackout, not a slow stream: no request during it, nor
  in the first window after it.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence

from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import CompanionStats, Emit
from mavguide.link.messages import CommandRequest, message_interval_request

__all__ = ["INTERVAL_TRIES", "RATE_WINDOW_S", "StreamWatch", "interval_key"]

#: Window of the telemetry-rate watch (s).
RATE_WINDOW_S = 1.0
#: SET_MESSAGE_INTERVAL tries before the daemon takes the rate the vehicle streams at.
INTERVAL_TRIES = 5


def interval_key(message_id: int) -> str:
    """The :class:`CommandRetry` key of a stream's SET_MESSAGE_INTERVAL."""
    return f"interval:{message_id}"


class StreamWatch:
    """Interval requests and rate watch of the telemetry streams.

    Parameters
    ----------
    rate_hz
        The requested rate of the watched streams (``service.telemetry_rate_hz``).
    watch_fraction
        A watched stream below ``watch_fraction * rate_hz`` is requested again.
    watched
        (message id, name) of the streams whose rate is watched.
    retry, stats, emit
        The companion's command retry, counter sheet (``rate_reasserts``) and event callback.
    """

    def __init__(self, rate_hz: float, watch_fraction: float, watched: Sequence[tuple[int, str]],
                 retry: CommandRetry, stats: CompanionStats, emit: Emit) -> None:
        self.rate_hz = float(rate_hz)
        self.watch_fraction = float(watch_fraction)
        self.watched = tuple(watched)
        self._retry = retry
        self.stats = stats
        self._emit = emit
        self._acked_s: dict[int, float] = {}  # message id -> when its interval was acknowledged
        self._asserted_s: dict[int, float] = {}
        self._quiet_until_s = -math.inf  # no rate judgement until a window after a silent link
        self._arrivals: dict[int, collections.deque[float]] = {}

    def request(self, wanted: Sequence[tuple[int, float]], now_s: float, out: list[CommandRequest]) -> None:
        """Append the SET_MESSAGE_INTERVAL (message id, rate Hz) requests due at ``now_s`` to ``out``."""
        for mid, rate_hz in wanted:
            if mid in self._acked_s:
                continue
            key = interval_key(mid)
            if self._retry.tries(key) >= INTERVAL_TRIES:
                continue  # the vehicle does not answer: use whatever rate it streams at
            self._retry.want(key, message_interval_request(mid, rate_hz), now_s, out)

    def acknowledged(self, message_id: int, now_s: float) -> None:
        """The vehicle accepted the interval of ``message_id`` at ``now_s`` (s)."""
        self._acked_s.setdefault(message_id, now_s)

    def arrival(self, message_id: int, now_s: float) -> None:
        """An accepted sample of ``message_id`` arrived at ``now_s`` (s)."""
        times = self._arrivals.setdefault(message_id, collections.deque())
        times.append(now_s)
        while times and times[0] < now_s - RATE_WINDOW_S:
            times.popleft()

    def check(self, now_s: float, newest_rx_s: float, heard_s: float) -> None:
        """Judge the rates at ``now_s`` (s): ``newest_rx_s`` the newest accepted sample of any
        stream, ``heard_s`` the vehicle's last heartbeat.  A stream too slow is forgotten, so the
        next :meth:`request` asks for it again."""
        want = self.rate_hz * self.watch_fraction
        if now_s - newest_rx_s > RATE_WINDOW_S / 2 and heard_s - newest_rx_s < RATE_WINDOW_S / 2:
            # neither stream for half a window and no heartbeat since they stopped: the link is
            # silent (a blackout, a cable), not a stream that was slowed down; re-asserting an
            # interval would not help, and the window after the link returns is not a rate either
            self._quiet_until_s = now_s + RATE_WINDOW_S
            return
        if now_s < self._quiet_until_s:
            return
        for mid, name in self.watched:
            acked = self._acked_s.get(mid)
            if acked is None or now_s - acked < RATE_WINDOW_S:
                continue
            if now_s - self._asserted_s.get(mid, -math.inf) < 2 * RATE_WINDOW_S:
                continue
            times = self._arrivals.setdefault(mid, collections.deque())
            while times and times[0] < now_s - RATE_WINDOW_S:
                times.popleft()
            rate = len(times) / RATE_WINDOW_S
            if rate >= want:
                continue
            self.stats.rate_reasserts += 1
            self._asserted_s[mid] = now_s
            self._acked_s.pop(mid, None)
            self._retry.forget(interval_key(mid))
            self._emit("warning", f"{name} at {rate:.0f} Hz (< {want:g} Hz): "
                                  f"SET_MESSAGE_INTERVAL {self.rate_hz:g} Hz again")

    def reset(self) -> None:
        """A reboot reset the vehicle's stream rates: request every interval again."""
        self._acked_s.clear()
        self._arrivals.clear()
        self._retry.forget_prefix("interval:")
