"""PX4 takeoff from OFFBOARD, sans I/O: climb first, start the path once airborne and following.

PX4 does not lift off when it arms.  ``MulticopterPositionControl::Run`` runs
``TakeoffHandling::updateTakeoffState`` (``src/modules/mc_pos_control/Takeoff/Takeoff.cpp``):
the motors spool up for COM_SPOOLUP_TIME (1 s) with the setpoints replaced by "no thrust"; the
takeoff starts only when a setpoint asks to climb (``want_takeoff``: an upward velocity or a
position above); then the climb-rate limit ramps over MPC_TKO_RAMP_T (3 s) from
−g / MPC_Z_VEL_P_ACC, so the vehicle leaves the ground part-way into the ramp, with its tilt
limited to MPC_TILTMAX_LND until the ramp ends.  A reference clock started at arming runs
1-3 s of path the vehicle cannot follow, which guidance then catches up saturated.

:class:`TakeoffClimb` is what the daemon does instead, on PX4, when the vehicle is on the ground
in OFFBOARD and armed: it streams a vertical velocity setpoint (``u_z`` up, no horizontal
velocity: what ``want_takeoff`` needs) to ``alt_m`` above the ground point, slowing as it gets
there, while it turns (at most :data:`YAW_RATE_MAX_RAD_S`) to the path's initial heading, and
says *done* when the vehicle is airborne and following:

- the landed state (EXTENDED_SYS_STATE) is MAV_LANDED_STATE_IN_AIR (when the vehicle sends it)
  on every tick of the last :data:`SETTLE_S`,
- over those ticks, on average, it has climbed to within :data:`ALT_TOLERANCE` of ``alt_m``,
  turned to within :data:`YAW_TOLERANCE_RAD` of the heading and its velocity has followed the
  command (every axis within :data:`VEL_TOLERANCE_M_S`, yaw rate within
  :data:`YAW_RATE_TOLERANCE_RAD_S`).

The means, not every sample: the tolerances are the daemon's own (neither stack checks the
velocity before it calls a takeoff done: PX4's ``TakeoffHandling::updateTakeoffState`` goes to
flight when its climb-rate ramp ends, ArduCopter's takeoff ends on its altitude target), chosen
for "hovering on the path's heading", and a sample-by-sample test against them measures the
telemetry's noise, not the vehicle: LOCAL_POSITION_NED with σ 0.1 m/s of velocity noise passes
0.15 m/s on all three axes in 65 % of the samples and six in a row (0.5 s of 10 Hz ticks, both
ends) in 7.5 % of the windows, so such a vehicle hovered until a lucky window came, and in the
daemon's flights was refused after ``timeout_s`` (with σ 0.2 m/s, one window in 50 000: always). A
window's mean has σ/√n (0.041 m/s for n = 6), while a vehicle that drifts or keeps climbing at
more than the tolerance is off by that on average in every window. The velocity's mean must be
within the tolerance by its standard error measured on the window (|mean| + s/√n): with noise a
drift at twice the tolerance would otherwise pass a window now and then over the ``timeout_s`` of
trying, and a vehicle swinging about the command (a large s) is not settled either.

The path's reference time starts then, from a hover on the path's heading, so there is nothing
to catch up: no reference that ran on during the spool-up, no yaw error to turn out at u_max.  Not done
within ``timeout_s`` of the first climb setpoint: a refusal naming what was missing.

ArduCopter takes the same climb's last part: velocity targets are ignored while landed
(``ArduCopter/mode_guided.cpp`` ``ModeGuided::velaccel_control_run``: ``is_disarmed_or_landed()`` ->
``make_safe_ground_handling``), so it lifts off with MAV_CMD_NAV_TAKEOFF; once in the air at 90 % of
the altitude a velocity target (which ends the takeoff: ``set_velaccel``) finishes the climb from
the takeoff's ground point (``ground_z_m``), settles and turns to the path's heading the same way.

Frames: ENU / FLU (z up), SI units; time ``now_s`` is an argument.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mavguide.link.codec import mavlink2

__all__ = ["ALT_TOLERANCE", "SETTLE_S", "VEL_TOLERANCE_M_S", "YAW_RATE_MAX_RAD_S", "YAW_RATE_TOLERANCE_RAD_S",
           "YAW_TOLERANCE_RAD", "ClimbStep", "TakeoffClimb", "landed_name"]

#: climbed to at least (1 − this) · alt_m counts as the climb reached (fraction)
ALT_TOLERANCE = 0.1
#: the velocity follows the command: every axis within this (m/s, heading-frame FLU)
VEL_TOLERANCE_M_S = 0.15
#: ... and the yaw rate within this (rad/s; the command's is 0)
YAW_RATE_TOLERANCE_RAD_S = 0.2
#: ... on average over the ticks of this window (s), the landed state in the air on each
SETTLE_S = 0.5
#: P gain of the climb toward alt_m (1/s): the commanded climb rate is gain · (alt_m − climbed)
CLIMB_GAIN_PER_S = 1.5
#: the turn to the path's heading: P gain (1/s), largest yaw rate (rad/s) and tolerance (rad)
YAW_GAIN_PER_S = 1.0
YAW_RATE_MAX_RAD_S = 0.5
YAW_TOLERANCE_RAD = 0.1

_LANDED_NAMES = {mavlink2.MAV_LANDED_STATE_UNDEFINED: "undefined",
                 mavlink2.MAV_LANDED_STATE_ON_GROUND: "on ground", mavlink2.MAV_LANDED_STATE_IN_AIR: "in air",
                 mavlink2.MAV_LANDED_STATE_TAKEOFF: "taking off",
                 mavlink2.MAV_LANDED_STATE_LANDING: "landing"}


def landed_name(state: int | None) -> str:
    """MAV_LANDED_STATE as words ("unknown" without an EXTENDED_SYS_STATE)."""
    return "unknown" if state is None else _LANDED_NAMES.get(state, str(state))


@dataclass(frozen=True, slots=True)
class ClimbStep:
    """One tick of the climb: ``u`` the command to send (4,) FLU (m/s, m/s, m/s, rad/s) while
    climbing; ``done`` non-empty: airborne and following (why); ``refuse`` non-empty: it did not
    take off in time (why)."""

    u: NDArray[np.float64] | None = None
    done: str = ""
    refuse: str = ""


class TakeoffClimb:
    """The daemon's OFFBOARD takeoff (see the module docstring).

    Parameters
    ----------
    alt_m
        Climb this far above the point where the climb started (m, > 0).
    speed_m_s
        Largest commanded climb rate (m/s, > 0; the command is ``u_z`` FLU, up).
    timeout_s
        Refuse when not airborne and following this long after the first climb setpoint (s).
    yaw_target_rad
        The heading to turn to meanwhile (rad, ENU, CCW from east); None: hold the heading.
    ground_z_m
        z (m, ENU) ``alt_m`` counts from; None: where the vehicle is at the first step (ArduCopter
        gives the NAV_TAKEOFF's ground point).
    """

    def __init__(self, alt_m: float, speed_m_s: float, timeout_s: float,
                 yaw_target_rad: float | None = None, ground_z_m: float | None = None) -> None:
        if not (alt_m > 0 and speed_m_s > 0 and timeout_s > 0):
            raise ValueError("takeoff climb: alt_m, speed_m_s and timeout_s must be > 0")
        self.alt_m, self.speed_m_s, self.timeout_s = float(alt_m), float(speed_m_s), float(timeout_s)
        self.yaw_target_rad = None if yaw_target_rad is None else float(yaw_target_rad)
        self.started_s: float | None = None
        self.ground_z_m = math.nan if ground_z_m is None else float(ground_z_m)
        self.climbed_m = 0.0
        # the ticks of the last SETTLE_S: (time, climbed, yaw error, velocity error x/y/z, yaw-rate
        # error, in the air); errors signed (FLU), so that noise averages out and a drift does not
        self._window: deque[tuple[float, float, float, float, float, float, float, bool]] = deque()
        self._last_u = np.zeros(4)

    @property
    def started(self) -> bool:
        """Whether a climb setpoint was sent."""
        return self.started_s is not None

    def yaw_error_rad(self, yaw_rad: float) -> float:
        """The heading still to turn (rad, wrapped to (−π, π]; 0 without a target)."""
        if self.yaw_target_rad is None:
            return 0.0
        e = math.remainder(self.yaw_target_rad - float(yaw_rad), 2.0 * math.pi)
        return e if e != -math.pi else math.pi

    def command(self, climbed_m: float, yaw_rad: float = 0.0) -> NDArray[np.float64]:
        """The climb command (4,) FLU after climbing ``climbed_m`` (m) at heading ``yaw_rad`` (rad,
        ENU): u_z = gain · (alt − climbed) within ±speed, upward while below ``alt_m`` (PX4's
        ``want_takeoff`` needs an upward setpoint); u_ψ = gain · (heading error) within
        ±:data:`YAW_RATE_MAX_RAD_S`."""
        uz = CLIMB_GAIN_PER_S * (self.alt_m - climbed_m)
        uz = min(max(uz, -self.speed_m_s), self.speed_m_s)
        upsi = YAW_GAIN_PER_S * self.yaw_error_rad(yaw_rad)
        upsi = min(max(upsi, -YAW_RATE_MAX_RAD_S), YAW_RATE_MAX_RAD_S)
        return np.array([0.0, 0.0, uz, upsi])

    def step(self, now_s: float, x: NDArray[np.float64], landed_state: int | None) -> ClimbStep:
        """The climb at ``now_s`` (s) with the fresh state ``x`` (8,) ENU/FLU and the vehicle's
        MAV_LANDED_STATE (None: it sends none)."""
        if self.started_s is None:
            self.started_s = float(now_s)
            if math.isnan(self.ground_z_m):
                self.ground_z_m = float(x[2])
        self.climbed_m = float(x[2]) - self.ground_z_m
        u_prev = self._last_u
        in_air = landed_state is None or landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
        vel_err = np.asarray(x[4:7], float) - u_prev[0:3]
        win = self._window
        ex, ey, ez = (float(e) for e in vel_err)
        win.append((float(now_s), self.climbed_m, self.yaw_error_rad(float(x[3])), ex, ey, ez,
                    float(x[7]) - float(u_prev[3]), in_air))
        # the window: the newest tick at least SETTLE_S old and every tick since (ticks are not
        # exactly δ apart in real time: a window cut at now − SETTLE_S would rarely span it)
        while len(win) > 1 and now_s - win[1][0] >= SETTLE_S - 1e-9:
            win.popleft()
        rows = np.array([row[1:7] for row in win])  # climbed, yaw, vx, vy, vz, r
        mean = np.mean(rows, axis=0)
        # the mean's own noise, measured on the window (its standard error): a velocity error is
        # within the tolerance only with that margin, so that noise is not taken for following
        # nor a drift hidden in noise for it, and a vehicle swinging about the command is not
        se = (np.std(rows, axis=0, ddof=1) / math.sqrt(len(win)) if len(win) > 1
              else np.zeros(6))
        all_in_air = all(row[7] for row in win)
        climbed, yaw_err = float(mean[0]), float(mean[1])
        reached = climbed >= (1.0 - ALT_TOLERANCE) * self.alt_m and abs(yaw_err) <= YAW_TOLERANCE_RAD
        off = np.abs(mean) + se
        following = bool(np.all(off[2:5] <= VEL_TOLERANCE_M_S)) and float(off[5]) <= YAW_RATE_TOLERANCE_RAD_S
        spans = now_s - win[0][0] >= SETTLE_S - 1e-9
        if spans and all_in_air and reached and following:
            held = now_s - self.started_s
            return ClimbStep(done=f"airborne at {climbed:.2f} m after a {held:.1f} s climb "
                                  f"(landed state {landed_name(landed_state)}, heading "
                                  f"{math.degrees(float(x[3])):.0f} deg ENU, velocity following over "
                                  f"{SETTLE_S:g} s)")
        if now_s - self.started_s >= self.timeout_s:
            missing = []
            if not all_in_air:
                missing.append(f"landed state {landed_name(landed_state)}")
            if climbed < (1.0 - ALT_TOLERANCE) * self.alt_m:
                missing.append(f"climbed {climbed:.2f} of {self.alt_m:g} m")
            if abs(yaw_err) > YAW_TOLERANCE_RAD:
                missing.append(f"heading {math.degrees(yaw_err):.0f} deg off the path's")
            if not following:
                missing.append(f"velocity off the command by {np.round(mean[2:6], 2).tolist()} ± "
                               f"{np.round(se[2:6], 2).tolist()} (FLU, mean over {SETTLE_S:g} s and its "
                               f"standard error; tolerance {VEL_TOLERANCE_M_S:g} m/s, "
                               f"{YAW_RATE_TOLERANCE_RAD_S:g} rad/s)")
            return ClimbStep(refuse=f"refused to engage: no takeoff within {self.timeout_s:g} s of the first "
                                    f"climb setpoint ({'; '.join(missing) or 'not settled'})")
        self._last_u = self.command(self.climbed_m, float(x[3]))
        return ClimbStep(u=self._last_u.copy())
