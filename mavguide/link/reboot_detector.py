"""Vehicle reboot detection from telemetry timestamps, sans I/O.

A reboot restarts ``time_boot_ms``.  One older sample is not enough (a replayed or reordered
frame is older too): a stream's samples jumped back by more than ``backjump_s`` on
:data:`REBOOT_SAMPLES` samples in a row that increase among themselves (a new time base), with a
HEARTBEAT since the first of them (the vehicle is there), is a reboot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["REBOOT_SAMPLES", "RebootDetector"]

#: Consecutive, increasing samples with time_boot_ms jumped back that (with a heartbeat since
#: the first of them) mean a reboot, not a replayed or reordered frame.
REBOOT_SAMPLES = 3


@dataclass(slots=True)
class _Run:
    boot_ms: list[int] = field(default_factory=list)
    heartbeats: int = 0  # the heartbeat count when the run began


class RebootDetector:
    """Per stream, the run of samples whose ``time_boot_ms`` jumped back.

    Parameters
    ----------
    backjump_s
        Smallest jump back (s) that counts toward a reboot (``service.reboot_backjump_s``).
    """

    def __init__(self, backjump_s: float) -> None:
        self.backjump_s = float(backjump_s)
        self._runs: dict[str, _Run] = {}

    def older(self, stream: str, last_ms: int, boot_ms: int, heartbeats: int) -> bool:
        """A sample of ``stream`` with ``boot_ms`` older than the last accepted one (``last_ms``),
        ``heartbeats`` vehicle heartbeats heard so far; True: the vehicle rebooted."""
        run = self._runs.setdefault(stream, _Run())
        if last_ms - boot_ms < self.backjump_s * 1000.0:
            run.boot_ms.clear()  # a reordered or replayed frame, not a restart of the clock
            return False
        if run.boot_ms and boot_ms <= run.boot_ms[-1]:
            run.boot_ms.clear()
        if not run.boot_ms:
            run.heartbeats = heartbeats
        run.boot_ms.append(boot_ms)
        return len(run.boot_ms) >= REBOOT_SAMPLES and heartbeats > run.heartbeats

    def newer(self, stream: str) -> None:
        """A sample of ``stream`` not older than the last accepted one: the run is broken."""
        run = self._runs.get(stream)
        if run is not None:
            run.boot_ms.clear()

    def reset(self) -> None:
        """A new time base: forget every run."""
        self._runs.clear()
