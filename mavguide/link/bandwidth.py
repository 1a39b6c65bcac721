"""Telemetry rates that fit the link, sans I/O.

A serial line (a TELEM port, a SiK radio, a radio bridged to UDP) at ``baud`` carries
``baud / 10`` bytes/s each way (8N1).  What the vehicle then sends:

- PX4 budgets half of it, ``baud / 20`` (``src/modules/mavlink/mavlink_main.cpp``: MAV_x_RATE 0
  means ``_datarate = _baudrate / 20``), and once its streams exceed that it scales *every*
  stream down by one factor (``Mavlink::update_rate_mult``), our requested ones included: a
  SET_MESSAGE_INTERVAL is acknowledged and the stream still comes slower.
- ArduPilot sends a due message only when the port has room for it (``HAVE_PAYLOAD_SPACE``,
  ``libraries/GCS_MAVLink/GCS.h``): past ``baud / 10`` every stream comes late and slower.

So the daemon asks for rates that fit: :func:`fit_streams` keeps the wanted streams within
:data:`STREAM_SHARE` of what the vehicle sends on the link (the rest is its own heartbeat,
status, GPS and whatever else it streams), scaling the fast streams (position, attitude,
ODOMETRY) down by one factor and leaving the slow status ones alone, and says so once when it
had to (the messages, their bytes/s, the budget).  ``service.link_baud`` (or ``--serial``'s
baud) is the line's rate; unknown (UDP to a networked autopilot): nothing is fitted.

Frame sizes are MAVLink 2's: the payload with its extensions plus 12 bytes (10 header, 2 CRC;
unsigned), as PX4 budgets them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from mavguide.link.codec import mavlink2
from mavguide.link.messages import Autopilot
from mavguide.link.stream_watch import STATUS_RATE_HZ, WantedStream

__all__ = ["FRAME_OVERHEAD_BYTES", "STREAM_SHARE", "Fit", "fit_streams", "frame_bytes", "vehicle_budget_b_s"]

#: MAVLink 2 header (10) + CRC (2), unsigned
FRAME_OVERHEAD_BYTES = 12
#: the share of the vehicle's send budget on the link the daemon's streams may take
STREAM_SHARE = 0.6


def frame_bytes(message_id: int) -> int:
    """MAVLink 2 frame length (bytes) of ``message_id``: payload with extensions + 12.

    >>> frame_bytes(mavlink2.MAVLINK_MSG_ID_ATTITUDE)
    40
    """
    return int(mavlink2.mavlink_map[int(message_id)].unpacker.size) + FRAME_OVERHEAD_BYTES


def vehicle_budget_b_s(baud: int, autopilot: Autopilot) -> float:
    """What the vehicle sends at most on a ``baud`` serial line (bytes/s): PX4 ``baud / 20``
    (its default data rate), ArduPilot the whole line, ``baud / 10``."""
    return baud / 20.0 if autopilot is Autopilot.PX4 else baud / 10.0


@dataclass(frozen=True, slots=True)
class Fit:
    """The streams to ask for on a link: ``streams`` (rates fitted), ``needed_b_s`` what the
    wanted rates need (bytes/s), ``budget_b_s`` what they may take, ``scale`` the factor the fast
    streams were multiplied by (1: unchanged), ``warning`` what to say once ("" when they fit)."""

    streams: tuple[WantedStream, ...]
    needed_b_s: float
    budget_b_s: float
    scale: float = 1.0
    warning: str = ""


def fit_streams(streams: Sequence[WantedStream], baud: int | None, autopilot: Autopilot,
                state_timeout_s: float | None = None) -> Fit:
    """``streams`` at rates that fit a ``baud`` serial line to ``autopilot`` (None: not known,
    nothing fitted).  The streams faster than the status rate share one scale factor; the warning
    also says when the position stream would then come less often than twice per
    ``state_timeout_s`` (s), the daemon's freshness limit.

    Examples
    --------
    >>> from mavguide.link.stream_watch import wanted_streams
    >>> fit = fit_streams(wanted_streams(Autopilot.PX4, 50.0), 57600, Autopilot.PX4)
    >>> round(fit.needed_b_s), round(fit.budget_b_s), round(fit.scale, 2)
    (6586, 1728, 0.25)
    >>> [(s.name, round(s.rate_hz, 1)) for s in fit.streams][:3]
    [('LOCAL_POSITION_NED', 12.3), ('ATTITUDE', 12.3), ('ODOMETRY', 2.5)]
    """
    streams = tuple(streams)
    needed = sum(frame_bytes(s.message_id) * s.rate_hz for s in streams)
    if baud is None or baud <= 0:
        return Fit(streams, needed, float("inf"))
    budget = STREAM_SHARE * vehicle_budget_b_s(baud, autopilot)
    if needed <= budget:
        return Fit(streams, needed, budget)
    fast = [s for s in streams if s.rate_hz > STATUS_RATE_HZ]
    fixed = needed - sum(frame_bytes(s.message_id) * s.rate_hz for s in fast)
    fast_b_s = needed - fixed
    scale = max(budget - fixed, 0.0) / fast_b_s if fast_b_s > 0 else 1.0
    fitted = tuple(dataclasses.replace(s, rate_hz=s.rate_hz * scale) if s.rate_hz > STATUS_RATE_HZ else s
                   for s in streams)
    who = ("PX4 sends at most baud/20 and scales every stream down past it" if autopilot is Autopilot.PX4
           else "ArduPilot sends a message only when the port has room")
    asked = ", ".join(f"{s.name} {s.rate_hz:g} Hz ({frame_bytes(s.message_id) * s.rate_hz:.0f} B/s)"
                      for s in fast)
    fast_ids = {s.message_id for s in fast}
    got = ", ".join(f"{s.name} {s.rate_hz:.1f} Hz" for s in fitted if s.message_id in fast_ids)
    text = (f"the serial link at {baud} baud carries {baud / 10:.0f} B/s each way and {who}: {asked} "
            f"and the status streams need {needed:.0f} B/s, more than the {budget:.0f} B/s "
            f"({STREAM_SHARE:.0%} of the vehicle's {vehicle_budget_b_s(baud, autopilot):.0f} B/s) kept for "
            f"them; requesting {got}")
    pos = next((s for s in fitted if s.message_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED), None)
    if pos is not None and state_timeout_s is not None and pos.rate_hz * state_timeout_s < 2.0:
        text += (f"; LOCAL_POSITION_NED at {pos.rate_hz:.1f} Hz comes less than twice per "
                 f"service.state_timeout_s ({state_timeout_s:g} s): expect stale-state holds; a faster "
                 "link (baud) is the fix")
    return Fit(fitted, needed, budget, scale, text)
