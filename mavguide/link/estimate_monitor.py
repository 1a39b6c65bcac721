"""Whether the *vehicle's* state estimate (PX4 EKF2, ArduPilot EKF3) may be used, sans I/O.

Not mavguide's own filter (:mod:`mavguide.control.estimation`): this watches what the
autopilot's estimator reports.

- A LOCAL_POSITION_NED farther than ``position_jump_m`` from the previous sample's prediction
  (samples at most ``state_timeout_s`` apart) is a jump.  With a reset flag (PX4 ODOMETRY
  ``reset_counter`` changing within :data:`RESET_MATCH_S`) the jump is taken out of every later
  position (:attr:`EstimateMonitor.shift_ned`: the path and the obstacles stay where they were
  relative to the vehicle); without one it is a glitch: untrusted until the estimate comes back.
- An ATTITUDE heading farther than ``yaw_jump_deg`` from the previous sample's advanced by
  their mean yawspeed (samples at most ``state_timeout_s`` apart) is a heading reset (PX4 EKF2's
  in-flight mag re-alignment or EKF-GSF emergency reset, counted in ODOMETRY.reset_counter;
  ArduPilot EKF3's, with no counter): the vehicle did not turn, its heading estimate did.  Until
  the heading has been consistent for ``yaw_reset_hold_s`` the estimate is untrusted (zero
  velocity: no setpoint is computed from the jumped sample or while it settles); then guidance
  resumes from the new heading, which is the one the autopilot rotates BODY_NED setpoints by
  (mavguide's own filter restarts on it: a step beyond ``compensation.reset_innovation`` σ).
  :attr:`EstimateMonitor.heading_resets` counts them.
- ESTIMATOR_STATUS / EKF_STATUS_REPORT flags lacking attitude, velocity or relative position
  (or in constant-position mode, GPS glitching) make the estimate untrusted.
- :attr:`EstimateMonitor.events` counts every one of these (a position jump, flagged or not, a
  heading reset, a bad-estimate flag's onset, a reboot's new estimate): a tick whose command was
  being computed when the count moved holds instead of sending it, since it was computed from the
  estimate before (:class:`~mavguide.link.loop.GuidanceLoop`).
"""

from __future__ import annotations

import math
from typing import Any

from mavguide.link.codec import mavlink2
from mavguide.link.companion_stats import CompanionStats, Emit

__all__ = ["ESTIMATOR_MESSAGES", "RESET_MATCH_S", "EstimateMonitor"]

#: Estimator health and reset messages: PX4 ODOMETRY (reset_counter) and ESTIMATOR_STATUS,
#: ArduPilot EKF_STATUS_REPORT.
ESTIMATOR_MESSAGES = ("ODOMETRY", "ESTIMATOR_STATUS", "EKF_STATUS_REPORT")
#: Flags an estimate needs for velocity guidance: attitude, horizontal and vertical velocity,
#: relative horizontal position (the same bits in ESTIMATOR_STATUS_FLAGS and EKF_STATUS_FLAGS).
_ESTIMATE_NEEDED = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ
                    | mavlink2.ESTIMATOR_VELOCITY_VERT | mavlink2.ESTIMATOR_POS_HORIZ_REL)
#: Flags that make an estimate unusable: constant-position mode; PX4 GPS glitch (1024, which is
#: EKF_UNINITIALIZED in ArduPilot's enum: unusable too); ArduPilot GPS glitching.
_ESTIMATE_BAD = {"ESTIMATOR_STATUS": mavlink2.ESTIMATOR_CONST_POS_MODE | mavlink2.ESTIMATOR_GPS_GLITCH,
                 "EKF_STATUS_REPORT": mavlink2.EKF_CONST_POS_MODE | mavlink2.EKF_UNINITIALIZED
                 | mavlink2.EKF_GPS_GLITCHING}
#: A reset flag (ODOMETRY.reset_counter changing) and a position jump belong together when they
#: arrive within this time of each other (s).
RESET_MATCH_S = 0.5


class EstimateMonitor:
    """Resets, jumps and health flags of the vehicle's estimate.

    Parameters
    ----------
    position_jump_m
        A position farther than this (m) from the previous sample's prediction is a jump.
    state_timeout_s
        Samples farther apart than this (s, vehicle time) are not compared.
    stats
        Counter sheet: ``estimator_resets``, ``glitches``, ``heading_resets``, ``bad_estimate``.
    emit
        Event callback.
    yaw_jump_deg
        An ATTITUDE heading step (deg) beyond this, not explained by the yawspeed, is a heading reset.
    yaw_reset_hold_s
        After one, untrusted until the heading has been consistent this long (s).
    """

    def __init__(self, position_jump_m: float, state_timeout_s: float, stats: CompanionStats,
                 emit: Emit, *, yaw_jump_deg: float = 10.0, yaw_reset_hold_s: float = 0.3) -> None:
        self.position_jump_m = float(position_jump_m)
        self.state_timeout_s = float(state_timeout_s)
        self.yaw_jump_rad = math.radians(yaw_jump_deg)
        self.yaw_reset_hold_s = float(yaw_reset_hold_s)
        #: heading resets seen
        self.heading_resets = 0
        #: jumps, resets, heading resets, bad-flag onsets and new estimates seen (a tick whose
        #: command was computed across one holds instead)
        self.events = 0
        self._att_prev: tuple[float, float, int] | None = None  # yaw (rad NED), yawspeed (rad/s), boot ms
        self._heading_jump_s: float | None = None  # loop time of the last heading reset, while held
        self.stats = stats
        self._emit = emit
        #: sum of the flagged reset jumps (m, NED): taken out of every position
        self.shift_ned: tuple[float, ...] = (0.0, 0.0, 0.0)
        #: since when (s, loop clock) the estimate has been untrusted (inf: trusted)
        self.untrusted_since_s = math.inf
        self._odom_resets: int | None = None
        self._reset_flag_s = -math.inf
        self._prev: tuple[float, ...] = ()
        self._prev_ms = -1
        # unresolved glitch: (sample before, its time_boot_ms, jump NED (m), when)
        self._glitch: tuple[tuple[float, ...], int, tuple[float, ...], float] | None = None
        self._flagged = False

    @property
    def trusted(self) -> bool:
        """The estimate may be used: no unresolved position glitch, no bad-estimate flag."""
        return self._glitch is None and not self._flagged and self._heading_jump_s is None

    def new_estimate(self) -> None:
        """A reboot: a new estimate, nothing to compare the next sample with, no glitch."""
        self._prev, self._prev_ms, self._glitch = (), -1, None
        self._att_prev, self._heading_jump_s = None, None
        self.events += 1
        self._settle_trust()

    def on_attitude(self, yaw_rad: float, yawspeed_rad_s: float, boot_ms: int, now_s: float) -> None:
        """A newly accepted ATTITUDE (yaw rad NED, yawspeed rad/s FRD body: ≈ the Euler yaw rate at
        small tilt) with its ``time_boot_ms``, received at ``now_s`` (s, loop clock): is its heading
        the previous one advanced by their mean yawspeed, within ``yaw_jump_deg``?  A reset is a
        heading that moved by more than that, and by more than that from the yawspeed's turn."""
        prev = self._att_prev
        self._att_prev = (yaw_rad, yawspeed_rad_s, boot_ms)
        if prev is None:
            return
        dt = (boot_ms - prev[2]) / 1000.0
        if not 0.0 < dt <= self.state_timeout_s:  # after a gap the turn is not predictable
            return
        moved = math.remainder(yaw_rad - prev[0], math.tau)
        step = math.remainder(moved - 0.5 * (yawspeed_rad_s + prev[1]) * dt, math.tau)
        # the heading itself must have moved (a yawspeed spike with the yaw still is not a reset)
        if abs(step) > self.yaw_jump_rad and abs(moved) > self.yaw_jump_rad:
            flagged = now_s - self._reset_flag_s <= RESET_MATCH_S
            self.heading_resets += 1
            self.events += 1
            self.stats.heading_resets += 1
            self._heading_jump_s = now_s
            self.untrusted_since_s = min(self.untrusted_since_s, now_s)
            how = "flagged by ODOMETRY.reset_counter" if flagged else "no reset flag"
            self._emit("warning", f"the vehicle's heading estimate jumped {math.degrees(step):+.1f} deg in "
                                  f"{dt * 1e3:.0f} ms, not explained by its yawspeed (an estimator heading "
                                  f"reset, {how}): zero velocity until it is consistent for "
                                  f"{self.yaw_reset_hold_s:g} s")
            return
        if self._heading_jump_s is not None and now_s - self._heading_jump_s >= self.yaw_reset_hold_s:
            self._heading_jump_s = None
            self._emit("warning", "the vehicle's heading consistent again after its reset: guidance resumes "
                                  "from the new heading")
            self._settle_trust()

    def on_status(self, msg: Any, mtype: str, now_s: float) -> None:
        """ODOMETRY (its reset_counter), ESTIMATOR_STATUS or EKF_STATUS_REPORT at ``now_s`` (s)."""
        if mtype == "ODOMETRY":
            counter = int(getattr(msg, "reset_counter", 0))
            if self._odom_resets is not None and counter != self._odom_resets:
                self._reset_flag_s = now_s
                if self._glitch is not None and now_s - self._glitch[3] <= RESET_MATCH_S:
                    jump = self._glitch[2]
                    self._glitch = None
                    self._re_anchor(jump, "the jump came first")
            self._odom_resets = counter
            return
        flags = int(msg.flags)
        bad = (flags & _ESTIMATE_NEEDED) != _ESTIMATE_NEEDED or bool(flags & _ESTIMATE_BAD[mtype])
        if bad and not self._flagged:
            self.events += 1
            self.stats.bad_estimate += 1
            self.untrusted_since_s = min(self.untrusted_since_s, now_s)
            self._emit("warning", f"{mtype} flags 0x{flags:x}: the vehicle's estimate is not usable for "
                                  "guidance: zero velocity")
        elif not bad and self._flagged:
            self._emit("warning", f"{mtype} flags 0x{flags:x}: the vehicle's estimate is usable again")
        self._flagged = bad
        self._settle_trust()

    def on_position(self, cur: tuple[float, ...], boot_ms: int, now_s: float) -> None:
        """A newly accepted LOCAL_POSITION_NED (x, y, z, vx, vy, vz; m, m/s NED) with its
        ``time_boot_ms``, received at ``now_s`` (s): compare it with the previous sample's
        prediction."""
        prev, prev_ms = self._prev, self._prev_ms
        self._prev, self._prev_ms = cur, boot_ms
        if not prev:
            return
        if self._glitch is not None:  # back near where the estimate was before the glitch?
            ref, ref_ms = self._glitch[0], self._glitch[1]
            dt = (boot_ms - ref_ms) / 1000.0
            pred = [ref[i] + ref[3 + i] * dt for i in range(3)]
            if math.dist(cur[0:3], pred) <= self.position_jump_m:
                self._glitch = None
                self._emit("warning", "the vehicle's position estimate back after the glitch: trusted again")
                self._settle_trust()
            return
        dt = (boot_ms - prev_ms) / 1000.0
        if dt > self.state_timeout_s:  # after a gap the vehicle's motion is not predictable
            return
        pred = [prev[i] + prev[3 + i] * dt for i in range(3)]
        jump = tuple(cur[i] - pred[i] for i in range(3))
        if math.hypot(*jump) <= self.position_jump_m:
            return
        if now_s - self._reset_flag_s <= RESET_MATCH_S:
            self._re_anchor(jump, "flagged by ODOMETRY.reset_counter")
            return
        self.stats.glitches += 1
        self.events += 1
        self._glitch = (prev, prev_ms, jump, now_s)
        self.untrusted_since_s = min(self.untrusted_since_s, now_s)
        self._emit("warning", f"the vehicle's position estimate jumped {math.hypot(*jump):.2f} m without a "
                              "reset flag (glitch): not used, zero velocity")

    def _re_anchor(self, jump_ned: tuple[float, ...], how: str) -> None:
        """A flagged estimator reset moved the estimate by ``jump_ned`` (m, NED): measure from
        now on in the frame before the reset, so the path and the obstacles (given in that
        frame) stay where they were relative to the vehicle, which did not move."""
        self.stats.estimator_resets += 1
        self.events += 1
        self.shift_ned = tuple(self.shift_ned[i] + jump_ned[i] for i in range(3))
        n, e, d = jump_ned
        self._emit("warning", f"vehicle estimator reset ({how}): position jumped "
                              f"{math.hypot(*jump_ned):.2f} m (N {n:+.2f}, E {e:+.2f}, D {d:+.2f}); "
                              "path and obstacles re-anchored")
        self._settle_trust()

    def _settle_trust(self) -> None:
        if self.trusted:
            self.untrusted_since_s = math.inf
