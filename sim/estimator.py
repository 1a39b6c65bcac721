"""The simulated autopilot's state estimate: origin offset, resets, glitches, correlated error.

What a real EKF reports is not the truth in a takeoff-centred frame:

- **Origin.** LOCAL_POSITION_NED is relative to the estimator's origin, set where the EKF
  started (first GPS fix or boot point), not where the vehicle takes off; and the ground is
  not at z = 0 (baro / GPS height reference).  ArduPilot ``GCS_Common.cpp``
  ``send_local_position()`` -> ``AP_AHRS::get_relative_position_NED_origin``; PX4
  ``streams/LOCAL_POSITION_NED.hpp`` publishes ``vehicle_local_position`` as is, whose origin
  ``ekf2`` sets at the first GPS fix (``EKF2::UpdateGpsSample`` / ``setEkfGlobalOrigin``).
- **Resets.** On a GPS switch, yaw alignment or fusion restart the EKF *resets* its position:
  the estimate jumps, and PX4 counts it (``vehicle_local_position.xy_reset_counter``, sent as
  ODOMETRY.reset_counter in ``streams/ODOMETRY.hpp``); the position controllers shift their
  setpoints by the reset delta so the vehicle does not move (PX4
  ``MulticopterPositionControl::Run`` ``_setpoint_...reset`` handling; ArduPilot
  ``AC_PosControl::handle_ekf_xy_reset``).
- **Glitches.** A bad GPS fix pulls the estimate without any reset flag (``glitch``): the
  autopilot's own position hold then *moves* the vehicle by −Δ; ESTIMATOR_STATUS (PX4) /
  EKF_STATUS_REPORT (ArduPilot) show the position solution as bad meanwhile.
- **Heading resets.** Both EKFs reset their yaw in flight (``sim.yaw_resets``): PX4 EKF2 once
  after every takeoff to leave the ground's magnetic anomalies behind
  (``src/modules/ekf2/EKF/mag_control.cpp`` ``Ekf::controlMagFusion`` -> ``haglYawResetReq`` ->
  ``magReset`` -> ``resetQuatStateYaw``) and on a GPS-velocity emergency (``resetYawToEKFGSF``,
  "GPS emergency yaw reset"); each counts in ``reset_count.quat``, which ``EKF2::PublishOdometry``
  adds into ``vehicle_odometry.reset_counter``, sent as ODOMETRY.reset_counter
  (``streams/ODOMETRY.hpp``).  ArduPilot EKF3 re-aligns its yaw at 1.5 m and 5 m after takeoff
  (``AP_NavEKF3_MagFusion.cpp`` ``NavEKF3_core::controlMagYawReset``: "EKF3 IMU0 in-flight yaw
  alignment complete", "... ground mag anomaly, yaw re-aligned") and on an EKF-GSF emergency
  ("EKF3 IMU0 emergency yaw reset"); MAVLink carries no counter for it.  A reset corrects the
  heading: the estimate starts off by minus the resets' sum and each jumps it toward the truth;
  the vehicle itself does not turn (the yaw setpoint is shifted by the reset: PX4
  ``MulticopterPositionControl`` on ``heading_reset_counter``; ArduCopter ``check_ekf_reset``).
  With a clean compass (SITL) the takeoff re-alignment moves the heading by ~0, hence no reset by
  default.  The velocity loops close on the GPS-aided NED velocity, so a heading error does not
  misdirect the vehicle's velocity, only what the heading reads (and BODY_NED's rotation).
- **Correlated error.** The EKF's position error is coloured, not white: a first-order
  Gauss-Markov process, σ ``ekf_noise_pos_m``, correlation time ``ekf_noise_tau_s``.

Pure: time is an argument; seeded.  Frames: the offset is kept ENU (x east, y north, z up),
configured in NED as the wire shows it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import SimConfig

__all__ = ["Estimator", "EstimatorEvent", "parse_events", "parse_yaw_resets"]

_KINDS = ("reset", "glitch")


@dataclass(frozen=True, slots=True)
class EstimatorEvent:
    """A scripted jump of the estimate at ``t_s`` (s since start), ``delta_enu_m`` (3,) ENU."""

    t_s: float
    kind: str  # "reset" (flagged) or "glitch" (unflagged, temporary)
    delta_enu_m: tuple[float, float, float]


def parse_events(cfg: SimConfig) -> list[EstimatorEvent]:
    """``sim.estimator_events`` -> events sorted by time; ValueError naming a bad kind."""
    out = []
    for t, kind, dn, de, dd in cfg.estimator_events:
        if kind not in _KINDS:
            raise ValueError(f"sim.estimator_events: kind {kind!r} is not one of {', '.join(_KINDS)}")
        out.append(EstimatorEvent(float(t), kind, (float(de), float(dn), -float(dd))))
    return sorted(out, key=lambda e: e.t_s)


def parse_yaw_resets(cfg: SimConfig) -> list[tuple[float, float]]:
    """``sim.yaw_resets`` -> (t_s, Δψ ENU rad) sorted by time (the config's Δ is NED degrees, + toward
    east; ENU's ψ is CCW from east, so Δψ_enu = −Δψ_ned)."""
    return sorted((float(t), -math.radians(float(d))) for t, d in cfg.yaw_resets)


class Estimator:
    """Maps the true state (truth frame: ground at z = 0, start at the truth's x, y) to what the
    autopilot's EKF believes, in its local frame.

    Parameters
    ----------
    cfg
        ``origin_offset_m``, ``ground_z_m``, ``estimator_events``, ``glitch_duration_s``,
        ``ekf_noise_pos_m``, ``ekf_noise_tau_s``, ``yaw_resets`` are read.
    start_enu_m
        The true start position (3,) ENU; it appears at (north, east) = ``origin_offset_m`` and
        on the ground at z = ``ground_z_m`` (NED) in the local frame.
    seed
        Seed of the correlated error.
    """

    def __init__(self, cfg: SimConfig, start_enu_m: ArrayLike, *, seed: int = 0) -> None:
        start = np.asarray(start_enu_m, dtype=float).reshape(3)
        north, east = cfg.origin_offset_m
        local_start = np.array([east, north, -cfg.ground_z_m])
        #: truth -> local translation (3,) ENU, including flagged resets (not glitches)
        self.offset_enu_m = local_start - np.array([start[0], start[1], 0.0])
        self.events = parse_events(cfg)
        self.glitch_duration_s = cfg.glitch_duration_s
        self.sigma_m = cfg.ekf_noise_pos_m
        self.tau_s = cfg.ekf_noise_tau_s
        self.reset_counter = 0
        self.yaw_resets = parse_yaw_resets(cfg)
        #: estimated − true heading (rad, ENU): minus the resets still to come
        self.heading_error_rad = -sum(d for _, d in self.yaw_resets)
        self._glitches: list[tuple[float, NDArray[np.float64]]] = []  # (end time, delta)
        self._rng = np.random.default_rng(seed)
        self._err = self._rng.normal(0.0, 1.0, 3) * self.sigma_m if self.sigma_m > 0 else np.zeros(3)
        self._t = 0.0

    @property
    def ground_z_enu_m(self) -> float:
        """z (ENU, up) of the ground in the local frame, as the estimator believes (m)."""
        return float(self.offset_enu_m[2] + self.glitch_enu_m[2] + self._err[2])

    @property
    def glitch_enu_m(self) -> NDArray[np.float64]:
        """Sum of the active glitches (3,) ENU, m."""
        g = np.zeros(3)
        for _, d in self._glitches:
            g = g + d
        return g

    @property
    def error_enu_m(self) -> NDArray[np.float64]:
        """The estimate's position error (3,) ENU, m: the correlated error plus the active glitches
        (what the local position is off by beyond the origin offset and the flagged resets)."""
        return self.glitch_enu_m + self._err

    @property
    def healthy(self) -> bool:
        """False while a glitch is active (the EKF's position innovations fail)."""
        return not self._glitches

    def update(self, t_s: float) -> list[tuple[str, NDArray[np.float64]]]:
        """Advance to ``t_s`` (s since start): apply due events, expire glitches, step the error.

        Returns the events applied now as (kind, Δ ENU m), so the autopilot can shift its
        setpoints by a flagged reset as PX4 and ArduPilot do; a heading reset as ("yaw", [Δψ rad
        ENU, 0, 0]) (counted in :attr:`reset_counter` too, as PX4's ODOMETRY does).
        """
        dt = max(0.0, t_s - self._t)
        self._t = t_s
        applied: list[tuple[str, NDArray[np.float64]]] = []
        self._glitches = [(end, d) for end, d in self._glitches if end > t_s]
        while self.events and self.events[0].t_s <= t_s:
            ev = self.events.pop(0)
            d = np.array(ev.delta_enu_m)
            if ev.kind == "reset":
                self.offset_enu_m = self.offset_enu_m + d
                self.reset_counter = (self.reset_counter + 1) & 0xFF
            else:
                self._glitches.append((ev.t_s + self.glitch_duration_s, d))
            applied.append((ev.kind, d))
        while self.yaw_resets and self.yaw_resets[0][0] <= t_s:
            _, dpsi = self.yaw_resets.pop(0)
            self.heading_error_rad += dpsi
            self.reset_counter = (self.reset_counter + 1) & 0xFF
            applied.append(("yaw", np.array([dpsi, 0.0, 0.0])))
        if self.sigma_m > 0 and dt > 0:
            a = math.exp(-dt / self.tau_s)
            self._err = a * self._err + math.sqrt(1.0 - a * a) * self.sigma_m * self._rng.normal(0.0, 1.0, 3)
        return applied

    def local(self, state: ArrayLike) -> NDArray[np.float64]:
        """The estimate (8,) in the local frame of the true state x (8,) ENU/FLU (the heading off by
        :attr:`heading_error_rad`, the heading-frame velocities rotated with it: the EKF's world
        velocity is GPS-aided, the true one)."""
        x = np.asarray(state, dtype=float).copy()
        x[0:3] = x[0:3] + self.offset_enu_m + self.glitch_enu_m + self._err
        e = self.heading_error_rad
        if e != 0.0:  # the same world velocity (GPS-aided) in the heading frame it believes
            c, sn = math.cos(e), math.sin(e)
            u, v = float(x[4]), float(x[5])
            x[3], x[4], x[5] = x[3] + e, c * u + sn * v, -sn * u + c * v
        return x

    def to_truth(self, pos_local_enu_m: ArrayLike) -> NDArray[np.float64]:
        """A local-frame position (3,) ENU as a truth-frame position (the estimator's belief)."""
        return np.asarray(pos_local_enu_m, dtype=float) - self.offset_enu_m - self.glitch_enu_m - self._err
