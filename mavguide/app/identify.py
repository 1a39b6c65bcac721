"""``mavguide identify``: K, τ and the input delay per axis from flight logs, or from a safe flight.

Offline form: ``mavguide identify LOG… --out DIR [--axes x,y,z,yaw] [--window START:END]
[--write-config FILE] [--system-id N]``.  Logs:

- ``.tlog`` (the daemon's ``flight.tlog``, MAVProxy, QGroundControl): commands are the
  SET_POSITION_TARGET_LOCAL_NED velocity setpoints sent to the vehicle, responses its
  LOCAL_POSITION_NED velocities (rotated into the heading frame with ATTITUDE.yaw) and
  ATTITUDE.yawspeed; only setpoints sent while the vehicle's HEARTBEAT says OFFBOARD / GUIDED
  (before and after the setpoint) and it is not landed are used.  Times: the log's own
  per-frame timestamps, so the identified delay is the whole loop seen from the logger
  (uplink + vehicle + downlink).
- ``guidance.csv`` of the daemon: the logged command and the state of each guided tick (10 Hz;
  coarser than the tlog, used only when no tlog is given).
- PX4 ``.ulg`` (extra ``[ulog]``, pyulog): ``trajectory_setpoint`` velocities and yawspeed vs
  ``vehicle_local_position`` (vx, vy, vz, heading) and ``vehicle_angular_velocity`` (z), while
  ``vehicle_status.nav_state`` is OFFBOARD; times on the vehicle's clock.
- a directory: its ``flight.tlog``, else its ``guidance.csv``.

Outputs in ``--out``: ``model.toml`` (a ``[model]`` snippet), ``identify.json`` and
``identify.txt`` (the report), ``identify_AXIS.png`` (measured vs predicted).
Frames: every NED/FRD quantity becomes ENU/FLU through :mod:`mavguide.link.frames`.

Flight form: ``mavguide identify --udp HOST:PORT --config FILE --out DIR``: the daemon flies
:class:`mavguide.control.excitation.Excitation` (every failsafe of the daemon in force), then
the offline form runs on the flight's own ``flight.tlog``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mavguide.config import Config, ConfigError, ModelParams, from_dict
from mavguide.control.sysid import (
    AXES,
    AxisData,
    AxisFit,
    FitOptions,
    MixedVehiclesError,
    NoCommandsError,
    SysidError,
    fit_axis,
)
from mavguide.link.frames import VelocitySetpoint, body_velocity_from_ned, setpoint_to_command, yaw_ned_to_enu
from mavguide.link.messages import AUTOPILOT_COMPONENT_ID
from mavguide.link.modes import Flavour, is_guided_mode

__all__ = [
    "LogData",
    "Report",
    "actuation_delay",
    "identify",
    "merge_keys",
    "merge_model",
    "model_snippet",
    "read_guidance_csv",
    "read_log",
    "read_logs",
    "read_tlog",
    "read_ulog",
    "write_outputs",
]

log = logging.getLogger(__name__)

#: SET_POSITION_TARGET_LOCAL_NED.type_mask bits (MAVLink POSITION_TARGET_TYPEMASK)
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_YAW_RATE = 1 << 11
_LANDED_ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND
_PX4_NAV_STATE_OFFBOARD = 14  # vehicle_status.nav_state (PX4 msg/VehicleStatus.msg)


@dataclass(frozen=True, slots=True)
class LogData:
    """Commands and responses of the four axes from one or more logs, on one clock (s).

    ``cmd_t_s`` (n,) and ``cmd`` (n, 4) heading-frame FLU commands (m/s, rad/s CCW; NaN for an
    axis a setpoint does not command); ``vel_t_s`` (m,) and ``vel`` (m, 3) measured FLU
    velocities; ``rate_t_s`` (k,) and ``rate`` (k,) measured yaw rate (rad/s CCW).
    ``start_s`` is the first time in the log (the origin of ``--window``).
    """

    source: str
    kind: str
    start_s: float
    cmd_t_s: NDArray[np.float64]
    cmd: NDArray[np.float64]
    vel_t_s: NDArray[np.float64]
    vel: NDArray[np.float64]
    rate_t_s: NDArray[np.float64]
    rate: NDArray[np.float64]
    vehicle: str = ""
    link_rtt_s: float = math.nan  # median TIMESYNC round trip in the log (s; NaN: none logged)

    def axis(self, name: str, window_s: tuple[float, float] | None = None) -> AxisData:
        """:class:`AxisData` of axis ``name`` (x, y, z, yaw), optionally within a window (s from start)."""
        i = AXES.index(name)
        tm, m = (self.rate_t_s, self.rate) if name == "yaw" else (self.vel_t_s, self.vel[:, i])
        tc, c = self.cmd_t_s, self.cmd[:, i]
        if window_s is not None:
            lo, hi = self.start_s + window_s[0], self.start_s + window_s[1]
            sc, sm = (tc >= lo) & (tc <= hi), (tm >= lo) & (tm <= hi)
            tc, c, tm, m = tc[sc], c[sc], tm[sm], m[sm]
        if not np.any(np.isfinite(c)):
            raise NoCommandsError(f"{self.source}: no {name} commands"
                                  + (" in the window" if window_s is not None else ""))
        return AxisData.build(name, tc, c, tm, m)

    def shifted(self, dt_s: float) -> LogData:
        """The same data with every time moved by ``dt_s``."""
        return dataclasses.replace(self, start_s=self.start_s + dt_s, cmd_t_s=self.cmd_t_s + dt_s,
                                   vel_t_s=self.vel_t_s + dt_s, rate_t_s=self.rate_t_s + dt_s)

    @property
    def end_s(self) -> float:
        """Last time in the data (s)."""
        ends = [a[-1] for a in (self.cmd_t_s, self.vel_t_s, self.rate_t_s) if a.size]
        return float(max(ends)) if ends else self.start_s


def _arr(x: list[float] | list[list[float]], cols: int = 0) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if cols and a.size == 0:
        return np.zeros((0, cols))
    return a


def _unwrap_interp(t: NDArray[np.float64], t_src: NDArray[np.float64], yaw_src: NDArray[np.float64]
                   ) -> NDArray[np.float64]:
    """Yaw (rad) at times ``t``, linearly interpolated on the unwrapped source yaw."""
    if t_src.size == 0:
        return np.full(t.shape, np.nan)
    return np.interp(t, t_src, np.unwrap(yaw_src))


# --------------------------------------------------------------------------- tlog


def read_tlog(path: str | Path, *, system_id: int | None = None) -> LogData:
    """Read a MAVLink telemetry log (``struct('>Q', t_us) + frame`` records, pymavlink's format).

    ``system_id`` picks the vehicle when the log holds several; raises
    :class:`MixedVehiclesError` when it does and none is given, :class:`NoCommandsError` when no
    velocity setpoint was sent to the vehicle while it flew in OFFBOARD / GUIDED.
    """
    from pymavlink import mavutil

    p = Path(path)
    if not p.is_file():
        raise SysidError(f"{p}: no such log file")
    types = ["HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "SET_POSITION_TARGET_LOCAL_NED",
             "EXTENDED_SYS_STATE", "TIMESYNC"]
    try:
        conn = mavutil.mavlink_connection(str(p), dialect="ardupilotmega", notimestamps=False)
    except Exception as exc:  # pymavlink raises assorted errors for unreadable files
        raise SysidError(f"{p}: cannot open as a MAVLink log: {exc}") from None
    pos: dict[int, list[list[float]]] = {}
    att: dict[int, list[list[float]]] = {}
    hb: dict[int, list[tuple[float, int, int]]] = {}
    landed: dict[int, list[tuple[float, int]]] = {}
    sp: list[tuple[float, int, Any]] = []
    # TIMESYNC: only the logger side's requests (tc1 = 0) by ts1 (its send time) and the vehicle's
    # answers by system (time, echoed ts1).  An autopilot's own requests (PX4 10 Hz, ArduPilot every
    # 10 s) and the logger's answers to them are not the link's round trip: they would pair a
    # request received with the answer sent right after it (≈ 0 s); mavguide's answers even carry
    # the vehicle's system id, so they are told apart by component (the autopilot's is 1)
    ts_req: dict[int, float] = {}
    ts_ans: dict[int, list[tuple[float, int]]] = {}
    t_first = math.nan
    try:
        while True:
            try:
                m = conn.recv_match(type=types)
            except Exception as exc:  # a corrupt frame pymavlink cannot skip
                log.warning("%s: stopped reading at a corrupt record: %s", p, exc)
                break
            if m is None:
                break
            t = float(getattr(m, "_timestamp", math.nan))
            if not math.isfinite(t):
                continue
            if not math.isfinite(t_first):
                t_first = t
            src, comp = m.get_srcSystem(), m.get_srcComponent()
            typ = m.get_type()
            if typ == "HEARTBEAT":
                # the vehicle: an autopilot's heartbeat (not a GCS / companion / camera)
                if m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID and m.type not in (
                        mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                    hb.setdefault(src, []).append((t, int(m.autopilot), int(m.custom_mode)))
            elif typ == "LOCAL_POSITION_NED":
                pos.setdefault(src, []).append([t, m.vx, m.vy, m.vz])
            elif typ == "ATTITUDE":
                att.setdefault(src, []).append([t, m.yaw, m.yawspeed])
            elif typ == "EXTENDED_SYS_STATE":
                landed.setdefault(src, []).append((t, int(m.landed_state)))
            elif typ == "SET_POSITION_TARGET_LOCAL_NED":
                sp.append((t, comp, m))
            elif typ == "TIMESYNC":
                if int(m.tc1) == 0:
                    if comp != AUTOPILOT_COMPONENT_ID:
                        ts_req.setdefault(int(m.ts1), t)
                elif comp == AUTOPILOT_COMPONENT_ID:
                    ts_ans.setdefault(src, []).append((t, int(m.ts1)))
    finally:
        conn.close()
    vehicles = sorted(set(pos) | set(hb))
    if system_id is not None:
        if system_id not in vehicles:
            raise SysidError(f"{p}: no telemetry from system {system_id}; systems in the log: "
                             f"{', '.join(map(str, vehicles)) or 'none'}")
        vid = system_id
    else:
        with_pos = sorted(pos)
        if len(with_pos) > 1:
            raise MixedVehiclesError(f"{p}: telemetry of {len(with_pos)} vehicles (systems "
                                     f"{', '.join(map(str, with_pos))}); pick one with --system-id")
        if not with_pos:
            raise SysidError(f"{p}: no LOCAL_POSITION_NED in the log (not a flight log, or not MAVLink)")
        vid = with_pos[0]
    if vid not in pos or vid not in att:
        raise SysidError(f"{p}: system {vid} sent no LOCAL_POSITION_NED or no ATTITUDE")
    pa, aa = _arr(pos[vid]), _arr(att[vid])
    pa, aa = pa[np.argsort(pa[:, 0], kind="stable")], aa[np.argsort(aa[:, 0], kind="stable")]
    beats = sorted(hb.get(vid, []))
    if not beats:
        raise SysidError(f"{p}: no HEARTBEAT of system {vid}: its flight mode is unknown")
    hb_t = np.array([b[0] for b in beats])
    hb_guided = np.array([is_guided_mode(_autopilot(b[1]), b[2]) for b in beats])
    ls = sorted(landed.get(vid, []))
    ls_t = np.array([x[0] for x in ls])
    ls_v = np.array([x[1] for x in ls])
    targets = {int(m.target_system) for _, _, m in sp}
    cmd_t: list[float] = []
    cmd: list[list[float]] = []
    att_t, att_yaw = aa[:, 0], aa[:, 1]
    for t, _comp, m in sp:
        if int(m.target_system) not in (0, vid):
            continue
        mask = int(m.type_mask)
        if mask & _IGNORE_VEL == _IGNORE_VEL or (mask & _IGNORE_POS) != _IGNORE_POS:
            continue  # not a pure velocity setpoint
        i = int(np.searchsorted(hb_t, t))
        if i == 0 or i >= hb_t.size or not (hb_guided[i - 1] and hb_guided[i]):
            continue  # the vehicle was not (certainly) in OFFBOARD / GUIDED: it did not follow
        j = int(np.searchsorted(ls_t, t))
        if j > 0 and ls_v[j - 1] == _LANDED_ON_GROUND:
            continue
        yaw_ned = float(_unwrap_interp(np.array([t]), att_t, att_yaw)[0])
        setp = VelocitySetpoint(int(m.coordinate_frame), float(m.vx), float(m.vy), float(m.vz),
                                float(m.yaw_rate))
        try:
            u = setpoint_to_command(setp, yaw_ned_to_enu(yaw_ned))
        except ValueError:
            continue  # a frame the autopilots do not accept for velocities
        if mask & _IGNORE_YAW_RATE:
            u[3] = math.nan
        cmd_t.append(t)
        cmd.append([float(v) for v in u])
    if not cmd_t:
        others = f" (setpoints addressed to systems {sorted(targets)})" if targets - {0, vid} else ""
        raise NoCommandsError(f"{p}: no velocity setpoints to system {vid} while it flew in OFFBOARD/GUIDED"
                              + others)
    vel_body = body_velocity_from_ned(pa[:, 1:4], _unwrap_interp(pa[:, 0], att_t, att_yaw))
    ap = beats[-1][1]
    # the link's round trips as the logger saw them (the daemon's tlog holds both directions)
    rtts = [t - ts_req[ts1] for t, ts1 in ts_ans.get(vid, [])
            if ts1 in ts_req and 0.0 <= t - ts_req[ts1] < 2.0]
    return LogData(
        source=str(p), kind="tlog", start_s=t_first, cmd_t_s=_arr(cmd_t), cmd=_arr(cmd, 4),
        vel_t_s=pa[:, 0], vel=vel_body, rate_t_s=att_t, rate=-aa[:, 2],
        vehicle=f"system {vid} ({_autopilot(ap)})",
        link_rtt_s=float(np.median(rtts)) if rtts else math.nan,
    )


def _autopilot(mav_autopilot: int) -> Flavour:
    """HEARTBEAT.autopilot -> the mode convention (MAV_AUTOPILOT_ARDUPILOTMEGA = 3, else PX4's)."""
    return "ardupilot" if mav_autopilot == 3 else "px4"


# --------------------------------------------------------------------------- guidance.csv


def read_guidance_csv(path: str | Path) -> LogData:
    """Read the daemon's ``guidance.csv``: command ``u_*`` and state ``u, v, w, r`` of each guided tick."""
    p = Path(path)
    if not p.is_file():
        raise SysidError(f"{p}: no such log file")
    need = {"t_wall_s", "action", "u", "v", "w", "r", "u_x", "u_y", "u_z", "u_psi"}
    try:
        with p.open(newline="") as fh:
            rd = csv.DictReader(fh)
            if rd.fieldnames is None or not need <= set(rd.fieldnames):
                missing = sorted(need - set(rd.fieldnames or ()))
                raise SysidError(f"{p}: not a guidance.csv (missing columns {', '.join(missing)})")
            rows = list(rd)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise SysidError(f"{p}: cannot read as CSV: {exc}") from None

    def num(row: dict[str, str], k: str) -> float:
        try:
            return float(row[k])
        except (TypeError, ValueError):
            return math.nan

    t = np.array([num(r, "t_wall_s") for r in rows])
    guided = np.array([r["action"] == "guide" for r in rows], dtype=bool)
    u = np.array([[num(r, k) for k in ("u_x", "u_y", "u_z", "u_psi")] for r in rows]).reshape(-1, 4)
    x = np.array([[num(r, k) for k in ("u", "v", "w", "r")] for r in rows]).reshape(-1, 4)
    if not np.any(guided & np.all(np.isfinite(u), axis=1)):
        raise NoCommandsError(f"{p}: no guided tick with a command")
    # the state of a tick was measured before its command: it is a response sample of earlier ticks
    start = float(np.nanmin(t)) if np.any(np.isfinite(t)) else 0.0
    return LogData(source=str(p), kind="guidance.csv", start_s=start, cmd_t_s=t[guided], cmd=u[guided],
                   vel_t_s=t, vel=x[:, 0:3], rate_t_s=t, rate=x[:, 3], vehicle="")


# --------------------------------------------------------------------------- ULog


def read_ulog(path: str | Path) -> LogData:
    """Read a PX4 ULog through pyulog (``pip install 'mavguide[ulog]'``)."""
    p = Path(path)
    if not p.is_file():
        raise SysidError(f"{p}: no such log file")
    try:
        from pyulog import ULog
    except ImportError:
        raise SysidError("reading .ulg needs pyulog: pip install 'mavguide[ulog]'") from None
    names = ["trajectory_setpoint", "vehicle_local_position", "vehicle_angular_velocity", "vehicle_status"]
    try:
        ulog = ULog(str(p), names)
    except Exception as exc:  # pyulog raises ULogException, struct.error, ... for bad files
        raise SysidError(f"{p}: cannot read as a ULog: {exc}") from None
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    for need in ("trajectory_setpoint", "vehicle_local_position", "vehicle_angular_velocity"):
        if need not in data:
            if need == "trajectory_setpoint":
                raise NoCommandsError(f"{p}: no trajectory_setpoint topic (no offboard setpoints logged)")
            raise SysidError(f"{p}: no {need} topic")

    def field(d: dict[str, NDArray[Any]], *names: str) -> NDArray[np.float64]:
        for n in names:
            if n in d:
                return np.asarray(d[n], dtype=float)
        raise SysidError(f"{p}: missing field {' / '.join(names)}")

    ts = data["trajectory_setpoint"]
    tc = field(ts, "timestamp") * 1e-6
    vc = np.column_stack([field(ts, f"velocity[{i}]", k) for i, k in enumerate(("vx", "vy", "vz"))])
    yr = field(ts, "yawspeed")
    lp = data["vehicle_local_position"]
    tv = field(lp, "timestamp") * 1e-6
    vv = np.column_stack([field(lp, k) for k in ("vx", "vy", "vz")])
    hd = field(lp, "heading")
    av = data["vehicle_angular_velocity"]
    tr = field(av, "timestamp") * 1e-6
    rz = field(av, "xyz[2]")
    keep = np.ones(tc.size, dtype=bool)
    if "vehicle_status" in data:
        vs = data["vehicle_status"]
        st_t, nav = field(vs, "timestamp") * 1e-6, field(vs, "nav_state")
        i = np.searchsorted(st_t, tc, side="right") - 1
        keep = (i >= 0) & (nav[np.clip(i, 0, None)] == _PX4_NAV_STATE_OFFBOARD)
    ok_h = np.isfinite(hd)
    yaw_c = _unwrap_interp(tc, tv[ok_h], hd[ok_h])
    # trajectory_setpoint velocities are local NED; yawspeed is the NED yaw rate (CW+)
    cmd = np.full((tc.size, 4), np.nan)
    cmd[:, 0:3] = body_velocity_from_ned(vc, yaw_c)
    cmd[:, 3] = -yr
    keep &= np.all(np.isfinite(cmd[:, 0:3]), axis=1)
    if not np.any(keep):
        raise NoCommandsError(f"{p}: no finite trajectory_setpoint velocities while in OFFBOARD")
    vel = body_velocity_from_ned(vv, _unwrap_interp(tv, tv[ok_h], hd[ok_h]))
    start = float(min(tc.min(), tv.min(), tr.min()))
    return LogData(source=str(p), kind="ulog", start_s=start, cmd_t_s=tc[keep], cmd=cmd[keep],
                   vel_t_s=tv, vel=vel, rate_t_s=tr, rate=-rz, vehicle="PX4 (ULog)")


# --------------------------------------------------------------------------- dispatch


def read_log(path: str | Path, *, system_id: int | None = None) -> LogData:
    """One log by its suffix; a directory means its ``flight.tlog`` (else ``guidance.csv``)."""
    p = Path(path)
    if p.is_dir():
        for name in ("flight.tlog", "guidance.csv"):
            if (p / name).is_file():
                return read_log(p / name, system_id=system_id)
        raise SysidError(f"{p}: a directory without flight.tlog or guidance.csv")
    suffix = p.suffix.lower()
    if suffix == ".tlog":
        return read_tlog(p, system_id=system_id)
    if suffix == ".csv":
        return read_guidance_csv(p)
    if suffix == ".ulg":
        return read_ulog(p)
    if not p.exists():
        raise SysidError(f"{p}: no such log file")
    raise SysidError(f"{p}: unknown log type {suffix or '(no suffix)'}; expected .tlog, .csv or .ulg")


def read_logs(paths: Sequence[str | Path], *, system_id: int | None = None) -> list[LogData]:
    """Several logs, each moved in time to start 60 s after the previous one ends (no overlap)."""
    if not paths:
        raise SysidError("no log given")
    out: list[LogData] = []
    for path in paths:
        d = read_log(path, system_id=system_id)
        if out and d.start_s < out[-1].end_s + 60.0:
            d = d.shifted(out[-1].end_s + 60.0 - d.start_s)
        out.append(d)
    return out


# --------------------------------------------------------------------------- fit and report


@dataclass(frozen=True, slots=True)
class Report:
    """Fits per axis (``fits``), failures per axis (``errors``), the logs used."""

    fits: dict[str, AxisFit]
    errors: dict[str, str]
    sources: tuple[str, ...]
    vehicle: str

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {"sources": list(self.sources), "vehicle": self.vehicle,
                "axes": {a: f.as_dict() for a, f in self.fits.items()}, "errors": self.errors}


def _concat(parts: list[AxisData]) -> AxisData:
    return AxisData.build(parts[0].axis, np.concatenate([p.t_cmd_s for p in parts]),
                          np.concatenate([p.cmd for p in parts]), np.concatenate([p.t_meas_s for p in parts]),
                          np.concatenate([p.meas for p in parts]))


def identify(logs: Sequence[LogData], axes: Sequence[str] = AXES, *,
             window_s: tuple[float, float] | None = None, opts: FitOptions | None = None) -> Report:
    """Fit every requested axis over all logs; an axis that cannot be fitted goes to ``errors``."""
    fits: dict[str, AxisFit] = {}
    errors: dict[str, str] = {}
    for a in axes:
        parts: list[AxisData] = []
        why: list[str] = []
        for d in logs:
            try:
                parts.append(d.axis(a, window_s))
            except SysidError as exc:
                why.append(str(exc))
        try:
            if not parts:
                raise NoCommandsError("; ".join(why))
            fits[a] = fit_axis(_concat(parts), opts)
        except SysidError as exc:
            errors[a] = str(exc)
    vehicles = sorted({d.vehicle for d in logs if d.vehicle})
    return Report(fits, errors, tuple(d.source for d in logs), ", ".join(vehicles))


def fit_options(cfg: Config) -> FitOptions:
    """The fit's options from ``[identify]``."""
    i = cfg.identify
    return FitOptions(max_delay_s=i.max_delay_s, min_excitation=i.min_excitation)


def model_snippet(report: Report, base: ModelParams, link_latency_s: float | None = None) -> str:
    """``[model]`` (identified K, τ; ``base`` for the axes not identified) and ``[compensation]``
    actuation_delay_s (:func:`actuation_delay`) as TOML."""
    gain, tau = list(base.gain), list(base.tau_s)
    for a, f in report.fits.items():
        i = AXES.index(a)
        gain[i], tau[i] = f.gain, f.tau_s
    kept = [a for a in AXES if a not in report.fits]
    lines = ["# identified by `mavguide identify` from " + ", ".join(Path(s).name for s in report.sources)]
    if kept:
        lines.append(f"# not identified (kept): {', '.join(kept)}")
    if report.fits:
        lines.append("# input delay (s) seen by the logger: "
                     + ", ".join(f"{a} {f.delay_s:.3f}" for a, f in report.fits.items()))
    lines += ["[model]", "gain = [" + ", ".join(f"{g:.4g}" for g in gain) + "]",
              "tau_s = [" + ", ".join(f"{t:.4g}" for t in tau) + "]"]
    d = actuation_delay(report, link_latency_s)
    if d is not None:
        lines += ["[compensation]  # median delay less 2 × compensation.link_latency_s (uplink + downlink)",
                  f"actuation_delay_s = {d:.3f}"]
    return "\n".join(lines) + "\n"


_SECTION = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def _toml_number(v: float | Sequence[float]) -> str:
    if isinstance(v, int | float):
        return f"{float(v):.4g}"
    return "[" + ", ".join(f"{float(x):.4g}" for x in v) + "]"


def merge_keys(text: str, updates: dict[str, dict[str, float | Sequence[float]]],
               source: str = "<config>") -> str:
    """``text`` (a TOML config) with ``updates[section][key]`` set (numbers or arrays of numbers).

    Existing lines are replaced in place (their trailing comment kept), missing keys are added
    at the top of their section, missing sections at the end.  Comments and every other line
    are kept; the result is validated as a whole config (raises :class:`ConfigError`).
    """
    lines = text.splitlines()
    for section, keys in updates.items():
        start = next((i for i, ln in enumerate(lines)
                      if (m := _SECTION.match(ln)) and m.group(1).strip() == section), None)
        new = {k: f"{k} = {_toml_number(v)}" for k, v in keys.items()}
        if start is None:
            lines = [*lines, "", f"[{section}]  # identified by mavguide identify", *new.values()]
            continue
        end = next((i for i in range(start + 1, len(lines)) if _SECTION.match(lines[i])
                    or lines[i].lstrip().startswith("[[")), len(lines))
        body = lines[start + 1:end]
        done = set()
        for i, ln in enumerate(body):
            key = ln.split("=", 1)[0].strip() if "=" in ln and not ln.lstrip().startswith("#") else ""
            if key in new:
                value_part = ln.split("=", 1)[1]
                tail = value_part.split("]", 1)[-1] if "[" in value_part else value_part
                comment = tail[tail.index("#"):] if "#" in tail else ""
                body[i] = new[key] + (f"  {comment}" if comment else "")
                done.add(key)
        ins = [line for k, line in new.items() if k not in done]
        lines = [*lines[:start + 1], *ins, *body, *lines[end:]]
    merged = "\n".join(lines) + "\n"
    try:
        from_dict(tomllib.loads(merged), source=source)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: merging the identified keys produced invalid TOML: {exc}") from None
    return merged


def merge_model(text: str, gain: Sequence[float], tau_s: Sequence[float], source: str = "<config>") -> str:
    """``text`` with its ``[model]`` gain and tau_s set (or the section added): :func:`merge_keys`."""
    return merge_keys(text, {"model": {"gain": gain, "tau_s": tau_s}}, source)


def actuation_delay(report: Report, link_latency_s: float | None) -> float | None:
    """``compensation.actuation_delay_s`` from the identified delays: their median, less the uplink and
    downlink latency (2·``link_latency_s``, 0 when unset) the logger's clock also saw; None if no fit."""
    if not report.fits:
        return None
    d = float(np.median([f.delay_s for f in report.fits.values()]))
    return max(d - 2.0 * (link_latency_s or 0.0), 0.0)


def report_text(report: Report) -> str:
    """The human-readable report table."""
    veh = f"; vehicle: {report.vehicle}" if report.vehicle else ""
    lines = [f"logs: {', '.join(report.sources)}{veh}",
             f"{'axis':<5} {'K':>8} {'±95%':>7} {'τ (s)':>8} {'±95%':>7} {'delay (s)':>10} {'±95%':>7} "
             f"{'R²':>6} {'resid':>8} {'samples':>8}"]
    for a, f in report.fits.items():
        lines.append(f"{a:<5} {f.gain:8.4f} {f.gain_ci:7.4f} {f.tau_s:8.4f} {f.tau_ci_s:7.4f} "
                     f"{f.delay_s:10.4f} {f.delay_ci_s:7.4f} {f.r2:6.3f} {f.residual_rms:8.4f} "
                     f"{f.samples:8d}")
        lines += [f"      warning: {w}" for w in f.warnings]
    for a, e in report.errors.items():
        lines.append(f"{a:<5} not identified: {e}")
    return "\n".join(lines) + "\n"


def plot_axis(fit: AxisFit, path: Path) -> Path:
    """PNG: measured vs predicted response with the command, and the residual."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    unit = "rad/s" if fit.axis == "yaw" else "m/s"
    fig = Figure(figsize=(11, 6.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    t0 = float(fit.t_s[0]) if fit.t_s.size else 0.0
    sc = (fit.t_cmd_s >= t0 - 1.0) & (fit.t_cmd_s <= float(fit.t_s[-1]) + 1.0)
    ax1.step(fit.t_cmd_s[sc] - t0, fit.cmd[sc], where="post", color="0.6", lw=1, label="command")
    ax1.plot(fit.t_s - t0, fit.measured, ".", ms=2, color="C0", label="measured")
    ax1.plot(fit.t_s - t0, fit.predicted, "-", lw=1, color="C1",
             label=f"model: K {fit.gain:.3f}, τ {fit.tau_s:.3f} s, delay {fit.delay_s * 1e3:.0f} ms")
    ax1.set_ylabel(f"{fit.axis} [{unit}]")
    ax1.set_title(f"axis {fit.axis}: R² {fit.r2:.3f}, residual RMS {fit.residual_rms:.3g} {unit}, "
                  f"{fit.samples} samples")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(fit.t_s - t0, fit.measured - fit.predicted, ".", ms=2, color="C3")
    ax2.set_ylabel(f"residual [{unit}]")
    ax2.set_xlabel("t [s] from the first fitted sample (gaps: separate command segments)")
    ax2.grid(alpha=0.3)
    fig.savefig(path, dpi=100)
    return path


def write_outputs(report: Report, out: Path, base: ModelParams, *, plots: bool = True,
                  link_latency_s: float | None = None) -> list[Path]:
    """``model.toml``, ``identify.json``, ``identify.txt`` and one PNG per identified axis."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "model.toml", out / "identify.json", out / "identify.txt"]
    files[0].write_text(model_snippet(report, base, link_latency_s))
    files[1].write_text(json.dumps(report.as_dict(), indent=2, allow_nan=True))
    files[2].write_text(report_text(report))
    if plots:
        for a, f in report.fits.items():
            files.append(plot_axis(f, out / f"identify_{a}.png"))
    return files


def parse_window(text: str) -> tuple[float, float]:
    """``START:END`` (s from the log start; either side may be empty) -> (start, end)."""
    lo_s, sep, hi_s = text.partition(":")
    try:
        if not sep:
            raise ValueError
        lo = float(lo_s) if lo_s.strip() else 0.0
        hi = float(hi_s) if hi_s.strip() else math.inf
    except ValueError:
        raise SysidError(f"--window: expected START:END in seconds, got {text!r}") from None
    if not (math.isfinite(lo) and lo >= 0.0 and hi > lo):
        raise SysidError(f"--window {text!r}: need 0 <= START < END")
    return lo, hi


def parse_axes(text: str) -> tuple[str, ...]:
    """``x,y,z,yaw`` -> a tuple of axis names; raises :class:`SysidError` naming a bad one."""
    names = tuple(a.strip().lower() for a in text.split(",") if a.strip())
    bad = [a for a in names if a not in AXES]
    if bad or not names:
        raise SysidError(f"--axes: unknown axis {', '.join(bad) or '(none)'}; allowed: {', '.join(AXES)}")
    return names


def base_model(config_path: Path | None) -> ModelParams:
    """The [model] of ``config_path`` (or the defaults): the values of axes not identified."""
    if config_path is None or not config_path.exists():
        return ModelParams()
    from mavguide.config import load

    return load(config_path).model


# --------------------------------------------------------------------------- command line


def run_offline(paths: Sequence[str | Path], out: Path, *, axes: Sequence[str] = AXES,
                window_s: tuple[float, float] | None = None, write_config: Path | None = None,
                system_id: int | None = None, cfg: Config | None = None, plots: bool = True) -> Report:
    """The offline form end to end: read, fit, write the outputs, merge into ``write_config``.

    Raises :class:`SysidError` when no requested axis could be identified (the report is
    written first).
    """
    logs = read_logs(paths, system_id=system_id)
    if cfg is None:
        cfg = _config_or_default(write_config)
    report = identify(logs, axes, window_s=window_s, opts=fit_options(cfg))
    base = cfg.model
    lat = cfg.compensation.link_latency_s
    if lat is None:  # the daemon measures it over TIMESYNC: subtract the logged round trip
        rtts = [lg.link_rtt_s for lg in logs if math.isfinite(lg.link_rtt_s)]
        if rtts:
            lat = 0.5 * float(np.median(rtts))
            log.info("link latency from the log's TIMESYNC round trips: %.1f ms one way", lat * 1e3)
    write_outputs(report, out, base, plots=plots, link_latency_s=lat)
    if not report.fits:
        raise SysidError("no axis identified:\n" + "\n".join(f"  {a}: {e}" for a, e in report.errors.items()))
    if write_config is not None:
        gain, tau = list(base.gain), list(base.tau_s)
        for a, f in report.fits.items():
            i = AXES.index(a)
            gain[i], tau[i] = f.gain, f.tau_s
        bad = [a for a, f in report.fits.items() if not f.gain > 0.0]
        if bad:
            raise SysidError(f"not writing {write_config}: non-positive gain on {', '.join(bad)}")
        text = write_config.read_text() if write_config.exists() else ""
        updates: dict[str, dict[str, float | Sequence[float]]] = {"model": {"gain": gain, "tau_s": tau}}
        d = actuation_delay(report, lat)
        if d is not None:
            updates["compensation"] = {"actuation_delay_s": d}
        write_config.write_text(merge_keys(text, updates, source=str(write_config)))
        log.info("merged [model] gain, tau_s and compensation.actuation_delay_s into %s", write_config)
    return report


def _config_or_default(path: Path | None) -> Config:
    if path is not None and path.exists():
        from mavguide.config import load

        return load(path)
    return Config()


# --------------------------------------------------------------------------- identification flight


def flight_config(cfg: Config) -> Config:
    """The daemon's config for the identification flight; raises :class:`ConfigError` if unsafe.

    The excitation is translated to the engage point (``reference.origin = "engage"``), lasts
    the schedule plus 2 s of hold, and holds at the end.  Refused: an amplitude above
    ``controller.u_max`` (it would be clipped) or a nominal excursion (with the config's model
    gain) above 0.8·``identify.box_m``.
    """
    from mavguide.control.excitation import Excitation, nominal_excursion, schedule_length_s

    c = cfg.identify
    src = cfg.source
    for name in c.axes:
        i = AXES.index(name)
        if c.amplitude[i] > cfg.controller.u_max:
            raise ConfigError(f"{src}: key 'identify.amplitude[{i}]': {c.amplitude[i]:g} above "
                              f"controller.u_max = {cfg.controller.u_max:g}; allowed: <= u_max")
        if i < 3:
            reach = nominal_excursion(c, cfg.model.gain[i], i)
            if reach > 0.8 * c.box_m:
                raise ConfigError(
                    f"{src}: key 'identify.box_m': the {name} excitation moves about {reach:.2f} m "
                    f"(amplitude·K·step_s or amplitude·K/(π·chirp_f0_hz)), more than 0.8·box_m = "
                    f"{0.8 * c.box_m:.2f} m; lower identify.amplitude / step_s, raise chirp_f0_hz or box_m")
    # the daemon's own end of flight only as a backstop: the excitation reports done itself
    total = c.climb_timeout_s + schedule_length_s(c) + Excitation.FINAL_HOLD_S + 5.0
    ref = dataclasses.replace(cfg.reference, origin="engage", duration_s=total)
    svc = dataclasses.replace(cfg.service, on_finish="hold")
    # the excitation is the worker's controller: controller.law = "lbsc" would fly the loop's
    # fallback law instead, every tick flagged as a fallback
    ctl = dataclasses.replace(cfg.controller, law="nmpc")
    # the excitation's commands (and its zero-velocity holds) go out as designed: no correction by
    # an estimated disturbance, which the excitation itself would otherwise feed
    comp = dataclasses.replace(cfg.compensation, disturbance=False)
    return dataclasses.replace(cfg, reference=ref, service=svc, controller=ctl, compensation=comp)


def flight_controllers(fcfg: Config) -> tuple[Any, Any]:
    """(the worker's controller, the loop thread's fallback) of the identification flight: two
    :class:`~mavguide.control.excitation.Excitation` instances, one per thread."""
    from mavguide.control.excitation import Excitation

    return Excitation(fcfg), Excitation(fcfg)


def flight_outcome(exit_reason: str) -> str:
    """What ended the identification flight, from the daemon's exit reason: the excitation's own
    (complete, or its abort reason), a failsafe phase (``flight ended in phase takeover``), or
    the daemon's (``daemon exit (signal)``)."""
    if exit_reason.startswith("flight ended (") and exit_reason.endswith(")"):
        return f"flight ended in phase {exit_reason[len('flight ended ('):-1]}"
    if exit_reason == "flight finished":
        return "flight ended in phase finished (the daemon's duration backstop)"
    if exit_reason in ("", "signal", "stopped"):
        return f"daemon exit ({exit_reason or 'unknown'})"
    return exit_reason  # the excitation's: complete, or why it aborted


def run_flight(cfg: Config, out: Path, *, listen: tuple[str, int], udp_out: tuple[str, int] | None = None,
               engage: str = "pilot", system_id: int | None = None, axes: Sequence[str] = AXES,
               write_config: Path | None = None, plots: bool = True,
               stop_event: Any = None) -> Report:
    """Fly the identification flight through the daemon, then fit its own ``flight.tlog``.

    Ends after the schedule, on a box exit (zero velocity for 2 s, then the daemon stops), when the
    pilot takes over or the vehicle is lost, or on SIGINT/SIGTERM (or ``stop_event``).
    Raises :class:`SysidError` after writing the report (and without touching ``write_config``)
    when the excitation did not complete.
    """

    from mavguide.app.service import ServiceOptions, run_on_loop, serve
    from mavguide.control.excitation import COMPLETE, Excitation

    fcfg = flight_config(cfg)
    # one instance for the worker thread, one for the loop thread's fallback: no shared state;
    # the flight ends as an exit reason of the daemon's loop (Diagnostics.finished)
    worker, fallback = flight_controllers(fcfg)
    out.mkdir(parents=True, exist_ok=True)
    opts = ServiceOptions(listen=listen, udp_out=udp_out, engage=engage,  # type: ignore[arg-type]
                          system_id=system_id, log_dir=out, exit_after_finish_s=1.0, label="identify")

    async def fly() -> dict[str, Any]:
        return await serve(fcfg, opts, stop_event=stop_event, controller=worker,
                           fallback_controller=fallback)

    log.info("identification flight: axes %s, %.0f s of excitation inside ±%g m of the box centre",
             ",".join(fcfg.identify.axes), Excitation(fcfg).duration_s, fcfg.identify.box_m)
    extra = run_on_loop(fcfg, fly())
    tlog = out / "flight.tlog"
    exit_reason = str(extra.get("exit_reason") or "")
    complete = exit_reason == COMPLETE
    why = flight_outcome(exit_reason)
    if not complete:
        log.warning("identification flight incomplete: %s", why)
    flight = {"complete": complete, "ended": why, "aborted": "" if complete else why,
              "exit_reason": extra.get("exit_reason"), "final_phase": extra.get("final_phase"),
              "failsafe_reason": extra.get("failsafe_reason")}
    report: Report | None = None
    fit_error: SysidError | None = None
    try:
        report = run_offline([tlog], out, axes=axes, write_config=write_config if complete else None,
                             system_id=system_id, cfg=cfg, plots=plots)
    except SysidError as e:
        fit_error = e
    finally:
        js = out / "identify.json"
        data = json.loads(js.read_text()) if js.exists() else {}
        data["flight"] = flight
        js.write_text(json.dumps(data, indent=2, allow_nan=True))
    if not complete:
        fit = f"; fit of the data flown: {fit_error}" if fit_error else f"; report of the data flown in {out}"
        raise SysidError(f"identification flight incomplete: {why}{fit}")
    if fit_error is not None:
        raise fit_error
    assert report is not None
    return report
