"""The engage sequence, sans I/O: when guidance may start, and ``--engage auto``'s commands.

- Pilot engage: guidance starts when the pilot selects OFFBOARD/GUIDED on an armed vehicle that
  is airborne (ArduCopter: EXTENDED_SYS_STATE says in the air; without one, not airborne).
- Auto engage, PX4: stream hold setpoints for ``prestream_s``, select OFFBOARD (accepted while
  disarmed with a live stream: ``UserModeIntention::change``), then arm; arming first needs a
  mode that may need a global position (Hold, ``ModeUtil/mode_requirements.cpp``), which
  indoors there is not.  Then the takeoff (:class:`~mavguide.link.takeoff.TakeoffClimb`): PX4
  spools up and ramps its climb rate before it follows a setpoint, so the daemon climbs
  ``takeoff_alt_m`` with a vertical velocity setpoint and starts the path only once the vehicle
  is airborne and following.  The same when the pilot selects OFFBOARD on an armed vehicle that
  says it is on the ground (EXTENDED_SYS_STATE).
- Auto engage, ArduCopter: GUIDED, arm, MAV_CMD_NAV_TAKEOFF, climb to 90 % of
  ``takeoff_alt_m``; no velocity targets meanwhile (a target ends a takeoff: ``mode_guided.cpp``
  ``set_velaccel``; on the ground ``velaccel_control_run`` ignores them).  Then, in the air, the
  PX4 climb's end (:class:`~mavguide.link.takeoff.TakeoffClimb` from the takeoff's ground point):
  velocity targets finish the climb, settle and turn to the path's heading, and the path starts
  once the vehicle is airborne and following; it used to start at 90 % of the climb, still moving
  and off the path's heading (the first second of the path at u_max).
- ``origin = "absolute"``: guidance refuses to engage farther than ``max_start_distance_m`` from
  the path's start S(0) (:meth:`EngageSequence.refusal`).
- Bounded: a mode, arm or takeoff request sent ``attempts`` times without the vehicle doing it
  (refused, or unanswered for the retry interval) ends the sequence (phase ``refused``) with the
  vehicle's own STATUSTEXT since the first attempt quoted.  PX4 accepts any mode while disarmed
  (``UserModeIntention::change``) and refuses at arming ("Arming denied: Resolve system health
  failures first", ``MAV_RESULT_TEMPORARILY_REJECTED``); ArduCopter says "PreArm: …".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.link.codec import mavlink2
from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import Emit
from mavguide.link.messages import Autopilot, CommandRequest, arm_request, set_mode_request, takeoff_request
from mavguide.link.takeoff import TakeoffClimb
from mavguide.link.vehicle_texts import StatusTexts

if TYPE_CHECKING:
    from mavguide.link.companion import Vehicle

__all__ = ["EngageSequence", "EngageStep"]


@dataclass(frozen=True, slots=True)
class EngageStep:
    """One step of the auto sequence: ``hold`` (stream zero velocity) or nothing; ``engage``
    non-empty: start guiding now, for this reason; ``owns_mode``: the guided mode is now held on
    the daemon's behalf (leaving it is a pilot takeover)."""

    hold: bool
    engage: str = ""
    owns_mode: bool = False
    refuse: str = ""  # non-empty: give up engaging, for this reason (phase refused)
    climb: NDArray[np.float64] | None = None  # PX4 takeoff: send this command (4,) FLU instead


class EngageSequence:
    """When guidance engages, and the commands of ``--engage auto``.

    Parameters
    ----------
    emit
        Event callback.
    prestream_s
        PX4 auto engage: hold setpoints stream this long before the mode request (s).
    takeoff_alt_m
        ArduCopter auto engage: NAV_TAKEOFF altitude (m above the arming point).
    origin, start_m, max_start_distance_m
        The refusal rule (:meth:`refusal`).
    attempts, texts
        A request the vehicle has not carried out after this many sends ends the sequence; the
        vehicle's STATUSTEXTs (``texts``) since the first send go into the reason.
    takeoff_speed_m_s, takeoff_timeout_s
        PX4 takeoff: the largest climb rate (m/s) and how long it may take (s).
    """

    def __init__(self, emit: Emit, *, prestream_s: float, takeoff_alt_m: float,
                 origin: Literal["absolute", "engage"], start_m: tuple[float, float, float] | None,
                 max_start_distance_m: float, attempts: int = 3, texts: StatusTexts | None = None,
                 takeoff_speed_m_s: float = 0.5, takeoff_timeout_s: float = 20.0) -> None:
        self._emit = emit
        self.takeoff_speed_m_s = float(takeoff_speed_m_s)
        self.takeoff_timeout_s = float(takeoff_timeout_s)
        #: the PX4 takeoff climb in progress or done (None: none started)
        self.climb: TakeoffClimb | None = None
        #: the path's heading at its start ψ_r(0) (rad, ENU; the loop sets it): the takeoff climb
        #: turns to it, so the path starts without a yaw error (None: keep the heading)
        self.start_yaw_rad: float | None = None
        self.attempts = int(attempts)
        self.texts = texts if texts is not None else StatusTexts()
        self._first_sent_s: dict[str, float] = {}
        self.prestream_s = float(prestream_s)
        self.takeoff_alt_m = float(takeoff_alt_m)
        self.origin = origin
        self.start_m = start_m
        self.max_start_distance_m = float(max_start_distance_m)
        self.landed_state: int | None = None  # MAV_LANDED_STATE of the last EXTENDED_SYS_STATE
        self._landed_logged = False
        self._stream_since_s: float | None = None
        self._ground_z_m: float | None = None

    def state_fresh(self, now_s: float, fresh: bool) -> None:
        """Before engaging: whether the state is fresh at ``now_s`` (s); the PX4 prestream counts
        from the first fresh tick of an unbroken run."""
        if not fresh:
            self._stream_since_s = None
        elif self._stream_since_s is None:
            self._stream_since_s = now_s

    def airborne(self, v: Vehicle) -> bool:
        """ArduCopter ignores velocity targets while landed (mode_guided.cpp ->
        make_safe_ground_handling) and a target ends a takeoff: guide only when
        EXTENDED_SYS_STATE says in the air (PX4 takes off in OFFBOARD itself).  Without
        EXTENDED_SYS_STATE the landed state is unknown: not airborne (the companion's stream
        gate says what is missing and refuses)."""
        if v.autopilot is not Autopilot.ARDUPILOT:
            return True
        if self.landed_state is None:
            return False
        if self.landed_state != mavlink2.MAV_LANDED_STATE_IN_AIR:
            if not self._landed_logged:
                self._landed_logged = True
                self._emit("info", f"GUIDED but not in the air (landed state {self.landed_state}): "
                                   "guidance waits for the takeoff")
            return False
        return True

    def px4_needs_takeoff(self, v: Vehicle) -> bool:
        """Pilot engage on PX4: the pilot selected OFFBOARD on an armed vehicle whose landed
        state says it is on the ground (or taking off): the daemon climbs first
        (:meth:`takeoff_step`); a climb once started is finished."""
        if v.autopilot is not Autopilot.PX4:
            return False
        if self.climb is not None:
            return True
        return self.landed_state in (mavlink2.MAV_LANDED_STATE_ON_GROUND, mavlink2.MAV_LANDED_STATE_TAKEOFF)

    def takeoff_step(self, x: NDArray[np.float64], now_s: float, engage: str,
                     ground_z_m: float | None = None) -> EngageStep:
        """PX4 takeoff from OFFBOARD at ``now_s`` (s) with the fresh state ``x`` (8,) ENU/FLU: the
        climb command while climbing, ``engage`` (with why) once airborne and following;
        ``ground_z_m``: ArduCopter after its NAV_TAKEOFF, the climb's end from that ground point."""
        if self.climb is None:
            self.climb = TakeoffClimb(self.takeoff_alt_m, self.takeoff_speed_m_s, self.takeoff_timeout_s,
                                      yaw_target_rad=self.start_yaw_rad, ground_z_m=ground_z_m)
            if ground_z_m is None:
                self._emit("info", f"PX4 takeoff: climbing {self.takeoff_alt_m:g} m in OFFBOARD (up to "
                                   f"{self.takeoff_speed_m_s:g} m/s) before the path starts")
            else:
                self._emit("info", f"GUIDED takeoff in the air at {float(x[2]) - ground_z_m:.2f} m: velocity "
                                   f"targets finish the {self.takeoff_alt_m:g} m climb, settle and turn to "
                                   "the path's heading before the path starts")
        st = self.climb.step(now_s, x, self.landed_state)
        if st.refuse:
            return EngageStep(hold=True, owns_mode=True, refuse=st.refuse)
        if st.done:
            return EngageStep(hold=True, owns_mode=True, engage=f"{engage}: {st.done}")
        return EngageStep(hold=False, owns_mode=True, climb=st.u)

    def refusal(self, x: NDArray[np.float64]) -> str:
        """Why guidance may not engage from state ``x`` (8,) ENU ("" when it may):
        ``origin = "absolute"`` and the vehicle farther from S(0) than ``max_start_distance_m``."""
        if self.origin != "absolute" or self.start_m is None:
            return ""
        d = math.dist((float(x[0]), float(x[1]), float(x[2])), self.start_m)
        if d <= self.max_start_distance_m:
            return ""
        return (f"refused to engage: the vehicle is {d:.2f} m from the path's start S(0) = "
                f"({self.start_m[0]:.2f}, {self.start_m[1]:.2f}, {self.start_m[2]:.2f}) m ENU "
                f"(reference.origin = 'absolute', reference.max_start_distance_m = "
                f"{self.max_start_distance_m:g} m); use origin = 'engage' or fly closer")

    def auto_step(self, v: Vehicle, x: NDArray[np.float64], now_s: float, mode_owned: bool,
                  retry: CommandRetry, out: list[CommandRequest]) -> EngageStep:
        """One tick of ``--engage auto`` at ``now_s`` (s) with the fresh state ``x`` (8,) ENU:
        the commands due go to ``out`` through ``retry``."""
        if v.autopilot is Autopilot.PX4:
            assert self._stream_since_s is not None
            if now_s - self._stream_since_s < self.prestream_s:
                return EngageStep(hold=True)
            if not v.guided:
                why = self._want("mode", set_mode_request(v.autopilot, "guided"), now_s, retry, out)
                return EngageStep(hold=True, refuse=why)
            if not v.armed:
                why = self._want("arm", arm_request(True), now_s, retry, out)
                return EngageStep(hold=True, refuse=why)
            if self.climb is None and self.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR:
                return EngageStep(hold=True, engage="OFFBOARD engaged (in the air already)")
            return self.takeoff_step(x, now_s, "OFFBOARD engaged")
        # ArduCopter: GUIDED, arm, NAV_TAKEOFF, climb; no velocity targets meanwhile
        if not v.guided and not mode_owned:
            why = self._want("mode", set_mode_request(v.autopilot, "guided"), now_s, retry, out)
            return EngageStep(hold=False, refuse=why)
        if self._ground_z_m is None:
            self._ground_z_m = float(x[2])
        if not v.armed:
            why = self._want("arm", arm_request(True), now_s, retry, out)
            return EngageStep(hold=False, owns_mode=True, refuse=why)
        climb_m = float(x[2]) - self._ground_z_m
        if self.climb is None and (climb_m < 0.9 * self.takeoff_alt_m or not self.airborne(v)):
            why = self._want("takeoff", takeoff_request(self.takeoff_alt_m), now_s, retry, out, grace_s=10.0)
            return EngageStep(hold=False, owns_mode=True, refuse=why)
        return self.takeoff_step(x, now_s, "GUIDED after takeoff", ground_z_m=self._ground_z_m)

    def _want(self, key: str, req: CommandRequest, now_s: float, retry: CommandRetry,
              out: list[CommandRequest], grace_s: float | None = None) -> str:
        """Want ``req`` unless it was sent :attr:`attempts` times and the last one has had its
        time (a resend is due); then the reason to give up ("" while trying)."""
        if retry.tries(key) >= self.attempts and retry.due(key, now_s):
            return self._gave_up(key, req, retry)
        self._first_sent_s.setdefault(key, now_s)
        retry.want(key, req, now_s, out, grace_s=grace_s)
        return ""

    def _gave_up(self, key: str, req: CommandRequest, retry: CommandRetry) -> str:
        result = retry.result(key)
        if result is None:
            how = "never answered"
        elif retry.refusals(key):
            names = mavlink2.enums["MAV_RESULT"]
            name = names[result].name if result in names else str(result)
            how = f"refused {retry.refusals(key)} time(s), last {name}"
        else:
            how = "accepted, but the vehicle did not do it"
        said = []
        for t in self.texts.since(self._first_sent_s.get(key, -math.inf), mavlink2.MAV_SEVERITY_WARNING):
            if t.text not in said:
                said.append(t.text)
        quote = ("; the vehicle said: " + " | ".join(f"'{t}'" for t in said[-3:])) if said else \
            "; the vehicle sent no STATUSTEXT about it"
        return (f"refused to engage: '{req.label}' sent {retry.tries(key)} times ({how}){quote}; "
                "fix the cause on the vehicle and restart the daemon")
