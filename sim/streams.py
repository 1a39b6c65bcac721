"""The simulated autopilot's telemetry schedule: which message is due when, and the requests
that change it (pure; ``now`` is an argument).

- SET_MESSAGE_INTERVAL (MAV_CMD 511): interval in µs, −1 off, 0 the default; at most 500 Hz
  here.  GET_MESSAGE_INTERVAL (510) answers with MESSAGE_INTERVAL.
- ArduPilot REQUEST_DATA_STREAM: ``GCS_Common.cpp`` ``GCS_MAVLINK::handle_request_data_stream``:
  start_stop 0 -> rate 0, 1 -> req_message_rate (Hz), anything else ignored;
  MAV_DATA_STREAM_ALL or one group; the group's rate (its SRn_* value) becomes that rate and
  ``initialise_message_intervals_for_stream`` re-applies it to every message of the group,
  *overriding* any SET_MESSAGE_INTERVAL.  The groups are ``STREAM_*_msgs`` (in
  ``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``; ``ArduCopter/GCS_Mavlink.cpp`` in
  older releases): EXTENDED_STATUS has SYS_STATUS and GPS_RAW_INT, POSITION has
  GLOBAL_POSITION_INT and LOCAL_POSITION_NED, EXTRA1 ATTITUDE, EXTRA3 EKF_STATUS_REPORT; no
  group has EXTENDED_SYS_STATE (a maintainer on ardupilot issue #29306: "supported but it is
  not streamed by default, you will have to request it with the SET_MESSAGE_INTERVAL command").
- ArduCopter's SRn_* defaults are 0 (``GCS_MAVLink_Parameters.cpp``
  ``AP_MAV_DEFAULT_STREAM_RATE_*`` under ``APM_BUILD_COPTER_OR_HELI``): at boot only
  HEARTBEAT streams (and what ``sim.sr_rates_hz`` turns on).  SET_MESSAGE_INTERVAL with
  interval 0 ("default") gives a message its group's rate, and fails for a message in no group
  (``GCS_MAVLINK::set_message_interval`` -> ``get_default_interval_for_ap_message``).
- What survives a reboot: REQUEST_DATA_STREAM's group rates (``handle_request_data_stream``:
  ``rate->set_and_save_ifchanged(freq)`` when ``persist_streamrates()``, true for Copter in
  ``ArduCopter/GCS_Mavlink.h``) are SRn_* parameters in EEPROM, so the next boot streams them
  (:attr:`StreamSchedule.saved_sr_hz`, carried over by the simulation); SET_MESSAGE_INTERVAL
  only changes the RAM schedule (``set_ap_message_interval``): gone after a reboot.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from mavguide.config import SimConfig
from mavguide.link.codec import mavlink2
from mavguide_sim.telemetry import ID, Stream, default_streams

__all__ = ["ARDU_SR_GROUPS", "ARDU_STREAM_GROUPS", "StreamSchedule"]

#: ArduCopter stream groups: REQUEST_DATA_STREAM id -> the message ids we simulate in it
ARDU_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: (ID["SYS_STATUS"], ID["GPS_RAW_INT"]),
    mavlink2.MAV_DATA_STREAM_POSITION: (ID["GLOBAL_POSITION_INT"], ID["LOCAL_POSITION_NED"]),
    mavlink2.MAV_DATA_STREAM_EXTRA1: (ID["ATTITUDE"],),
    mavlink2.MAV_DATA_STREAM_EXTRA3: (ID["EKF_STATUS_REPORT"],),
}

#: ``sim.sr_rates_hz`` in order: the stream group each SRn_* parameter sets
ARDU_SR_GROUPS: tuple[int, ...] = (mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS,
                                   mavlink2.MAV_DATA_STREAM_POSITION, mavlink2.MAV_DATA_STREAM_EXTRA1,
                                   mavlink2.MAV_DATA_STREAM_EXTRA3)

_MIN_INTERVAL_S = 0.002  # 500 Hz


class StreamSchedule:
    """Periodic messages of one vehicle: their intervals and next due times (monotonic s)."""

    def __init__(self, cfg: SimConfig, now: float, saved_sr_hz: Mapping[int, float] | None = None) -> None:
        self.streams: dict[int, Stream] = default_streams(cfg, now)
        self.flavour = cfg.autopilot
        #: ArduPilot: stream group -> the SRn_* rate (Hz) a REQUEST_DATA_STREAM saved (the
        #: simulation hands it to the next boot: ``set_and_save_ifchanged``)
        self.saved_sr_hz: dict[int, float] = dict(saved_sr_hz or {})
        if self.flavour == "ardupilot":  # GCS_MAVLINK::initialise_message_intervals_from_streamrates
            for group, hz in zip(ARDU_SR_GROUPS, cfg.sr_rates_hz, strict=True):
                self._set_group(group, self.saved_sr_hz.get(group, hz), now)

    def _set_group(self, group: int, hz: float, now: float) -> None:
        """ArduPilot: stream group ``group``'s rate (its SRn_*) is ``hz`` (0 = off): the default and
        the current interval of each of its messages."""
        for mid in ARDU_STREAM_GROUPS.get(group, ()):
            st = self.streams.get(mid)
            if st is not None:
                st.default_interval_s = st.interval_s = 1.0 / hz if hz > 0 else 0.0
                st.next_s = now

    def next_due(self) -> float:
        """Earliest time a stream is due; inf if all are disabled."""
        due = [s.next_s for s in self.streams.values() if s.interval_s > 0]
        return min(due) if due else math.inf

    #: PX4's stream rate multiplier (``Mavlink::update_rate_mult``, :mod:`mavguide_sim.bandwidth`):
    #: every stream but HEARTBEAT comes at interval / rate_mult; 1 without a byte limit
    rate_mult: float = 1.0

    def due(self, now: float) -> list[int]:
        """Message ids due at ``now`` (one each), their next times advanced (by the interval over
        :attr:`rate_mult`, HEARTBEAT by its interval: ``MavlinkStream::update``)."""
        out = []
        for mid, st in self.streams.items():
            if st.interval_s <= 0 or st.next_s > now:
                continue
            st.next_s += st.interval_s / (1.0 if mid == ID["HEARTBEAT"] else self.rate_mult)
            if st.next_s <= now:  # fell behind (e.g. process stalled): resynchronise
                st.next_s = now + st.interval_s
            out.append(mid)
        return out

    def set_interval(self, p1: float, p2: float, now: float) -> int:
        """SET_MESSAGE_INTERVAL (param1 message id, param2 µs) -> MAV_RESULT."""
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return mavlink2.MAV_RESULT_DENIED
        stream = self.streams.get(int(p1))
        if stream is None:
            return mavlink2.MAV_RESULT_UNSUPPORTED
        us = int(p2)
        if us == 0 and self.flavour == "ardupilot" and not any(
                int(p1) in group for group in ARDU_STREAM_GROUPS.values()):
            return mavlink2.MAV_RESULT_FAILED  # no default rate: in no stream group
        if us == -1:
            stream.interval_s = 0.0
        elif us == 0:
            stream.interval_s = stream.default_interval_s
        elif us > 0:
            stream.interval_s = max(us * 1e-6, _MIN_INTERVAL_S)
        else:
            return mavlink2.MAV_RESULT_DENIED
        stream.next_s = now
        return mavlink2.MAV_RESULT_ACCEPTED

    def interval_us(self, mid: int) -> int | None:
        """GET_MESSAGE_INTERVAL: µs, −1 if off, None if we never send ``mid``."""
        stream = self.streams.get(mid)
        if stream is None:
            return None
        return int(stream.interval_s * 1e6) if stream.interval_s > 0 else -1

    def request_data_stream(self, stream_id: int, rate_hz: int, start_stop: int, now: float) -> bool:
        """ArduPilot REQUEST_DATA_STREAM; False if ignored (start_stop not 0 or 1)."""
        if start_stop not in (0, 1):
            return False
        hz = float(rate_hz) if start_stop == 1 else 0.0
        ids = list(ARDU_STREAM_GROUPS) if stream_id == mavlink2.MAV_DATA_STREAM_ALL else [stream_id]
        for group in ids:
            self._set_group(group, hz, now)
            self.saved_sr_hz[group] = hz
        return True
