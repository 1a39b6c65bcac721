"""Telemetry stream rates, sans I/O: which messages the daemon asks for, whether they come, and
asking again.

- :func:`wanted_streams` is the one list of the messages the daemon relies on, with the rate it
  asks for each (message id, rate Hz) and what it uses it for.  Each gets
  MAV_CMD_SET_MESSAGE_INTERVAL (through :class:`~mavguide.link.command_retry.CommandRetry`, one
  request of id 511 in flight at a time) until acknowledged; after :data:`INTERVAL_TRIES`
  unanswered tries the daemon takes whatever rate the vehicle streams at.  Neither stack streams
  all of them unasked: ArduCopter's SRn_* rates are 0 by default and EXTENDED_SYS_STATE is in
  no stream group (``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``); PX4 streams ODOMETRY
  on an onboard link but not on a normal one.
- Every wanted stream is watched: its arrivals over its window (:meth:`StreamWatch.window_s`,
  at least :data:`RATE_WINDOW_S` and four of its periods) below ``rate_watch_fraction`` of its
  own rate, once its interval was acknowledged, get the request again (ArduPilot re-applies its
  SR* stream rates when a ground station sends REQUEST_DATA_STREAM: ``GCS_Common.cpp``
  ``handle_request_data_stream``; a reboot resets them), at most once per two windows per
  stream.  A silent link (no position or attitude sample for half a window and no heartbeat
  since) is a blackout, not a slow stream: no request during it, nor in the first window after it;
  and until a heartbeat comes half a window after the newest sample, the windows are judged up to
  that sample, so the first half second of a blackout is no rate drop either.
- A vehicle that limits a stream itself is not asked again and again (issue 18 item 6): PX4 scales
  every stream to its data rate on a slow link (``mavlink_main.cpp`` ``Mavlink::update_rate_mult``)
  and acknowledges the request all the same; ArduPilot sends what its port has room for.  With
  :attr:`StreamWatch.vehicle_limits`, after :data:`FUTILE_REASSERTS` accepted re-requests in a
  row that did not bring the rate back, the stream is taken at the rate it comes (one warning).
- :meth:`StreamWatch.missing` names the wanted streams that have not arrived within their
  window, :meth:`StreamWatch.settled` whether their requests had their chance (answered and a
  window since, refused, or out of tries): the companion refuses to engage without a required
  one (:attr:`WantedStream.required`) and says what it lacks.
"""

from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass

from mavguide.link.codec import mavlink2
from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import CompanionStats, Emit
from mavguide.link.messages import Autopilot, CommandRequest, message_interval_request

__all__ = ["FUTILE_REASSERTS", "INTERVAL_TRIES", "RATE_WINDOW_S", "StreamWatch", "WantedStream",
           "interval_key", "wanted_streams"]

#: Shortest window of the telemetry-rate watch (s).
RATE_WINDOW_S = 1.0
#: SET_MESSAGE_INTERVAL tries before the daemon takes the rate the vehicle streams at.
INTERVAL_TRIES = 5
#: PX4: ODOMETRY for its reset_counter (Hz; 230-byte frames, so not at the telemetry rate).
ODOMETRY_RATE_HZ = 10.0
#: The vehicle's estimator health and its landed state (Hz): slow, small messages.
STATUS_RATE_HZ = 2.0
#: Accepted re-requests in a row without the rate coming back before a limiting vehicle's rate
#: is taken as it is (:attr:`StreamWatch.vehicle_limits`).
FUTILE_REASSERTS = 2


@dataclass(frozen=True, slots=True)
class WantedStream:
    """One message the daemon asks the vehicle to stream.

    ``rate_hz``: the rate requested (Hz); ``use``: what the daemon reads from it (for the log
    and the refusal text); ``required``: guidance does not engage without it (the alternative
    would be unsafe); otherwise a missing one is warned about at the engage, with what it costs.
    """

    message_id: int
    name: str
    rate_hz: float
    use: str
    required: bool = False


def wanted_streams(autopilot: Autopilot, telemetry_rate_hz: float) -> tuple[WantedStream, ...]:
    """Every message the daemon relies on for ``autopilot``, at the rate it asks for (Hz).

    ``telemetry_rate_hz`` (``service.telemetry_rate_hz``): LOCAL_POSITION_NED and ATTITUDE.
    The one place these rates are chosen (a slow link scales them here).

    Examples
    --------
    >>> streams = wanted_streams(Autopilot.ARDUPILOT, 50.0)
    >>> [(s.name, s.rate_hz, s.required) for s in streams if s.rate_hz < 50.0]
    [('EXTENDED_SYS_STATE', 2.0, True), ('EKF_STATUS_REPORT', 2.0, False)]
    """
    rate = float(telemetry_rate_hz)
    out = [WantedStream(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED", rate,
                        "the position and velocity", required=True),
           WantedStream(mavlink2.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE", rate, "the heading and yaw rate",
                        required=True)]
    if autopilot is Autopilot.PX4:
        out += [WantedStream(mavlink2.MAVLINK_MSG_ID_ODOMETRY, "ODOMETRY", ODOMETRY_RATE_HZ,
                             "reset_counter: without it an estimator reset reads as a glitch (zero "
                             "velocity, then the daemon stops)"),
                WantedStream(mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS, "ESTIMATOR_STATUS", STATUS_RATE_HZ,
                             "the estimator's health flags: without them a bad estimate is not seen"),
                # PX4 streams it on every link by default; without it a pilot's OFFBOARD on the
                # ground starts the path at once instead of climbing first (engage.py)
                WantedStream(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "EXTENDED_SYS_STATE", STATUS_RATE_HZ,
                             "the landed state: without it a pilot's OFFBOARD starts the path at once, "
                             "no takeoff climb first")]
    else:
        # ArduCopter ignores velocity targets while landed and a target ends a takeoff in
        # progress (mode_guided.cpp): guidance must know the landed state before it starts
        out += [WantedStream(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "EXTENDED_SYS_STATE", STATUS_RATE_HZ,
                             "the landed state: whether velocity targets can fly the vehicle", required=True),
                WantedStream(mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, "EKF_STATUS_REPORT", STATUS_RATE_HZ,
                             "the EKF's health flags: without them a bad estimate is not seen")]
    return tuple(out)


def interval_key(message_id: int) -> str:
    """The :class:`CommandRetry` key of a stream's SET_MESSAGE_INTERVAL."""
    return f"interval:{message_id}"


class StreamWatch:
    """Interval requests, rate watch and arrival check of the wanted telemetry streams.

    Parameters
    ----------
    watch_fraction
        A watched stream below ``watch_fraction`` of its requested rate is requested again.
    retry, stats, emit
        The companion's command retry, counter sheet (``rate_reasserts``) and event callback.
    """

    def __init__(self, watch_fraction: float, retry: CommandRetry, stats: CompanionStats, emit: Emit) -> None:
        self.watch_fraction = float(watch_fraction)
        self._retry = retry
        self.stats = stats
        self._emit = emit
        #: the streams asked for (the last :meth:`request`'s list)
        self.wanted: tuple[WantedStream, ...] = ()
        self._acked_s: dict[int, float] = {}  # message id -> when its interval was acknowledged
        self._asserted_s: dict[int, float] = {}
        self._quiet_until_s = -math.inf  # no rate judgement until a window after a silent link
        self._arrivals: dict[int, collections.deque[float]] = {}
        self._last_s: dict[int, float] = {}  # message id -> its newest arrival (s)
        #: the vehicle itself may keep a stream slower than asked (PX4's rate multiplier on a slow
        #: link, a full ArduPilot port): re-requests that do not help end (the companion sets it)
        self.vehicle_limits = False
        self._futile: dict[int, int] = {}  # message id -> re-requests in a row the rate ignored
        #: message id -> the rate (Hz) a limiting vehicle keeps it at: not requested again
        self.limited: dict[int, float] = {}

    @staticmethod
    def window_s(stream: WantedStream) -> float:
        """The window (s) over which ``stream``'s rate is judged: :data:`RATE_WINDOW_S`, or four of
        its periods when longer (a 2 Hz stream has two samples a second to show)."""
        return max(RATE_WINDOW_S, 4.0 / stream.rate_hz)

    def request(self, wanted: Sequence[WantedStream], now_s: float, out: list[CommandRequest], *,
                dropped_only: bool = False) -> None:
        """Append the SET_MESSAGE_INTERVAL requests of ``wanted`` due at ``now_s`` to ``out``;
        ``dropped_only``: only of streams the rate watch found below their rate after an ACK."""
        self.wanted = tuple(wanted)
        for s in self.wanted:
            if s.message_id in self._acked_s or (dropped_only and s.message_id not in self._asserted_s):
                continue
            key = interval_key(s.message_id)
            if self._retry.tries(key) >= INTERVAL_TRIES and self._retry.due(key, now_s):
                continue  # the vehicle does not answer: use whatever rate it streams at
            self._retry.want(key, message_interval_request(s.message_id, s.rate_hz), now_s, out)

    def acknowledged(self, message_id: int, now_s: float) -> None:
        """The vehicle accepted the interval of ``message_id`` at ``now_s`` (s)."""
        self._acked_s.setdefault(message_id, now_s)

    def is_acknowledged(self, message_id: int) -> bool:
        """Whether the vehicle accepted the interval of ``message_id`` (since the last reboot or
        re-assert)."""
        return message_id in self._acked_s

    def arrival(self, message_id: int, now_s: float) -> None:
        """A sample of ``message_id`` arrived (and was accepted) at ``now_s`` (s)."""
        times = self._arrivals.setdefault(message_id, collections.deque())
        if times and now_s < times[-1]:  # kept sorted for rate_hz's bisect (a caller's clock went back)
            bisect.insort(times, now_s)
        else:
            times.append(now_s)
        self._last_s[message_id] = now_s
        horizon = now_s - max(RATE_WINDOW_S, 4.0 / STATUS_RATE_HZ)  # the longest window in use
        while times and times[0] < horizon:
            times.popleft()

    def rate_hz(self, stream: WantedStream, end_s: float) -> float:
        """``stream``'s arrivals per second over its window ending at ``end_s`` (s)."""
        window = self.window_s(stream)
        times = self._arrivals.get(stream.message_id, ())
        # the arrivals are sorted (arrival): bisect (a count over the deque was ~200 comparisons
        # per stream per tick at 100 Hz)
        return (bisect.bisect_right(times, end_s) - bisect.bisect_left(times, end_s - window)) / window

    def check(self, now_s: float, newest_rx_s: float, heard_s: float) -> None:
        """Judge the rates at ``now_s`` (s): ``newest_rx_s`` the newest accepted position or
        attitude sample, ``heard_s`` the vehicle's last heartbeat.  A stream too slow is
        forgotten, so the next :meth:`request` asks for it again."""
        if now_s - newest_rx_s > RATE_WINDOW_S / 2 and heard_s - newest_rx_s < RATE_WINDOW_S / 2:
            # no telemetry for half a window and no heartbeat since it stopped: the link is
            # silent (a blackout, a cable), not a stream that was slowed down; re-asserting an
            # interval would not help, and the window after the link returns is not a rate either
            self._quiet_until_s = now_s + RATE_WINDOW_S
            return
        if now_s < self._quiet_until_s:
            return
        # until a heartbeat shows the vehicle still talks after the telemetry stopped, the silence
        # may be the start of a blackout: judge the windows ending at the newest sample, so the
        # first half window of a blackout does not read as a slow stream
        end_s = now_s if heard_s - newest_rx_s >= RATE_WINDOW_S / 2 else min(now_s, newest_rx_s)
        for s in self.wanted:
            window = self.window_s(s)
            acked = self._acked_s.get(s.message_id)
            if acked is None or now_s - acked < window:
                continue
            if now_s - self._asserted_s.get(s.message_id, -math.inf) < 2 * window:
                continue
            rate = self.rate_hz(s, end_s)
            want = s.rate_hz * self.watch_fraction
            if rate >= want:
                # back, near the rate asked, and not only the first sample after the ACK
                if now_s - acked >= 2 * window and rate >= 0.8 * s.rate_hz:
                    self._futile.pop(s.message_id, None)
                continue
            if s.message_id in self.limited:
                continue
            if self.vehicle_limits and self._futile.get(s.message_id, 0) >= FUTILE_REASSERTS:
                self.limited[s.message_id] = rate
                self._emit("warning", f"{s.name} stays at {rate:.1f} Hz after {FUTILE_REASSERTS} accepted "
                                      f"SET_MESSAGE_INTERVAL {s.rate_hz:g} Hz: the vehicle limits it (on a "
                                      "slow link PX4 scales every stream to its data rate, ArduPilot sends "
                                      "what the port has room for); not requested again (service.link_baud "
                                      "fits the requests to the link)")
                continue
            self._futile[s.message_id] = self._futile.get(s.message_id, 0) + 1
            self.stats.rate_reasserts += 1
            self._asserted_s[s.message_id] = now_s
            self._acked_s.pop(s.message_id, None)
            self._retry.forget(interval_key(s.message_id))
            self._emit("warning", f"{s.name} at {rate:.1f} Hz (< {want:g} Hz): "
                                  f"SET_MESSAGE_INTERVAL {s.rate_hz:g} Hz again")

    def arrived(self, stream: WantedStream, now_s: float) -> bool:
        """Whether ``stream`` arrived within its window before ``now_s`` (s)."""
        return now_s - self._last_s.get(stream.message_id, -math.inf) <= self.window_s(stream)

    def missing(self, now_s: float) -> list[WantedStream]:
        """The wanted streams that have not arrived within their window at ``now_s`` (s)."""
        return [s for s in self.wanted if not self.arrived(s, now_s)]

    def settled(self, stream: WantedStream, now_s: float) -> bool:
        """Whether ``stream``'s request had its chance at ``now_s`` (s): acknowledged a window
        ago, refused, or sent :data:`INTERVAL_TRIES` times with the last one unanswered."""
        key = interval_key(stream.message_id)
        acked = self._acked_s.get(stream.message_id)
        if acked is not None:
            return now_s - acked >= self.window_s(stream)
        if self._retry.refusals(key):
            return True
        return self._retry.tries(key) >= INTERVAL_TRIES and self._retry.due(key, now_s)

    def describe(self, stream: WantedStream, now_s: float) -> str:
        """What became of ``stream``'s request, for a log line: '<name> (<use>): requested at
        <rate> Hz <n> times, <accepted | refused | never answered>; <none arrived | last ...>'."""
        key = interval_key(stream.message_id)
        tries = self._retry.tries(key)
        result = self._retry.result(key)
        if stream.message_id in self._acked_s:
            how = "accepted"
        elif result is not None and self._retry.refusals(key):
            names = mavlink2.enums["MAV_RESULT"]
            how = f"refused ({names[result].name if result in names else result})"
        else:
            how = "never answered"
        last = self._last_s.get(stream.message_id)
        seen = "none arrived" if last is None else f"the last {now_s - last:.1f} s ago"
        return (f"{stream.name} ({stream.use}): SET_MESSAGE_INTERVAL {stream.rate_hz:g} Hz sent "
                f"{tries} time(s), {how}; {seen}")

    def reset(self) -> None:
        """A reboot reset the vehicle's stream rates: request every interval again."""
        self._acked_s.clear()
        self._arrivals.clear()
        self._last_s.clear()
        self._futile.clear()
        self.limited.clear()
        self._retry.forget_prefix("interval:")
