"""COMMAND_LONG retries and their COMMAND_ACKs, sans I/O.

A wanted command (by key: ``"mode"``, ``"arm"``, ``"interval:32"`` ...) is sent when first
wanted and again every ``retry_s`` while it is still wanted, with MAVLink's ``confirmation``
counting the resends; once acknowledged as accepted (or in progress) the next resend waits
``accepted_grace_s`` (or the caller's ``grace_s``) for the vehicle to show the effect.
The caller decides when a command is no longer wanted (it stops calling :meth:`CommandRetry.want`).

A COMMAND_ACK names the command id and nothing else, so two requests of one id in flight
(SET_MESSAGE_INTERVAL for three streams: all id 511) cannot be told apart by their answers.
As MAVSDK's ``MavlinkCommandSender`` does (``src/mavsdk/core/mavlink_command_sender.cpp``:
``do_work`` sends a queued command only when no command "with same command ID is already
being sent", ``receive_command_ack`` gives the ACK to the one in flight), one request per
command id is in flight at a time: the others of that id wait in a queue, first wanted first
sent, and an ACK goes to the one in flight only.  A request in flight stops being so when it
is answered or its ``retry_s`` ran out (then it queues again behind the others of its id, so
one the vehicle never answers does not starve them).  An ACK of that id with none in flight
(a late one, or for a request of the daemon's previous run) is ignored and counted
(:attr:`CommandRetry.unmatched_acks`).
"""

from __future__ import annotations

import dataclasses
import math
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
    in_flight_until_s: float = -math.inf  # sent and unanswered until then (s)
    last_want_s: float = -math.inf  # the caller's last want (s): a queued slot not wanted is dropped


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
        self._in_flight: dict[int, str] = {}  # command id -> the key sent and not yet answered
        self._queues: dict[int, list[str]] = {}  # command id -> keys due, in the order they fell due
        #: COMMAND_ACKs of a command with none of ours in flight (late, or not ours)
        self.unmatched_acks = 0

    def want(self, key: str, req: CommandRequest, now_s: float, out: list[CommandRequest],
             grace_s: float | None = None) -> None:
        """``req`` is wanted at ``now_s`` (s): append it to ``out`` when a (re)send is due and no
        other request of its command id is in flight or queued before it.
        ``grace_s``: the resend interval after an accepting ACK instead of the default."""
        slot = self._slots.get(key)
        if slot is None:
            slot = self._slots[key] = _Slot(req, now_s)
        slot.req = req
        slot.last_want_s = now_s
        if now_s < slot.next_s:
            return
        queue = self._queues.setdefault(req.command, [])
        if key not in queue:
            queue.append(key)
        if not self._may_send(req.command, key, now_s):
            return  # another request of this id is in flight or was due first: wait
        queue.remove(key)
        slot.tries += 1
        slot.next_s = now_s + (grace_s if grace_s is not None and slot.result in ACK_OK
                               else self.retry_s)
        slot.in_flight_until_s = now_s + self.retry_s
        self._in_flight[req.command] = key
        out.append(dataclasses.replace(req, confirmation=min(slot.tries - 1, 255)))

    def _may_send(self, command: int, key: str, now_s: float) -> bool:
        """Whether ``key`` (due, queued for ``command``) may go now: nothing of ``command`` in
        flight, and ``key`` first among the queued requests still wanted."""
        owner = self._in_flight.get(command)
        if owner is not None:
            slot = self._slots.get(owner)
            if slot is not None and now_s < slot.in_flight_until_s:
                return False
            del self._in_flight[command]  # unanswered for retry_s: no longer in flight
        queue = self._queues[command]
        # a queued request the caller stopped wanting (no want for a retry period) leaves the queue
        queue[:] = [k for k in queue if k == key or (k in self._slots
                                                     and now_s - self._slots[k].last_want_s <= self.retry_s)]
        return queue[0] == key

    def in_flight(self, command: int) -> str | None:
        """The key of the request of ``command`` sent and not yet answered (None: none)."""
        return self._in_flight.get(command)

    def tries(self, key: str) -> int:
        """How often ``key`` was sent (0: never)."""
        slot = self._slots.get(key)
        return 0 if slot is None else slot.tries

    def due(self, key: str, now_s: float) -> bool:
        """Whether a (re)send of ``key`` is due at ``now_s`` (s) (True before the first send);
        it may still wait behind another request of its command id."""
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
        slot = self._slots.pop(key, None)
        if slot is None:
            return
        queue = self._queues.get(slot.req.command, [])
        if key in queue:
            queue.remove(key)
        if self._in_flight.get(slot.req.command) == key:
            del self._in_flight[slot.req.command]

    def forget_prefix(self, prefix: str) -> None:
        """:meth:`forget` every key starting with ``prefix``."""
        for key in [k for k in self._slots if k.startswith(prefix)]:
            self.forget(key)

    def on_ack(self, command: int, result: int, now_s: float) -> list[tuple[str, CommandRequest]]:
        """A COMMAND_ACK for us (``command``, ``result``) at ``now_s`` (s): the request of that
        command in flight takes the result (IN_PROGRESS keeps it in flight); returns the
        (key, request) it accepted ([] when refused or when none was in flight)."""
        key = self._in_flight.get(command)
        slot = None if key is None else self._slots.get(key)
        if key is None or slot is None:
            self.unmatched_acks += 1
            return []
        if result != mavlink2.MAV_RESULT_IN_PROGRESS:
            del self._in_flight[command]
            slot.in_flight_until_s = -math.inf
        ok = result in ACK_OK
        if result != slot.result:
            self._emit("info" if ok else "warning",
                       f"{slot.req.label}: {'accepted' if ok else f'refused (MAV_RESULT {result})'}")
        slot.result = result
        if not ok:
            slot.refusals += 1
            return []
        slot.next_s = max(slot.next_s, now_s + self.accepted_grace_s)
        return [(key, slot.req)]
