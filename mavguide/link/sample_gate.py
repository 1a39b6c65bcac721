"""Telemetry acceptance, sans I/O: which LOCAL_POSITION_NED and ATTITUDE samples may be used.

A sample is used only when every field the daemon reads is finite and within what a real
vehicle can report (:data:`PLAUSIBLE_ABS`), and its ``time_boot_ms`` is newer than the last
accepted sample of its stream (an older one is handed to the reboot detector; an equal one is a
duplicate or a replay and never refreshes freshness).  Everything else is counted in
:class:`~mavguide.link.companion_stats.CompanionStats` and ignored.  Freshness is the age of the
older of the two streams' last accepted samples.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mavguide.link.codec import all_finite, mavlink2
from mavguide.link.companion_stats import CompanionStats, Emit

__all__ = ["ATT_FIELDS", "LPN_FIELDS", "PLAUSIBLE_ABS", "SampleGate", "Stream", "Verdict"]

#: LOCAL_POSITION_NED fields used (m, m/s, NED).
LPN_FIELDS = ("x", "y", "z", "vx", "vy", "vz")
#: ATTITUDE fields used (rad, rad/s, FRD to NED).
ATT_FIELDS = ("roll", "pitch", "yaw", "yawspeed")
#: Largest |value| a real vehicle can report, per used field: beyond it a finite value is corrupt
#: (a bad frame whose CRC happened to match, a broken bridge, a spoof) and is never used.
#: Position: 100 km from the estimator's origin; velocity: 100 m/s (no multicopter); angles: 2π
#: (ATTITUDE gives roll, yaw in [−π, π] and pitch in [−π/2, π/2]; 2π also admits a yaw in
#: [0, 2π)); yaw rate: 35 rad/s, the ±2000 °/s full scale PX4 and ArduPilot configure their gyros
#: to (e.g. PX4 ``ICM42688P`` driver ``GYRO_RANGE`` 2000 dps), so no gyro reports more.
PLAUSIBLE_ABS = {"x": 1e5, "y": 1e5, "z": 1e5, "vx": 100.0, "vy": 100.0, "vz": 100.0,
                 "roll": 2 * math.pi, "pitch": 2 * math.pi, "yaw": 2 * math.pi, "yawspeed": 35.0}


class Verdict(enum.Enum):
    """What :meth:`SampleGate.accept` made of one sample."""

    ACCEPTED = "accepted"
    NONFINITE = "nonfinite"
    IMPLAUSIBLE = "implausible"
    OLDER = "older"          # time_boot_ms before the last accepted sample's
    DUPLICATE = "duplicate"  # time_boot_ms equal to the last accepted sample's


@dataclass(slots=True)
class Stream:
    """The last accepted sample of one telemetry stream.

    ``rx_s``: its arrival (s, loop clock; −inf before any); ``boot_ms``: its ``time_boot_ms``
    (−1 before any); ``values``: the used fields in :data:`LPN_FIELDS` / :data:`ATT_FIELDS` order.
    """

    name: str
    message_id: int
    fields: tuple[str, ...]
    rx_s: float = -math.inf
    boot_ms: int = -1
    values: tuple[float, ...] = ()

    def forget(self) -> None:
        """A new time base (a reboot): the next sample is accepted afresh."""
        self.rx_s, self.boot_ms, self.values = -math.inf, -1, ()


class SampleGate:
    """The two telemetry streams the state is built from, and the rules that admit a sample.

    Parameters
    ----------
    stats
        Counter sheet: ``nonfinite``, ``implausible``, ``time_backwards``, ``duplicate``,
        ``local_position``, ``attitude``.
    emit
        Event callback (the first implausible sample is logged once).
    """

    def __init__(self, stats: CompanionStats, emit: Emit) -> None:
        self.stats = stats
        self._emit = emit
        self.position = Stream("LOCAL_POSITION_NED", mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, LPN_FIELDS)
        self.attitude = Stream("ATTITUDE", mavlink2.MAVLINK_MSG_ID_ATTITUDE, ATT_FIELDS)

    @property
    def streams(self) -> tuple[Stream, Stream]:
        """(LOCAL_POSITION_NED, ATTITUDE)."""
        return self.position, self.attitude

    def accept(self, stream: Stream, msg: Any, now_s: float) -> Verdict:
        """Judge one decoded sample of ``stream`` received at ``now_s`` (s); store it when accepted."""
        fields = stream.fields
        if not all_finite(msg, fields):
            self.stats.nonfinite += 1
            return Verdict.NONFINITE
        if self._implausible(stream, msg, fields):
            return Verdict.IMPLAUSIBLE
        boot_ms = int(msg.time_boot_ms)
        if boot_ms < stream.boot_ms:
            self.stats.time_backwards += 1
            return Verdict.OLDER
        if boot_ms == stream.boot_ms:  # a duplicate or a replay: never refreshes freshness
            self.stats.duplicate += 1
            return Verdict.DUPLICATE
        stream.rx_s, stream.boot_ms = now_s, boot_ms
        stream.values = tuple(float(getattr(msg, f)) for f in fields)
        if stream is self.position:
            self.stats.local_position += 1
        else:
            self.stats.attitude += 1
        return Verdict.ACCEPTED

    def _implausible(self, stream: Stream, msg: Any, fields: Sequence[str]) -> bool:
        wild = [f for f in fields if abs(float(getattr(msg, f))) > PLAUSIBLE_ABS[f]]
        if not wild:
            return False
        self.stats.implausible += 1
        if self.stats.implausible == 1:  # once: the counter in summary.json has the rest
            f = wild[0]
            self._emit("warning", f"{stream.name} with {f} = {float(getattr(msg, f)):.3g} "
                                  f"(|{f}| > {PLAUSIBLE_ABS[f]:g}) ignored: a real vehicle cannot "
                                  "report that (counted in companion.implausible)")
        return True

    def forget(self) -> None:
        """A new time base (a reboot): forget both streams."""
        self.position.forget()
        self.attitude.forget()

    @property
    def has_state(self) -> bool:
        """Both streams have an accepted sample."""
        return bool(self.position.values) and bool(self.attitude.values)

    @property
    def newest_rx_s(self) -> float:
        """Arrival (s) of the newer of the two last accepted samples (−inf before any)."""
        return max(self.position.rx_s, self.attitude.rx_s)

    @property
    def oldest_rx_s(self) -> float:
        """Arrival (s) of the older of the two last accepted samples (−inf before both)."""
        return min(self.position.rx_s, self.attitude.rx_s)

    def age_s(self, now_s: float) -> float:
        """Age (s) of the older of the two last accepted samples at ``now_s``."""
        return now_s - self.oldest_rx_s
