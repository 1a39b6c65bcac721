"""The companion as a ground station sees it: parameters, status texts, plotted values, heartbeat.

:class:`GroundStation` composes the pure pieces the loop hooks into (each has its own module):
:class:`~mavguide.link.params.ParamServer` (the parameter protocol of component 191),
:class:`~mavguide.link.statustext.StatusText` and :class:`~mavguide.link.statustext.NamedValues`.
It returns pymavlink messages; :class:`~mavguide.link.loop.GuidanceLoop` encodes and sends them
and applies new parameter values between ticks.  Pure: time is an argument.

Heartbeat (https://mavlink.io/en/services/heartbeat.html): a companion computer is
MAV_TYPE_ONBOARD_CONTROLLER with MAV_AUTOPILOT_INVALID ("components that are not flight
controllers"), base_mode 0, custom_mode 0, at 1 Hz; ``system_status`` (MAV_STATE) tells the
ground station what the daemon does: STANDBY (waiting, standing by, finished, stopped, after a
pilot takeover or a refused engage), ACTIVE (engaging, guiding, landing), CRITICAL (a failsafe:
stale or untrusted state, holding zero velocity; "non-normal flight mode, can still navigate"),
and CRITICAL after the daemon gave up (link lost, vehicle rebooted) until it is restarted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from mavguide.config import Config
from mavguide.control.runtime import RuntimeParams
from mavguide.link.codec import mavlink2
from mavguide.link.companion import Phase
from mavguide.link.params import ParamEvent, ParamServer
from mavguide.link.statustext import NamedValues, StatusText

__all__ = ["GroundStation", "SaveRequest", "event_severity", "system_status"]

_STANDBY = {Phase.WAITING, Phase.STANDBY, Phase.FINISHED, Phase.STOPPED, Phase.TAKEOVER, Phase.REFUSED}
_ACTIVE = {Phase.STARTING, Phase.GUIDING, Phase.LANDING}
_INFO_EVENTS = ("guidance engaged", "end of trajectory", "engage auto: starting")


def system_status(phase: Phase) -> int:
    """HEARTBEAT.system_status (MAV_STATE) of the companion in ``phase`` (module docstring)."""
    if phase in _STANDBY:
        return int(mavlink2.MAV_STATE_STANDBY)
    if phase in _ACTIVE:
        return int(mavlink2.MAV_STATE_ACTIVE)
    return int(mavlink2.MAV_STATE_CRITICAL)


def event_severity(level: str, text: str, ended: Phase | None) -> int | None:
    """The STATUSTEXT severity (MAV_SEVERITY) of one of the companion's events, or None when it
    is not for the ground station.  ``ended``: the phase the flight just ended in when ``text`` is
    its cause.  A pilot takeover is a NOTICE (the pilot did it), a refused engage a WARNING, the
    daemon giving up (link lost, reboot) CRITICAL ("action must be taken immediately": the pilot
    flies); every other warning is a failsafe the daemon answers itself (zero velocity, a hold):
    WARNING; the engage and the end of the path are INFO.  A vehicle failsafe (the autopilot's own,
    while the daemon commanded) is CRITICAL too."""
    if ended is Phase.TAKEOVER:
        return int(mavlink2.MAV_SEVERITY_NOTICE)
    if ended is Phase.REFUSED:
        return int(mavlink2.MAV_SEVERITY_WARNING)
    if ended in (Phase.LOST, Phase.REBOOT, Phase.FAILSAFE):
        return int(mavlink2.MAV_SEVERITY_CRITICAL)
    if level in ("error", "critical"):
        return int(mavlink2.MAV_SEVERITY_ERROR)
    if level == "warning":
        return int(mavlink2.MAV_SEVERITY_WARNING)
    if level == "info" and any(k in text for k in _INFO_EVENTS):
        return int(mavlink2.MAV_SEVERITY_INFO)
    return None


@dataclass(frozen=True, slots=True)
class SaveRequest:
    """A save the shell performs: the TOML text to write, and the command to acknowledge after it
    (command id, requester's system and component) when a COMMAND_LONG asked for it."""

    text: str
    ack: tuple[int, int, int] | None = None


class GroundStation:
    """Parameters, STATUSTEXT and NAMED_VALUE_FLOAT of the companion (see the module docstring).

    ``speed_factor_max``: a run-time v_t may be at most this multiple of the configured one (2
    when the path passes Assumption 3.1 over twice the configured θ range, else 1)."""

    def __init__(self, cfg: Config, *, speed_factor_max: float = 2.0,
                 named_value_rate_hz: float = 2.0) -> None:
        self.params = ParamServer(cfg, speed_factor_max=speed_factor_max)
        self.text = StatusText()
        self.named = NamedValues(named_value_rate_hz)
        self.pending_save: SaveRequest | None = None
        self.saves = 0
        self.last_texts: list[tuple[int, str]] = []  # the texts of the last message handled

    def use_config(self, cfg: Config, *, n_obstacles: int | None = None) -> None:
        """A new configuration to fly (the vehicle's mission): a new parameter table (its first
        ``n_obstacles`` obstacles are tunable: the fence's are not), the counters kept."""
        old = self.params
        self.params = ParamServer(cfg, speed_factor_max=old.speed_factor_max, n_obstacles=n_obstacles)
        self.params.sets, self.params.refused = old.sets, old.refused

    def statustext(self, severity: int, text: str) -> list[Any]:
        """STATUSTEXT message(s) of ``text``."""
        return self.text.messages(severity, text)

    def command_ack(self, msg: Any, command: int, result: int) -> Any:
        """COMMAND_ACK of ``command`` to the sender of ``msg``."""
        return mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent())

    def handle(self, msg: Any, system_id: int, rp: RuntimeParams,
               t_ref_s: float, now_s: float = math.nan) -> tuple[list[Any], RuntimeParams | None]:
        """A message that may be for our component: (messages to send, new parameter values or
        None).  PARAM_* addressed to us (system ``system_id`` or 0, component 191 or 0) and
        COMMAND_LONG addressed to component 191 exactly (a broadcast command is the autopilot's)."""
        mtype = msg.get_type()
        ps = self.params
        self.last_texts = []
        if mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if not ps.for_us(msg, system_id):
                return [], None
            ev = ps.handle(msg, rp, t_ref_s, now_s)
        elif mtype == "COMMAND_LONG":
            if int(msg.target_component) != ps.component_id or int(msg.target_system) not in (0, system_id):
                return [], None
            ev = ps.handle_command(msg)
        else:
            return [], None
        return self._outcome(ev, msg, rp), ev.params

    def _outcome(self, ev: ParamEvent, msg: Any, rp: RuntimeParams) -> list[Any]:
        self.last_texts = list(ev.texts)
        out = list(ev.messages)
        for sev, text in ev.texts:
            out += self.statustext(sev, text)
        if ev.save:
            ack = None
            if msg.get_type() == "COMMAND_LONG":
                ack = (int(msg.command), msg.get_srcSystem(), msg.get_srcComponent())
            self.pending_save = SaveRequest(self.params.save_text(ev.params or rp), ack)
        elif ev.command_ack is not None:
            out.append(self.command_ack(msg, *ev.command_ack))
        return out

    def take_save(self) -> SaveRequest | None:
        """The save the shell should perform now (once)."""
        req, self.pending_save = self.pending_save, None
        return req

    def saved(self, req: SaveRequest, ok: bool, detail: str, rp: RuntimeParams) -> list[Any]:
        """The shell wrote (``ok``) or could not write the file: STATUSTEXT naming it (``detail``:
        the path, or the error), the COMMAND_ACK when a command asked, MG_SAVE's value (0)."""
        n = len(self.params.changed(rp))
        if ok:
            self.saves += 1
            out = self.statustext(int(mavlink2.MAV_SEVERITY_INFO),
                                  f"saved {n} changed parameter(s) to {detail}")
        else:
            out = self.statustext(int(mavlink2.MAV_SEVERITY_WARNING), f"parameters not saved: {detail}")
        if req.ack is not None:
            cmd, sysid, comp = req.ack
            out.append(mavlink2.MAVLink_command_ack_message(
                cmd, mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED, 0, 0, sysid, comp))
        out.append(self.params.value_message(self.params.index("MG_SAVE"), rp))
        return out
