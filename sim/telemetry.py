"""Telemetry the simulated autopilot sends: one builder per message id, and the stream schedule.

:data:`BUILDERS` maps a MAVLink message id to a function ``(vehicle, now, x) -> message`` that
reads the autopilot's public state (:class:`VehicleView`) and a state x (8,) ENU/FLU; the
same table answers MAV_CMD_REQUEST_MESSAGE and feeds the periodic streams
(:func:`default_streams`, changed by SET_MESSAGE_INTERVAL).  Pure: ``now`` is an argument.

MAVSDK ``telemetry_impl.cpp`` ``process_sys_status``: health = SYS_STATUS present & health
bits (gyro, accel, mag, GPS -> local/global position), armable = PREARM_CHECK health bit;
home OK once HOME_POSITION arrives (it re-requests it every 2 s until then).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import ardupilotmega as apm

from mavguide.config import SimConfig
from mavguide.link.codec import mavlink2
from mavguide.link.frames import enu_to_ned, state_to_mavlink
from mavguide.link.geo import to_global
from mavguide.link.modes import Flavour

__all__ = ["BUILDERS", "ID", "Outgoing", "Stream", "VehicleView", "build", "default_streams", "geodetic",
           "ground_velocity_ned"]

Msg = Any  # a pymavlink MAVLink_message


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A message to send: ``to="reply"`` goes to the sender of what caused it, ``"all"`` to
    every peer; ``delay_s``: it leaves the vehicle this much later (s; a serial line's queue
    and its own bytes, :class:`mavguide_sim.bandwidth.SerialTx`)."""

    msg: Msg
    to: Literal["reply", "all"] = "all"
    delay_s: float = 0.0


@dataclass(slots=True)
class Stream:
    """One periodic message: its default and current interval (s; <= 0 disabled), next due time."""

    default_interval_s: float
    interval_s: float  # <= 0: disabled
    next_s: float = 0.0


ID = {
    "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    "GPS_RAW_INT": mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    "GPS_GLOBAL_ORIGIN": mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "EXTENDED_SYS_STATE": mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "AUTOPILOT_VERSION": mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    "ODOMETRY": mavlink2.MAVLINK_MSG_ID_ODOMETRY,
    "ESTIMATOR_STATUS": mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    "EKF_STATUS_REPORT": apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    "TIMESYNC": mavlink2.MAVLINK_MSG_ID_TIMESYNC,
}

SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK



class VehicleView(Protocol):
    """What the builders read of the autopilot (:class:`mavguide_sim.autopilot.Autopilot`)."""

    cfg: SimConfig
    flavour: Flavour
    system_id: int
    armed: bool
    home_enu_m: NDArray[np.float64]
    ekf_healthy: bool
    reset_counter: int
    ekf_origin_set: bool
    failsafe: bool  # PX4 vehicle_status.failsafe: HEARTBEAT system_status CRITICAL while armed
    attitude_rp_rad: tuple[float, float]  # roll, pitch (rad, FRD)
    wind_enu_m_s: NDArray[np.float64]  # the wind (3,) ENU m/s in the EKF's velocity over ground
    firmware_version: tuple[int, int, int]

    @property
    def custom_mode(self) -> int: ...

    def time_boot_ms(self, now: float) -> int: ...

    def time_boot_ns(self, now: float) -> int: ...

    def on_ground(self, state: ArrayLike | None = None) -> bool: ...

    def landed_state(self) -> int: ...


Builder = Callable[[VehicleView, float, NDArray[np.float64]], Msg]


def default_streams(cfg: SimConfig, now: float) -> dict[int, Stream]:
    """The streams a freshly booted vehicle sends, first due at ``now`` (rate 0: off until
    SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM turns it on).

    ArduCopter: every stream-group message off here; :class:`mavguide_sim.streams.StreamSchedule`
    applies the SRn_* rates (``sim.sr_rates_hz``, 0 by default: ``GCS_MAVLink_Parameters.cpp``
    ``AP_MAV_DEFAULT_STREAM_RATE_*`` for Copter), and EXTENDED_SYS_STATE, in no stream group,
    stays off until SET_MESSAGE_INTERVAL asks for it.  HOME_POSITION is in no group either: ArduPilot
    sends it (with GPS_GLOBAL_ORIGIN) when home is set (``AP_AHRS::set_home``:
    ``GCS_SEND_MESSAGE(MSG_HOME)``), on request, or at the rate a SET_MESSAGE_INTERVAL asks."""
    if cfg.autopilot == "ardupilot":
        ardu = [(ID["HEARTBEAT"], 1.0), (ID["TIMESYNC"], timesync_rate_hz(cfg))]
        ardu += [(mid, 0.0) for mid in (ID["HOME_POSITION"], ID["SYS_STATUS"], ID["GPS_RAW_INT"],
                                         ID["GLOBAL_POSITION_INT"],
                                         ID["LOCAL_POSITION_NED"], ID["ATTITUDE"], ID["EKF_STATUS_REPORT"],
                                         ID["EXTENDED_SYS_STATE"])]
        return {mid: Stream(1.0 / hz if hz > 0 else 0.0, 1.0 / hz if hz > 0 else 0.0, float(now))
                for mid, hz in ardu}
    rates = [
        (ID["HEARTBEAT"], 1.0), (ID["SYS_STATUS"], 2.0), (ID["EXTENDED_SYS_STATE"], 2.0),
        (ID["GPS_RAW_INT"], 1.0), (ID["HOME_POSITION"], 0.5), (ID["GLOBAL_POSITION_INT"], 10.0),
        (ID["LOCAL_POSITION_NED"], cfg.local_position_rate_hz), (ID["ATTITUDE"], cfg.attitude_rate_hz),
    ]
    # PX4: ESTIMATOR_STATUS on (1 Hz); ODOMETRY (with reset_counter) only on request
    rates += [(ID["ESTIMATOR_STATUS"], 1.0), (ID["ODOMETRY"], 0.0)]
    rates.append((ID["TIMESYNC"], timesync_rate_hz(cfg)))
    out = {}
    for mid, hz in rates:
        iv = 1.0 / hz if hz > 0 else 0.0
        out[mid] = Stream(iv if iv > 0 else 1.0 / 30.0, iv, float(now))
    return out


def timesync_rate_hz(cfg: SimConfig) -> float:
    """How often the vehicle sends its own TIMESYNC request (Hz; 0 = never): ``sim.timesync_rate_hz``,
    by default the flavour's.  PX4 streams TIMESYNC at 10 Hz on an onboard (companion) link
    (``src/modules/mavlink/mavlink_main.cpp`` ``configure_streams_to_default``,
    ``MAVLINK_MODE_ONBOARD``); ArduPilot sends one every 10 s on every non-private link
    (``libraries/GCS_MAVLink/GCS_Common.cpp`` ``GCS_MAVLINK::update_receive``,
    ``_timesync_request.interval_ms``)."""
    if cfg.timesync_rate_hz is not None:
        return cfg.timesync_rate_hz
    return 10.0 if cfg.autopilot == "px4" else 0.1


def geodetic(cfg: SimConfig, pos_enu_m: NDArray[np.float64]) -> tuple[int, int, int]:
    """Local ENU position -> (lat degE7, lon degE7, alt mm AMSL) about the EKF origin
    (``sim.home_lat_deg`` …), projected as the flavour's stack projects (:mod:`mavguide.link.geo`)."""
    lat, lon = to_global((cfg.home_lat_deg, cfg.home_lon_deg), float(pos_enu_m[1]), float(pos_enu_m[0]),
                         cfg.autopilot)
    alt = cfg.home_alt_m + float(pos_enu_m[2])
    return round(lat * 1e7), round(lon * 1e7), round(alt * 1e3)


def heartbeat(v: VehicleView, now: float = 0.0, x: NDArray[np.float64] | None = None) -> Msg:
    """HEARTBEAT of component 1: QUADROTOR, our autopilot, mode, armed flag, status."""
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if v.armed:
        base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_AUTOPILOT_PX4 if v.flavour == "px4" else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base,
        v.custom_mode,
        _system_status(v),
        3,
    )


def _system_status(v: VehicleView) -> int:
    """HEARTBEAT system_status: PX4 ``streams/HEARTBEAT.hpp``: armed -> CRITICAL during a
    failsafe (``vehicle_status.failsafe``), else ACTIVE; disarmed STANDBY."""
    if not v.armed:
        return mavlink2.MAV_STATE_STANDBY
    return mavlink2.MAV_STATE_CRITICAL if v.failsafe else mavlink2.MAV_STATE_ACTIVE


def _sys_status(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    # PREARM_CHECK: enabled always, healthy when armable or armed (MAVSDK "is_armable")
    health = SENSORS | (PREARM if (v.armed or v.on_ground()) else 0)
    if not v.cfg.gps:
        health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    return mavlink2.MAVLink_sys_status_message(
        SENSORS | PREARM, SENSORS | PREARM, health, 250, 16200, 500, 90, 0, 0, 0, 0, 0, 0
    )


def _extended_sys_state(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    return mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED, v.landed_state())


def _autopilot_version(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    caps = (
        mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    )
    # flight_sw_version: major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL
    major, minor, patch = v.firmware_version
    ver = major << 24 | minor << 16 | patch << 8 | 255
    return mavlink2.MAVLink_autopilot_version_message(
        caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D41564755494445 + v.system_id
    )


def _home_position(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    lat, lon, alt = geodetic(v.cfg, v.home_enu_m)
    h_ned = enu_to_ned(v.home_enu_m)
    return mavlink2.MAVLink_home_position_message(
        lat, lon, alt, float(h_ned[0]), float(h_ned[1]), float(h_ned[2]),
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6) & 0xFFFFFFFFFFFFFFFF,
    )


def _gps_global_origin(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg | None:
    """The EKF origin (the local frame's 0, 0, 0): PX4 ``streams/GPS_GLOBAL_ORIGIN.hpp`` (the
    estimator's ``vehicle_local_position`` ref_lat/ref_lon/ref_alt), ArduPilot
    ``GCS_MAVLINK::send_gps_global_origin`` (``AP_AHRS::get_origin``); none without an origin."""
    if not v.ekf_origin_set:
        return None
    lat, lon, alt = geodetic(v.cfg, np.zeros(3))
    return mavlink2.MAVLink_gps_global_origin_message(lat, lon, alt, int(now * 1e6) & 0xFFFFFFFFFFFFFFFF)


def ground_velocity_ned(v: VehicleView, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The velocity over ground (3,) NED m/s every velocity field reports: R(ψ)·v of the state x
    (8,) plus the wind (``v.wind_enu_m_s``, which :mod:`mavguide_sim.vehicle` adds to η̇ alone).

    An autopilot reports its estimator's velocity, and the estimator's velocity state is the
    velocity over ground: PX4 EKF2's NED velocity -> ``vehicle_local_position`` vx/vy/vz ->
    ``src/modules/mavlink/streams/LOCAL_POSITION_NED.hpp`` ``MavlinkStreamLocalPositionNED::send``
    (``msg.vx = lpos.vx``; GLOBAL_POSITION_INT reads the same topic, ODOMETRY EKF2's
    ``vehicle_odometry``, the same NED velocity); ArduPilot
    ``libraries/GCS_MAVLink/GCS_Common.cpp`` ``GCS_MAVLINK::send_local_position``
    (``AP::ahrs().get_velocity_NED``, the EKF's NED velocity).  GPS_RAW_INT's speed and course are
    over ground by definition."""
    return state_to_mavlink(x).vel_ned_m_s + enu_to_ned(np.asarray(v.wind_enu_m_s, dtype=float))


def _local_position_ned(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg | None:
    if not v.ekf_origin_set:
        # ArduPilot GCS_Common.cpp send_local_position: nothing without get_relative_position_NED_origin
        return None
    p, vel = enu_to_ned(x[0:3]), ground_velocity_ned(v, x)
    return mavlink2.MAVLink_local_position_ned_message(v.time_boot_ms(now), *map(float, p), *map(float, vel))


def _attitude(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    kin = state_to_mavlink(x)
    # roll and pitch: the tilt the autopilot's last command needs (model (1) neglects them; the
    # autopilot derives them from the acceleration); yawspeed is the FRD body rate
    roll, pitch = v.attitude_rp_rad
    return mavlink2.MAVLink_attitude_message(
        v.time_boot_ms(now), float(roll), float(pitch), kin.yaw_ned_rad, 0.0, 0.0, kin.yawspeed_frd_rad_s
    )


def _global_position_int(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg | None:
    if not v.cfg.gps:
        return None  # no global position estimate: PX4 / ArduPilot do not send it
    kin = state_to_mavlink(x)
    lat, lon, alt = geodetic(v.cfg, x[0:3])
    hdg = round(math.degrees(kin.yaw_ned_rad) * 100.0) % 36000
    return mavlink2.MAVLink_global_position_int_message(
        v.time_boot_ms(now), lat, lon, alt, round(float(x[2] - v.home_enu_m[2]) * 1e3),
        *(round(float(c) * 100.0) for c in ground_velocity_ned(v, x)), hdg,
    )


def _gps_raw_int(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    v_ned = ground_velocity_ned(v, x)
    lat, lon, alt = geodetic(v.cfg, x[0:3])
    speed = float(np.hypot(v_ned[0], v_ned[1]))
    cog = round(math.degrees(math.atan2(v_ned[1], v_ned[0])) * 100.0) % 36000
    if not v.cfg.gps:
        return mavlink2.MAVLink_gps_raw_int_message(
            int(now * 1e6), mavlink2.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0,
        )
    return mavlink2.MAVLink_gps_raw_int_message(
        int(now * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 70, 110, round(speed * 100.0), cog, 14,
    )


_EST_OK = (
    mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ | mavlink2.ESTIMATOR_VELOCITY_VERT
    | mavlink2.ESTIMATOR_POS_HORIZ_REL | mavlink2.ESTIMATOR_POS_VERT_ABS
    | mavlink2.ESTIMATOR_PRED_POS_HORIZ_REL
)
_EST_ABS = mavlink2.ESTIMATOR_POS_HORIZ_ABS | mavlink2.ESTIMATOR_PRED_POS_HORIZ_ABS


def _estimator_flags(v: VehicleView) -> int:
    """ESTIMATOR_STATUS / EKF_STATUS_REPORT flags (the two enums share the bit values)."""
    flags = _EST_OK | (_EST_ABS if v.cfg.gps else 0)
    if not v.ekf_healthy:  # a glitch: position innovations rejected, GPS flagged
        flags &= ~(mavlink2.ESTIMATOR_POS_HORIZ_REL | mavlink2.ESTIMATOR_POS_HORIZ_ABS)
        flags |= mavlink2.ESTIMATOR_GPS_GLITCH
    return flags


def _estimator_status(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    # PX4 streams/ESTIMATOR_STATUS.hpp: test ratios > 1 mean a rejected measurement
    ratio, acc_m = (0.2, 0.5) if v.ekf_healthy else (3.0, 5.0)
    return mavlink2.MAVLink_estimator_status_message(
        int(now * 1e6), _estimator_flags(v), 0.1, ratio, 0.1, 0.1, 0.0, 0.0, acc_m, 0.8,
    )


def _ekf_status_report(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    # ArduPilot AP_NavEKF3_Outputs.cpp send_status_report: variances are test ratios (> 1 bad)
    # (an ardupilotmega-dialect message: a common-dialect reader drops it as unknown)
    var = 0.1 if v.ekf_healthy else 1.5
    flags = _estimator_flags(v)
    if not v.ekf_healthy:
        flags = (flags & ~mavlink2.ESTIMATOR_GPS_GLITCH) | apm.EKF_GPS_GLITCHING
    return apm.MAVLink_ekf_status_report_message(flags, 0.1, var, 0.1, 0.05, 0.0, 0.0)


def _odometry(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    """PX4 ``streams/ODOMETRY.hpp``: pose in MAV_FRAME_LOCAL_NED, velocity in the body frame
    (child MAV_FRAME_BODY_FRD: ``vehicle_odometry``'s NED velocity over ground rotated into the
    body, ``MavlinkStreamOdometry::send``: ``R_body_to_local.transpose()`` of vx/vy/vz),
    ``reset_counter`` = the local position's reset count."""
    kin = state_to_mavlink(x)
    half = 0.5 * kin.yaw_ned_rad
    q = [math.cos(half), 0.0, 0.0, math.sin(half)]  # roll = pitch = 0
    vn, ve, vd = (float(c) for c in ground_velocity_ned(v, x))
    cy, sy = math.cos(kin.yaw_ned_rad), math.sin(kin.yaw_ned_rad)
    v_frd = (cy * vn + sy * ve, -sy * vn + cy * ve, vd)  # NED -> FRD by yaw alone (roll = pitch = 0)
    nan21 = [float("nan")] * 21
    return mavlink2.MAVLink_odometry_message(
        int(now * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
        *map(float, kin.pos_ned_m), q, *v_frd, 0.0, 0.0, kin.yawspeed_frd_rad_s, nan21, nan21,
        v.reset_counter & 0xFF, mavlink2.MAV_ESTIMATOR_TYPE_NAIVE, 100 if v.ekf_healthy else 0,
    )


def _timesync_request(v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg:
    """The vehicle's TIMESYNC request: tc1 = 0, ts1 = its time since boot (ns, µs resolution).
    PX4 ``streams/TIMESYNC.hpp`` ``MavlinkStreamTimesync::send`` (``hrt_absolute_time() * 1000``);
    ArduPilot ``GCS_MAVLINK::send_timesync`` (``timesync_timestamp_ns``)."""
    return mavlink2.MAVLink_timesync_message(0, v.time_boot_ns(now))


#: message id -> builder; the messages this simulator can produce
BUILDERS: dict[int, Builder] = {
    ID["HEARTBEAT"]: heartbeat,
    ID["SYS_STATUS"]: _sys_status,
    ID["EXTENDED_SYS_STATE"]: _extended_sys_state,
    ID["AUTOPILOT_VERSION"]: _autopilot_version,
    ID["HOME_POSITION"]: _home_position,
    ID["GPS_GLOBAL_ORIGIN"]: _gps_global_origin,
    ID["LOCAL_POSITION_NED"]: _local_position_ned,
    ID["ATTITUDE"]: _attitude,
    ID["GLOBAL_POSITION_INT"]: _global_position_int,
    ID["GPS_RAW_INT"]: _gps_raw_int,
    ID["ESTIMATOR_STATUS"]: _estimator_status,
    ID["EKF_STATUS_REPORT"]: _ekf_status_report,
    ID["ODOMETRY"]: _odometry,
    ID["TIMESYNC"]: _timesync_request,
}


def build(mid: int, v: VehicleView, now: float, x: NDArray[np.float64]) -> Msg | None:
    """Message ``mid`` for vehicle ``v`` at ``now`` from state x (8,); None if not produced."""
    builder = BUILDERS.get(mid)
    return None if builder is None else builder(v, now, x)
