"""Telemetry acceptance, sans I/O: which LOCAL_POSITION_NED and ATTITUDE samples may be used.

A sample is used only when

- every field the daemon reads is finite and within what a real vehicle can report
  (:data:`PLAUSIBLE_ABS`);
- its ``time_boot_ms`` is newer than the last accepted sample of its stream (an older one is
  handed to the reboot detector; an equal one is a duplicate or a replay);
- its ``time_boot_ms`` is not ahead of the stream's vehicle-clock mapping
  (:class:`~mavguide.control.estimation.VehicleClock`: the vehicle's time on the loop clock by
  the fastest arrival seen) by more than ``ahead_max_s``: a sample cannot arrive sooner than the
  fastest path allows, so a forged or corrupt timestamp from the future is ignored instead of
  making every genuine sample after it look old.  The link getting faster is the one genuine way
  to look ahead: :data:`REMAP_SAMPLES` samples in a row, increasing and agreeing among themselves
  (their arrival minus vehicle time within ``ahead_max_s``), move the mapping.

Everything else is counted in :class:`~mavguide.link.companion_stats.CompanionStats` and
ignored.  Freshness is judged on the mapped sample time (when it would have arrived over the
fastest path), not on the arrival: a burst of queued old samples is as old as its samples.
"""

from __future__ import annotations

import enum
import functools
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from mavguide.control.estimation import VehicleClock
from mavguide.link.codec import mavlink2
from mavguide.link.companion_stats import CompanionStats, Emit

__all__ = ["ATT_FIELDS", "LPN_FIELDS", "PLAUSIBLE_ABS", "REMAP_SAMPLES", "SampleGate", "Stream", "Verdict"]

#: Samples in a row ahead of the vehicle-clock mapping, increasing and consistent among
#: themselves, that move the mapping (the link got faster) instead of being ignored.
REMAP_SAMPLES = 5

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


@functools.cache
def _getter(fields: tuple[str, ...]) -> operator.attrgetter[Any]:
    """The fields of a message as a tuple, in one call (at least two fields)."""
    return operator.attrgetter(*fields)


class Verdict(enum.Enum):
    """What :meth:`SampleGate.accept` made of one sample."""

    ACCEPTED = "accepted"
    NONFINITE = "nonfinite"
    IMPLAUSIBLE = "implausible"
    AHEAD = "ahead"          # time_boot_ms ahead of the vehicle-clock mapping (from the future)
    OLDER = "older"          # time_boot_ms before the last accepted sample's
    DUPLICATE = "duplicate"  # time_boot_ms equal to the last accepted sample's


@dataclass(slots=True)
class Stream:
    """The last accepted sample of one telemetry stream and its vehicle-clock mapping.

    ``rx_s``: its arrival (s, loop clock; −inf before any); ``boot_ms``: its ``time_boot_ms``
    (−1 before any); ``values``: the used fields in :data:`LPN_FIELDS` / :data:`ATT_FIELDS`
    order; ``clock``: the stream's ``time_boot_ms`` on the loop clock, from its accepted samples.
    """

    name: str
    message_id: int
    fields: tuple[str, ...]
    rx_s: float = -math.inf
    boot_ms: int = -1
    values: tuple[float, ...] = ()
    clock: VehicleClock = field(default_factory=VehicleClock)
    #: the run of samples ahead of the mapping: (time_boot_ms, arrival s)
    ahead_run: list[tuple[int, float]] = field(default_factory=list)

    @property
    def t_s(self) -> float:
        """When the last accepted sample would have arrived over the fastest path seen (s, loop
        clock): its ``time_boot_ms`` mapped (−inf before any)."""
        if self.boot_ms < 0:
            return -math.inf
        t = self.clock.local(self.boot_ms / 1000.0)
        return t if math.isfinite(t) else self.rx_s

    def forget(self) -> None:
        """A new time base (a reboot): the next sample is accepted afresh, the clock mapped anew."""
        self.rx_s, self.boot_ms, self.values = -math.inf, -1, ()
        self.clock = VehicleClock()
        self.ahead_run.clear()


class SampleGate:
    """The two telemetry streams the state is built from, and the rules that admit a sample.

    Parameters
    ----------
    stats
        Counter sheet: ``nonfinite``, ``implausible``, ``time_ahead``, ``time_backwards``,
        ``duplicate``, ``local_position``, ``attitude``.
    emit
        Event callback (the first implausible and the first ahead sample are logged once).
    ahead_max_s
        A sample whose ``time_boot_ms`` maps more than this (s) after its arrival is ignored
        (``service.time_ahead_max_s``).
    """

    def __init__(self, stats: CompanionStats, emit: Emit, ahead_max_s: float = 0.1) -> None:
        self.stats = stats
        self._emit = emit
        self.ahead_max_s = float(ahead_max_s)
        self.position = Stream("LOCAL_POSITION_NED", mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, LPN_FIELDS)
        self.attitude = Stream("ATTITUDE", mavlink2.MAVLINK_MSG_ID_ATTITUDE, ATT_FIELDS)

    @property
    def streams(self) -> tuple[Stream, Stream]:
        """(LOCAL_POSITION_NED, ATTITUDE)."""
        return self.position, self.attitude

    def accept(self, stream: Stream, msg: Any, now_s: float) -> Verdict:
        """Judge one decoded sample of ``stream`` received at ``now_s`` (s); store it when accepted."""
        fields = stream.fields
        try:  # every used field read once (:func:`~mavguide.link.codec.all_finite`'s rule)
            values = tuple(map(float, _getter(fields)(msg)))
        except (TypeError, ValueError, AttributeError):
            values = (math.nan,)
        if not all(map(math.isfinite, values)):
            self.stats.nonfinite += 1
            return Verdict.NONFINITE
        if self._implausible(stream, values, fields):
            return Verdict.IMPLAUSIBLE
        boot_ms = int(msg.time_boot_ms)
        if boot_ms < stream.boot_ms:
            self.stats.time_backwards += 1
            return Verdict.OLDER
        if boot_ms == stream.boot_ms:  # a duplicate or a replay: never refreshes freshness
            self.stats.duplicate += 1
            return Verdict.DUPLICATE
        if self._ahead(stream, boot_ms, now_s):
            return Verdict.AHEAD
        stream.ahead_run.clear()
        stream.clock.observe(boot_ms / 1000.0, now_s)
        stream.rx_s, stream.boot_ms = now_s, boot_ms
        stream.values = values
        if stream is self.position:
            self.stats.local_position += 1
        else:
            self.stats.attitude += 1
        return Verdict.ACCEPTED

    def _ahead(self, stream: Stream, boot_ms: int, now_s: float) -> bool:
        """Whether a sample newer than the last accepted one is ahead of the stream's mapping (and
        ignored); :data:`REMAP_SAMPLES` consistent ones in a row move the mapping instead."""
        t_map = stream.clock.local(boot_ms / 1000.0)
        if not math.isfinite(t_map) or t_map - now_s <= self.ahead_max_s:
            return False
        run = stream.ahead_run
        lag_s = now_s - boot_ms / 1000.0  # arrival minus vehicle time
        if run and (boot_ms <= run[-1][0]
                    or abs(lag_s - (run[-1][1] - run[-1][0] / 1000.0)) > self.ahead_max_s):
            run.clear()  # not one new time base: a forged or corrupt sample among genuine ones
        run.append((boot_ms, now_s))
        if len(run) >= REMAP_SAMPLES:
            lead_s = t_map - now_s
            stream.clock = VehicleClock()
            for ms, rx in run[:-1]:
                stream.clock.observe(ms / 1000.0, rx)
            self._emit("warning", f"{stream.name}: {len(run)} samples in a row {lead_s:.2f} s ahead of the "
                                  "vehicle-clock mapping: the link got faster; mapping moved")
            return False
        self.stats.time_ahead += 1
        if self.stats.time_ahead == 1:  # once: the counter in summary.json has the rest
            self._emit("warning", f"{stream.name} with time_boot_ms {boot_ms} ignored: {t_map - now_s:.2f} s "
                                  "ahead of the vehicle's clock as mapped from the fastest arrival "
                                  "(a forged or corrupt timestamp; counted in companion.time_ahead)")
        return True

    def _implausible(self, stream: Stream, values: tuple[float, ...], fields: Sequence[str]) -> bool:
        wild = [(f, v) for f, v in zip(fields, values, strict=True) if abs(v) > PLAUSIBLE_ABS[f]]
        if not wild:
            return False
        self.stats.implausible += 1
        if self.stats.implausible == 1:  # once: the counter in summary.json has the rest
            f, v = wild[0]
            self._emit("warning", f"{stream.name} with {f} = {v:.3g} "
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
    def oldest_t_s(self) -> float:
        """Mapped time (:attr:`Stream.t_s`, s) of the older of the two last accepted samples (−inf
        before both)."""
        return min(self.position.t_s, self.attitude.t_s)

    def age_s(self, now_s: float) -> float:
        """Age (s) at ``now_s`` of the older of the two last accepted samples, by their mapped
        times (a sample that queued is as old as it is, not as old as its arrival)."""
        return now_s - self.oldest_t_s
