"""What the vehicle says and what it is, sans I/O: STATUSTEXT and AUTOPILOT_VERSION.

- STATUSTEXT: a text longer than 50 characters arrives in 50-character chunks sharing one
  ``id`` with ``chunk_seq`` 0, 1, … (PX4 ``streams/STATUSTEXT.hpp``: ``id`` counts from 0, a
  chunk shorter than 50 characters ends the text); :class:`StatusTexts` joins them and keeps
  the recent ones with their arrival time, so a refusal can quote the vehicle's own reason
  (PX4: "Arming denied: Resolve system health failures first"; ArduCopter: "PreArm: …").
- AUTOPILOT_VERSION ``flight_sw_version``: major << 24 | minor << 16 | patch << 8 | type.
  :func:`body_ned_is_yaw_only` says whether MAV_FRAME_BODY_NED velocity setpoints are rotated by
  the yaw alone on that firmware: PX4 v1.12.0 rotated them by the full attitude (a forward
  command on a pitched vehicle descends) until PR #17958 "mavlink: fix offboard velocity input"
  (21 Jul 2021, backported to 1.12 as #17963); v1.11 and earlier and later releases rotate by
  yaw (``mavlink_receiver.cpp`` ``handle_message_set_position_target_local_ned``); ArduCopter
  always by yaw (``GCS_MAVLink_Copter.cpp`` ``rotate_body_frame_to_NE``).
- ArduPilot's boot banner (:func:`is_boot_banner`): ``AP_Vehicle::setup`` ends with
  ``GCS_SEND_TEXT(MAV_SEVERITY_INFO, "ArduPilot Ready")``, and while it initialises
  ``AP_Vehicle::scheduler_delay_callback`` sends "Initialising ArduPilot" every 5 s
  (``libraries/AP_Vehicle/AP_Vehicle.cpp``): from a vehicle that was already up, a reboot.

>>> version_of(1 << 24 | 12 << 16 | 0 << 8 | 255)
(1, 12, 0)
>>> body_ned_is_yaw_only("px4", (1, 12, 0)), body_ned_is_yaw_only("px4", (1, 14, 3))
(False, True)
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["ARDUPILOT_BOOT_TEXTS", "STATUSTEXT_CHUNK", "StatusTexts", "Text", "body_ned_is_yaw_only",
           "is_boot_banner", "version_of"]

#: STATUSTEXT.text length (characters): a full chunk means more follow
STATUSTEXT_CHUNK = 50
#: ArduPilot's STATUSTEXTs of a boot (``AP_Vehicle.cpp``: ``setup``, ``scheduler_delay_callback``)
ARDUPILOT_BOOT_TEXTS = ("ArduPilot Ready", "Initialising ArduPilot")
#: PX4 versions with the full-attitude BODY_NED rotation: [from, to)
_PX4_FULL_ATTITUDE = ((1, 12, 0), (1, 12, 1))


@dataclass(frozen=True, slots=True)
class Text:
    """One whole STATUSTEXT: arrival time (s, loop clock) of its last chunk, MAV_SEVERITY, text."""

    t_s: float
    severity: int
    text: str


class StatusTexts:
    """The vehicle's recent STATUSTEXTs, chunks joined (``keep`` newest whole texts)."""

    def __init__(self, keep: int = 20) -> None:
        self.recent: collections.deque[Text] = collections.deque(maxlen=keep)
        self._partial: tuple[int, int, float, str] | None = None  # id, severity, t, text so far

    def handle(self, msg: Any, now_s: float) -> Text | None:
        """Take one STATUSTEXT received at ``now_s`` (s); returns the text it completes, if any."""
        raw = msg.text
        text = raw.decode(errors="replace") if isinstance(raw, bytes | bytearray) else str(raw)
        text = text.split("\0", 1)[0]
        tid, seq, sev = int(getattr(msg, "id", 0)), int(getattr(msg, "chunk_seq", 0)), int(msg.severity)
        done: Text | None = None
        if self._partial is not None and (self._partial[0] != tid or seq == 0):
            done = self._finish()  # a new text began: the unfinished one ends as it is
        if self._partial is None:
            self._partial = (tid, sev, now_s, text)
        else:
            self._partial = (tid, self._partial[1], now_s, self._partial[3] + text)
        if len(text) < STATUSTEXT_CHUNK:
            done = self._finish()
        return done

    def _finish(self) -> Text | None:
        if self._partial is None:
            return None
        _tid, sev, t, text = self._partial
        self._partial = None
        out = Text(t, sev, text)
        self.recent.append(out)
        return out

    def since(self, t_s: float, max_severity: int = 7) -> list[Text]:
        """Texts that arrived at or after ``t_s`` (s) with severity ≤ ``max_severity`` (0 is
        EMERGENCY, 4 WARNING, 6 INFO)."""
        return [x for x in self.recent if x.t_s >= t_s and x.severity <= max_severity]


def is_boot_banner(autopilot: Literal["px4", "ardupilot"], text: str) -> bool:
    """Whether ``text`` is one ArduPilot sends only while it boots (:data:`ARDUPILOT_BOOT_TEXTS`);
    PX4 has none on MAVLink (its boot log goes to the console).

    >>> is_boot_banner("ardupilot", "ArduPilot Ready"), is_boot_banner("ardupilot", "PreArm: RC not found")
    (True, False)
    """
    return autopilot == "ardupilot" and text.strip() in ARDUPILOT_BOOT_TEXTS


def version_of(flight_sw_version: int) -> tuple[int, int, int]:
    """(major, minor, patch) of AUTOPILOT_VERSION.flight_sw_version."""
    v = int(flight_sw_version)
    return (v >> 24 & 0xFF, v >> 16 & 0xFF, v >> 8 & 0xFF)


def body_ned_is_yaw_only(autopilot: Literal["px4", "ardupilot"], version: tuple[int, int, int]) -> bool:
    """Whether BODY_NED velocity setpoints are rotated by the yaw alone on this firmware."""
    if autopilot == "ardupilot":
        return True
    lo, hi = _PX4_FULL_ATTITUDE
    return not lo <= tuple(version) < hi
