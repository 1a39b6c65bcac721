"""What the ground station shows of the companion: STATUSTEXT, NAMED_VALUE_FLOAT.  Pure, sans-I/O.

- :class:`StatusText` turns an event (engage, a refusal, a failsafe and its cause) into
  STATUSTEXT messages: MAVLink 2 texts longer than the 50-character field are split into chunks
  with one non-zero ``id`` and ``chunk_seq`` 0, 1, … (common.xml STATUSTEXT: "the last chunk is
  terminated by a NUL"; pymavlink pads the field with NULs, so a chunk shorter than 50
  characters ends the text); a text that fits in one message is sent with ``id`` 0.  Severity
  per MAV_SEVERITY (RFC-5424): EMERGENCY 0 … DEBUG 7.
- :class:`NamedValues` sends NAMED_VALUE_FLOAT (name ≤ 10 characters) at a low rate: solve
  time, horizon N, tracking error and path progress, so MAVProxy's ``graph`` and
  QGroundControl's MAVLink inspector plot them.

Severities used by the daemon (``SEVERITY``): engage and the end of the path NOTICE (5), a
parameter change INFO (6), a refused parameter, mission or engage WARNING (4), a failsafe the
daemon answers by holding (stale state, a jump, an estimator flag, a slowed link) WARNING (4),
one that ends the flight (pilot takeover, link lost, vehicle reboot) CRITICAL (2).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from mavguide.link.codec import mavlink2

__all__ = ["SEVERITY", "STATUSTEXT_LEN", "NamedValues", "StatusText", "ascii_text", "severity_of_event"]

STATUSTEXT_LEN = 50  # common.xml STATUSTEXT.text: char[50]
MAX_CHUNKS = 6       # the longest text sent: 299 characters (the rest is cut with "...")
NAMED_VALUE_LEN = 10  # NAMED_VALUE_FLOAT.name: char[10]

#: MAV_SEVERITY of each kind of event (module docstring)
SEVERITY = {
    "engage": mavlink2.MAV_SEVERITY_NOTICE,
    "finished": mavlink2.MAV_SEVERITY_NOTICE,
    "param": mavlink2.MAV_SEVERITY_INFO,
    "refused": mavlink2.MAV_SEVERITY_WARNING,
    "failsafe": mavlink2.MAV_SEVERITY_WARNING,
    "ended": mavlink2.MAV_SEVERITY_CRITICAL,
    "info": mavlink2.MAV_SEVERITY_INFO,
}


def severity_of_event(level: str, text: str) -> int | None:
    """The STATUSTEXT severity of one of the companion's log events (``level`` the log level
    name it was logged at), or None when the event is not for the ground station (the debug
    chatter).  Warnings are failsafes (WARNING), errors the ones that end the flight (CRITICAL);
    the engage and the end of the path are NOTICEs."""
    if level == "error" or level == "critical":
        return SEVERITY["ended"]
    if level == "warning":
        return SEVERITY["failsafe"]
    if level == "info" and ("engaged" in text or "end of trajectory" in text):
        return SEVERITY["engage"]
    return None


class StatusText:
    """STATUSTEXT builder; ``prefix`` names the sender in every text (``"mavguide: "``)."""

    def __init__(self, prefix: str = "mavguide: ") -> None:
        self.prefix = prefix
        self._next_id = 1
        self.sent: list[tuple[int, str]] = []  # (severity, full text) of every text, for the summary

    def messages(self, severity: int, text: str) -> list[Any]:
        """The STATUSTEXT message(s) of one text (chunked when longer than 50 characters), in
        ASCII (:func:`ascii_text`)."""
        full = ascii_text(self.prefix + " ".join(text.split()))
        if len(full) >= STATUSTEXT_LEN * MAX_CHUNKS:  # at most 6 chunks, the last one NUL-terminated
            full = full[: STATUSTEXT_LEN * MAX_CHUNKS - 4] + "..."
        self.sent.append((int(severity), full))
        data = full.encode("ascii")
        if len(data) <= STATUSTEXT_LEN:
            return [mavlink2.MAVLink_statustext_message(int(severity), data, 0, 0)]
        msg_id = self._next_id
        self._next_id = self._next_id % 65535 + 1
        chunks = _split(data, STATUSTEXT_LEN)
        if len(chunks[-1]) == STATUSTEXT_LEN:
            chunks.append(b"")  # the last chunk must carry the NUL that ends the text
        return [mavlink2.MAVLink_statustext_message(int(severity), c, msg_id, seq)
                for seq, c in enumerate(chunks)]


_ASCII = {"·": "*", "²": "^2", "³": "^3", "θ": "theta", "λ": "lambda", "ψ": "psi", "Δ": "d", "δ": "delta",
          "→": "->", "≤": "<=", "≥": ">=", "‖": "|", "×": "x", "−": "-", "–": "-", "…": "...", "σ": "sigma",
          "ρ": "rho", "α": "alpha", "β": "beta", "κ": "kappa", "μ": "mu", "τ": "tau", "°": " deg", "û": "u",
          "ŝ": "s", "x̂": "x"}


def ascii_text(text: str) -> str:
    """``text`` in ASCII: the daemon's maths symbols spelled out (λ -> lambda, ≤ -> <=, · -> *),
    anything else unknown as '?'.  STATUSTEXT.text is a ``char`` array and ground stations decode
    it as ASCII (pymavlink, MAVProxy)."""
    for k, v in _ASCII.items():
        text = text.replace(k, v)
    return text.encode("ascii", errors="replace").decode("ascii")


def _split(data: bytes, n: int) -> list[bytes]:
    """``data`` in pieces of at most ``n`` bytes."""
    return [data[i: i + n] for i in range(0, len(data), n)]


class NamedValues:
    """NAMED_VALUE_FLOAT at ``rate_hz`` (each value at most that often; NaN values are skipped).

    Names (≤ 10 characters): ``MG_SOLVE_MS`` is too long, so ``MG_TP_MS`` (solve time t_p, ms),
    ``MG_N`` (horizon), ``MG_ERR_M`` (tracking error ‖p − p_r‖, m), ``MG_PROG`` (progress along
    the path, 0–1), ``MG_FB`` (1 on a tick flown by h(x)).
    """

    NAMES = ("MG_TP_MS", "MG_N", "MG_ERR_M", "MG_PROG", "MG_FB")

    def __init__(self, rate_hz: float = 2.0) -> None:
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self._next_s = -math.inf
        self.sent = 0

    def due(self, now_s: float) -> bool:
        """Whether a batch is due at ``now_s``."""
        return now_s >= self._next_s

    def messages(self, now_s: float, time_boot_ms: int, values: Iterable[tuple[str, float]]) -> list[Any]:
        """The batch of ``values`` (name, value) if one is due at ``now_s``, else nothing."""
        if not self.due(now_s):
            return []
        self._next_s = now_s + self.period_s
        out = []
        for name, value in values:
            if len(name) > NAMED_VALUE_LEN:
                raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} longer than {NAMED_VALUE_LEN}")
            if not math.isfinite(value):
                continue
            out.append(mavlink2.MAVLink_named_value_float_message(time_boot_ms & 0xFFFFFFFF,
                                                                  name.encode(), float(value)))
        self.sent += len(out)
        return out
