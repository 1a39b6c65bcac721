"""COMMAND_LONG retries and their COMMAND_ACKs, sans I/O.

A wanted command (by key: ``"mode"``, ``"arm"``, ``"interval:32"`` ...) is sent when first
wanted and again every ``retry_s`` while it is still wanted, with MAVLink's ``confirmation``
counting the resends; once acknowledged as accepted (or in progress) the next resend waits
``accepted_grace_s`` (or the caller's ``grace_s``) for the vehicle to show the effect.
The caller decides when a command is no longer wanted (it stops calling :meth:`CommandRetry.want`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mavguide.link.codec import mavlink2
from mavguide.link.companion_stats import Emit
from mavguide.link.messages import CommandRequest

__all__ = ["ACK_OK", "CommandRetry"]

#: COMMAND_ACK results that mean "the vehicle took it".
ACK_OK = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_IN_PROGRESS)


@dataclass(slots=True)
class _Slot:
    """Retry bookkeeping of one wanted command."""

    req: CommandRequest
    next_s: float
    tries: int = 0
    result: int | None = None
    refusals: int = 0  # ACKs with a result other than ACCEPTED / IN_PROGRESS


class CommandRetry:
    """Resends of wanted commands and what their ACKs said.

    Parameters
    ----------
    emit
        Event callback: a command's result, when it changes ("accepted" / "refused").
    retry_s
        Resend interval (s) until acknowledged.
    accepted_grace_s
        Resend interval (s) after an accepting ACK.
    """

    def __init__(self, emit: Emit, retry_s: float = 1.0, accepted_grace_s: float = 3.0) -> None:
        self._emit = emit
        self.retry_s = float(retry_s)
        self.accepted_grace_s = float(accepted_grace_s)
        self._slots: dict[str, _Slot] = {}

    def want(self, key: str, req: CommandRequest, now_s: float, out: list[CommandRequest],
             grace_s: float | None = None) -> None:
        """``req`` is wanted at ``now_s`` (s): append it to ``out`` when a (re)send is due.
        ``grace_s``: the resend interval after an accepting ACK instead of the default."""
        slot = self._slots.get(key)
        if slot is None:
            slot = self._slots[key] = _Slot(req, now_s)
        if now_s >= slot.next_s:
            slot.tries += 1
            slot.next_s = now_s + (grace_s if grace_s is not None and slot.result in ACK_OK
                                   else self.retry_s)
            out.append(dataclasses.replace(req, confirmation=min(slot.tries - 1, 255)))

    def tries(self, key: str) -> int:
        """How often ``key`` was sent (0: never)."""
        slot = self._slots.get(key)
        return 0 if slot is None else slot.tries

    def due(self, key: str, now_s: float) -> bool:
        """Whether :meth:`want` of ``key`` would send at ``now_s`` (s) (True before the first send)."""
        slot = self._slots.get(key)
        return slot is None or now_s >= slot.next_s

    def result(self, key: str) -> int | None:
        """The last MAV_RESULT acknowledged for ``key`` (None: never answered)."""
        slot = self._slots.get(key)
        return None if slot is None else slot.result

    def refusals(self, key: str) -> int:
        """How many ACKs refused ``key`` (any result but ACCEPTED / IN_PROGRESS)."""
        slot = self._slots.get(key)
        return 0 if slot is None else slot.refusals

    def forget(self, key: str) -> None:
        """Start ``key`` afresh (its next :meth:`want` sends at once, ``confirmation`` 0)."""
        self._slots.pop(key, None)

    def forget_prefix(self, prefix: str) -> None:
        """:meth:`forget` every key starting with ``prefix``."""
        for key in [k for k in self._slots if k.startswith(prefix)]:
            del self._slots[key]

    def on_ack(self, command: int, result: int, now_s: float) -> list[tuple[str, CommandRequest]]:
        """A COMMAND_ACK for us (``command``, ``result``) at ``now_s`` (s): every sent slot of that
        command takes the result; returns the (key, request) pairs it accepted."""
        accepted: list[tuple[str, CommandRequest]] = []
        for key, slot in self._slots.items():
            if slot.req.command != command or slot.tries == 0:
                continue
            if result != slot.result:
                ok = result in ACK_OK
                self._emit("info" if ok else "warning",
                           f"{slot.req.label}: {'accepted' if ok else f'refused (MAV_RESULT {result})'}")
            slot.result = result
            if result not in ACK_OK:
                slot.refusals += 1
            if result in ACK_OK:
                slot.next_s = max(slot.next_s, now_s + self.accepted_grace_s)
                accepted.append((key, slot.req))
        return accepted
