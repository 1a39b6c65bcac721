"""The counters the companion's pieces share, and the event callback they report through.

:class:`CompanionStats` is one counter sheet (``summary.json``'s ``companion``): each piece of
the companion (:mod:`~mavguide.link.sample_gate`, :mod:`~mavguide.link.estimate_monitor`,
:mod:`~mavguide.link.reboot_detector`, :mod:`~mavguide.link.stream_watch`) counts what it ignored
or detected on it.  :data:`Emit` is how a piece reports a log line once: ``emit(level, text)``;
the :class:`~mavguide.link.companion.Companion` collects them into its tick's events.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["CompanionStats", "Emit"]

#: ``emit(level, text)``: one log line ("info" / "warning") for the tick's events.
Emit = Callable[[str, str], None]


@dataclass(slots=True)
class CompanionStats:
    """Counters of accepted and ignored input (all ignored input is counted, never used)."""

    heartbeats: int = 0
    local_position: int = 0
    attitude: int = 0
    acks: int = 0
    foreign: int = 0          # wrong system id or component
    nonfinite: int = 0        # NaN/inf in a used field
    implausible: int = 0      # a finite used field beyond what a vehicle can report (PLAUSIBLE_ABS)
    time_ahead: int = 0       # time_boot_ms ahead of the vehicle-clock mapping (from the future)
    time_backwards: int = 0   # time_boot_ms older than the last accepted sample
    duplicate: int = 0        # time_boot_ms equal to the last accepted sample (duplicate / replay)
    reboots: int = 0          # vehicle reboots detected (time_boot_ms restarted)
    estimator_resets: int = 0  # flagged resets: path re-anchored
    glitches: int = 0         # position jumps without a reset flag: held
    heading_resets: int = 0   # ATTITUDE heading steps not explained by its yawspeed: held, then resumed
    bad_estimate: int = 0     # estimator status messages flagging a bad estimate
    rate_reasserts: int = 0   # SET_MESSAGE_INTERVAL sent again because a stream's rate dropped
    unmatched_acks: int = 0   # COMMAND_ACKs for us with no request of that command in flight (late)
    other: int = 0            # messages of types the companion does not use
    yaw_rate_clipped: int = 0  # setpoints whose |yaw rate| was clipped below π rad/s (counted by the loop)

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (summary.json)."""
        return {k: int(getattr(self, k)) for k in self.__slots__}  # type: ignore[attr-defined]
