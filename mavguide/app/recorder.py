"""Flight logs of the daemon: ``flight.tlog``, ``guidance.csv``, ``loop_events.csv``, ``summary.json``,
``flight.png``.

- ``flight.tlog``: the standard telemetry log, both directions: per frame an 8-byte big-endian
  timestamp (µs since the Unix epoch) followed by the raw MAVLink frame, the format
  ``pymavlink.mavutil.mavlink_connection("x.tlog")`` reads (its ``mavlogfile``).
- ``guidance.csv``: one row per control tick: the tick's time and reference time, the reference
  time the logged state describes and the one the command was computed for
  (:class:`~mavguide.link.loop.TickRecord`), the measured state x, the reference x_r at the
  state's time (ENU/FLU), command u (FLU, z up, CCW), horizon N, the tick's solve wait and the
  solver's t_p, status, fallback, slack, V (14), clearance, phase and action.
- ``loop_events.csv``: every call of the shell into the guidance loop other than a received
  datagram (those are ``flight.tlog``'s, except the ones a tlog cannot delimit: garbage, a
  truncated frame, another component 191's frames; those are ``raw`` rows here), in order,
  with the loop clock's time in integer µs
  (:class:`LoopEventLog`): what :mod:`mavguide.app.replay` needs to feed the same
  :class:`~mavguide.link.loop.GuidanceLoop` the same events and get the same commands.
- ``summary.json``: ``{"runs": [{"label": ..., <the scenario summary keys>}], ...}`` computed
  over the guided ticks with :func:`summarize` (:func:`mavguide.control.metrics.summarize`, the
  definitions of the scenarios).
- ``flight.png``: path vs reference, altitude, position error and horizon (none under
  ``controller.law = "lbsc"``), commands and the certificate, V, obstacle clearance.

Memory stays flat for any flight length: no tick is kept in memory.  Each tick's columns that
summary.json and flight.png need go, in full float64 precision (guidance.csv rounds to 6
digits), to an unlinked scratch file in the log directory (:class:`TickSpool`, about 270 bytes a
tick; gone when the recorder closes or the process dies), read back memory-mapped at exit.
flight.png draws at most :data:`MAX_PLOT_POINTS` ticks per trace (decimated: every k-th tick)
except V, its bound and the certificate's marks, which are drawn for every tick.

File I/O only; no clock is read (times are arguments).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import struct
import subprocess
import sys
import tempfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

import numpy as np

from mavguide.config import ObstacleConfig, ReferenceConfig
from mavguide.control.metrics import SUMMARY_KEYS, progress_summary
from mavguide.control.metrics import summarize as summarize_arrays
from mavguide.link.loop import TickRecord  # one tick as logged (defined by the loop)
from mavguide.link.messages import COMPANION_COMPONENT_ID

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "EVENTS_HEADER", "RAW_EVENT", "SUMMARY_KEYS", "TICK_DTYPE", "FlightRecorder", "LoopEventLog",
    "TickRecord", "TickSpool", "TlogWriter", "frame_walk", "plot_flight", "raw_checksum", "read_csv",
    "read_law", "read_ticks", "summarize", "summarize_ticks", "tick_array", "tlog_delimits",
]

log = logging.getLogger(__name__)

MAX_PLOT_POINTS = 600
STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")
CSV_HEADER = (
    ["t_wall_s", "t_ref_s", "t_x_s", "t_law_s", "phase", "action"]
    + [f"{n}" for n in STATE_NAMES] + [f"{n}_ref" for n in STATE_NAMES]
    + ["u_x", "u_y", "u_z", "u_psi", "horizon", "solve_wait_ms", "t_p_ms", "status", "fallback",
       "slack", "lyapunov", "clearance_m", "reason", "cert_bound", "cert_scale",
       "theta", "v_theta", "contouring_m", "lag_m", "cert_v1", "t_horizon_ms"]
)


#: one tick as summary.json and flight.png use it (:func:`tick_array`): the :class:`TickRecord`
#: fields of the same names (``guide``: ``action == "guide"``; ``clearance_m`` NaN for None)
TICK_DTYPE = np.dtype([
    ("t_wall_s", "f8"), ("t_ref_s", "f8"), ("guide", "?"), ("fallback", "?"), ("horizon", "i8"),
    ("x", "f8", (8,)), ("x_ref", "f8", (8,)), ("u", "f8", (4,)), ("solve_wait_ms", "f8"),
    ("slack", "f8"), ("lyapunov", "f8"), ("clearance_m", "f8"), ("cert_bound", "f8"),
    ("cert_scale", "f8"), ("theta", "f8"), ("v_theta", "f8"), ("contouring_m", "f8"), ("lag_m", "f8"),
])


#: a :data:`TICK_DTYPE` row as ``struct`` packs it (the same bytes: native byte order, no padding)
_TICK_STRUCT = struct.Struct("=dd??q8d8d4d10d")
assert _TICK_STRUCT.size == TICK_DTYPE.itemsize


def _tick_bytes(r: TickRecord) -> bytes:
    """The record's :data:`TICK_DTYPE` row, packed (what ``np.array([_tick_tuple(r)], TICK_DTYPE)``
    holds, without building a structured array per tick)."""
    return _TICK_STRUCT.pack(
        r.t_wall_s, r.t_ref_s, r.action == "guide", bool(r.fallback), r.horizon, *r.x.tolist(),
        *r.x_ref.tolist(), *r.u.tolist(), r.solve_wait_ms, r.slack, r.lyapunov,
        math.nan if r.clearance_m is None else r.clearance_m, r.cert_bound, r.cert_scale, r.theta,
        r.v_theta, r.contouring_m, r.lag_m)


def _tick_tuple(r: TickRecord) -> tuple[Any, ...]:
    return (r.t_wall_s, r.t_ref_s, r.action == "guide", r.fallback, r.horizon, r.x, r.x_ref, r.u,
            r.solve_wait_ms, r.slack, r.lyapunov, math.nan if r.clearance_m is None else r.clearance_m,
            r.cert_bound, r.cert_scale, r.theta, r.v_theta, r.contouring_m, r.lag_m)


def tick_array(records: Sequence[TickRecord]) -> np.ndarray:
    """The records as a :data:`TICK_DTYPE` array (values unchanged, float64)."""
    out = np.zeros(len(records), dtype=TICK_DTYPE)
    for k, r in enumerate(records):
        out[k] = _tick_tuple(r)
    return out


class TickSpool:
    """The ticks' :data:`TICK_DTYPE` rows in an unlinked scratch file (in ``directory``, the
    system's temporary directory by default): O(1) memory per tick; :meth:`ticks` maps them back."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self._fh: IO[bytes] | None = tempfile.TemporaryFile(dir=directory)
        self.rows = 0

    def append(self, rec: TickRecord) -> None:
        """One tick (after :meth:`close`: ignored)."""
        if self._fh is None:
            return
        self._fh.write(_tick_bytes(rec))
        self.rows += 1

    def ticks(self) -> np.ndarray:
        """Every tick so far, a read-only memory-mapped :data:`TICK_DTYPE` array (empty after close)."""
        if self._fh is None or self.rows == 0:
            return np.zeros(0, dtype=TICK_DTYPE)
        self._fh.flush()
        return np.memmap(self._fh, dtype=TICK_DTYPE, mode="r", shape=(self.rows,))

    def close(self) -> None:
        """Delete the file (an array from :meth:`ticks` stays readable while referenced)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


_MAGIC_V2, _MAGIC_V1 = 0xFD, 0xFE


def frame_walk(buf: bytes, i: int = 0) -> tuple[int, int, tuple[int, ...]]:
    """Walk the MAVLink frames starting at ``buf[i]`` by their length fields, as a tlog reader
    does: (the index after the last frame, the first frame's source component or -1, the
    message ids).  The walk stops at the first byte that is not a frame's magic; the index may
    lie beyond ``len(buf)`` (a truncated last frame)."""
    ids: list[int] = []
    comp0 = -1
    n_buf = len(buf)
    while i < n_buf and buf[i] in (_MAGIC_V2, _MAGIC_V1):
        if i + 10 > n_buf:
            return i + 10, comp0, tuple(ids)
        magic, n = buf[i], buf[i + 1]
        if magic == _MAGIC_V2:
            comp, msg_id = buf[i + 6], buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            n += 12 + (13 if buf[i + 2] & 0x01 else 0)
        else:
            comp, msg_id = buf[i + 4], buf[i + 5]
            n += 8
        comp0 = comp if comp0 < 0 else comp0
        ids.append(msg_id)
        i += n
    return i, comp0, tuple(ids)


def tlog_delimits(data: bytes) -> bool:
    """Whether a *received* datagram can go into ``flight.tlog`` and be read back as what it was:
    one or more whole MAVLink frames by their length fields (a reader finds where it ends), the
    first not from component 191 (a reader takes those for the daemon's own).  Anything else
    (garbage, a truncated frame, trailing bytes, another companion's frames) goes to
    ``loop_events.csv`` as a ``raw`` row instead (:meth:`FlightRecorder.received`)."""
    end, comp0, ids = frame_walk(data)
    return bool(ids) and end == len(data) and comp0 != COMPANION_COMPONENT_ID


def raw_checksum(data: bytes) -> int:
    """A ``raw`` row's ``n``: the CRC-32 (``zlib.crc32``) of its bytes, so an edited row is caught."""
    return zlib.crc32(data)


#: loop_events.csv's row for a received datagram that flight.tlog cannot hold (:func:`tlog_delimits`)
RAW_EVENT = "raw"


#: loop_events.csv's columns: the event, the loop clock (integer µs), the number of datagrams
#: the loop had received before it, the solve job's id, the solve's t_p (s, ``repr``: exact), a
#: count (skipped ticks), a text (error, stop reason, address, the run's start as JSON)
EVENTS_HEADER = ("event", "t_us", "rx", "job", "t_p_s", "n", "text")


class TlogWriter:
    """Append-only .tlog: ``struct('>Q', t_us) + frame`` per MAVLink frame, both directions."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: IO[bytes] | None = self.path.open("wb")
        self.frames = 0

    def write(self, frame: bytes, t_unix_s: float) -> None:
        """Record one frame (or a datagram of whole frames) at Unix time ``t_unix_s`` (s)."""
        self.write_us(frame, int(t_unix_s * 1e6))

    def write_us(self, frame: bytes, t_unix_us: int) -> None:
        """Record one frame (or a datagram of whole frames) at Unix time ``t_unix_us`` (integer µs,
        exact: the daemon's clock is read in whole µs, so a replay recovers it)."""
        if self._fh is None or not frame:
            return
        self._fh.write(struct.pack(">Q", t_unix_us) + frame)
        self.frames += 1

    def close(self) -> None:
        """Flush and close."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class LoopEventLog:
    """``loop_events.csv``: the shell's calls into the loop other than datagrams, in order.

    One row per call (:data:`EVENTS_HEADER`): ``start`` (the run's options and clock origins as
    JSON in ``text``), ``tick`` (``n``: its lateness behind the deadline its timer aimed at, µs),
    ``solved`` (``job``, ``t_p_s``), ``finish``, ``heartbeat``,
    ``ready`` (the worker built its solvers), ``skipped`` (``n``), ``link_error`` and ``stop``
    (``text``), ``param_saved`` (``n`` = 1 when written, ``text`` the detail) and ``addr`` (the
    datagrams from ``rx`` on came from ``text`` = HOST:PORT; written when the source changes).
    ``raw`` is not a call but a received datagram that ``flight.tlog`` cannot delimit
    (:func:`tlog_delimits`: garbage, a truncated frame, another component 191's frames): datagram
    number ``rx`` (counted from 0 over all received) is ``text`` (hex), arrived at ``t_us``,
    ``n`` its CRC-32 (:func:`raw_checksum`).
    ``t_us`` is the loop clock in integer µs (the event's ``now_s`` = ``t_us / 1e6`` exactly) and
    ``rx`` the datagrams received before the call: with ``flight.tlog`` the complete input of
    the loop in its order.  Buffered; about 3 rows per guided tick.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: IO[str] | None = None  # opened by the first row (a run without events has no file)
        self._csv: Any = None
        self._closed = False
        self.rows = 0

    def write(self, event: str, t_us: int, rx: int, *, job: int | None = None, t_p_s: float | None = None,
              n: int | None = None, text: str = "") -> None:
        """One row (``t_p_s`` written with ``repr``, so it reads back bit for bit)."""
        if self._closed:
            return
        if self._fh is None:
            self._fh = self.path.open("w", newline="")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(EVENTS_HEADER)
        self._csv.writerow((event, t_us, rx, "" if job is None else job, "" if t_p_s is None else repr(t_p_s),
                            "" if n is None else n, text))
        self.rows += 1

    def close(self) -> None:
        """Flush and close (no more rows after)."""
        self._closed = True
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def summarize(records: Sequence[TickRecord], label: str = "daemon", *,
              theta_end: float | None = None) -> dict[str, Any]:
    """Scenario-style summary of the guided ticks (``action == "guide"``): :func:`summarize_ticks`
    of :func:`tick_array` of the records."""
    return summarize_ticks(tick_array(records), label, theta_end=theta_end)


def summarize_ticks(ticks: np.ndarray, label: str = "daemon", *,
                    theta_end: float | None = None) -> dict[str, Any]:
    """Scenario-style summary of the guided ticks of a :data:`TICK_DTYPE` array.

    :func:`mavguide.control.metrics.summarize` (the definitions of the scenarios) over the guided
    ticks with t = the reference time: RMSE over the second half of the guided time, final error
    at the last guided tick, solve_ms percentiles over the ticks' solve waits, fallback_steps =
    guided ticks that flew h(x); plus ``guided_s`` (wall time from the first guided tick to the
    last) and, with ``theta_end`` (θ at the path's end), the progress summary
    (:func:`mavguide.control.metrics.progress_summary`: contouring RMSE, largest lag, the time to
    the path's end).  ``steps`` = 0 and None metrics when the daemon never guided.
    """
    guide = np.asarray(ticks["guide"], dtype=bool)
    g = ticks[guide]
    out = summarize_arrays(
        g["t_ref_s"], g["x"], g["x_ref"], g["u"], fallback=g["fallback"], slack=g["slack"],
        clearance_m=g["clearance_m"], solve_ms=g["solve_wait_ms"], horizon=g["horizon"], label=label)
    if g.size:
        out["guided_s"] = float(g["t_wall_s"][-1] - g["t_wall_s"][0])
        if theta_end is not None:  # from the engage on; the errors of the guided ticks only
            k0 = int(np.argmax(guide))
            rest = ticks[k0:]
            on = guide[k0:]
            out.update(progress_summary(
                rest["t_wall_s"], np.where(on, rest["contouring_m"], math.nan),
                np.where(on, rest["lag_m"], math.nan), rest["theta"], theta_end))
    return out


class FlightRecorder:
    """All four outputs in ``out_dir`` (created).  Call :meth:`close` once at exit.

    Keeps no tick in memory (:class:`TickSpool`); ``ticks`` counts them."""

    def __init__(self, out_dir: str | Path, *, label: str = "daemon",
                 obstacles: Sequence[ObstacleConfig] = (), reference: ReferenceConfig | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.label = label
        self.obstacles = tuple(obstacles)
        #: the path's end θ = v_t·duration_s (the progress summary's; None: not summarised)
        self.theta_end = None if reference is None else reference.speed * reference.duration_s
        self.reference = reference
        self.tlog = TlogWriter(self.out_dir / "flight.tlog")
        self.events = LoopEventLog(self.out_dir / "loop_events.csv")
        self._csv_fh = (self.out_dir / "guidance.csv").open("w", newline="")
        self._csv = csv.writer(self._csv_fh)
        self._csv.writerow(CSV_HEADER)
        self._spool = TickSpool(self.out_dir)
        self.ticks = 0
        self._closed = False

    def use_plan(self, obstacles: Sequence[ObstacleConfig], reference: ReferenceConfig) -> None:
        """The vehicle's mission became the path (``reference.source = "mission"``): its
        obstacles (the fence's too) and reference for the summary and flight.png."""
        self.obstacles = tuple(obstacles)
        self.reference = reference
        self.theta_end = reference.speed * reference.duration_s

    def frame(self, data: bytes, t_unix_s: float) -> None:
        """Record MAVLink bytes sent or received at Unix time ``t_unix_s``."""
        self.tlog.write(data, t_unix_s)

    def frame_us(self, data: bytes, t_unix_us: int) -> None:
        """Record MAVLink bytes sent or received at Unix time ``t_unix_us`` (integer µs, exact)."""
        self.tlog.write_us(data, t_unix_us)

    def received(self, data: bytes, t_unix_us: int, t_us: int, rx: int) -> None:
        """Record received datagram number ``rx`` (from 0), arrived at Unix time ``t_unix_us`` =
        ``t_us`` on the loop clock (integer µs): into ``flight.tlog`` when it is whole frames a
        reader delimits (:func:`tlog_delimits`), else as a ``raw`` row of ``loop_events.csv``
        (hex, its CRC-32) so that the flight stays replayable."""
        if tlog_delimits(data):
            self.tlog.write_us(data, t_unix_us)
        else:
            self.events.write(RAW_EVENT, t_us, rx, n=raw_checksum(data), text=data.hex())

    def tick(self, rec: TickRecord) -> None:
        """Record one control tick."""
        self._spool.append(rec)
        self.ticks += 1
        self._csv.writerow(rec.row())

    def close(self, extra: dict[str, Any] | None = None, *,
              plot: Literal["inline", "detached", "none"] = "inline") -> dict[str, Any]:
        """Write summary.json, close the files, then the PNG; returns the summary.

        ``plot = "detached"`` renders flight.png from guidance.csv in a separate process
        (``python -m mavguide.app.recorder DIR``) so a signalled daemon exits at once; the file
        appears about a second later.  A Ctrl-C (KeyboardInterrupt) during an inline drawing (the
        daemon's finish; 1-2 s of CPU, ten on a loaded computer) hands the figure to that process
        and the close goes on: every log is written before the drawing starts, so the stop stays
        clean and prompt, and the figure still appears.
        """
        if self._closed:
            return {}
        self._closed = True
        self.tlog.close()
        self.events.close()
        self._csv_fh.close()
        ticks = self._spool.ticks()
        run = summarize_ticks(ticks, self.label, theta_end=self.theta_end)
        summary: dict[str, Any] = {"runs": [run], **(extra or {})}
        if self.reference is not None:  # flight.png's progress panel, also when rendered later
            summary.setdefault("timing", self.reference.timing)
            summary.setdefault("reference_speed", self.reference.speed)
        if self.obstacles:  # for flight.png, also when it is rendered later from the files
            summary["obstacles"] = [dataclasses.asdict(o) for o in self.obstacles]
        text = json.dumps(summary, indent=2, default=_json_default)
        (self.out_dir / "summary.json").write_text(text + "\n")
        if plot == "inline":
            try:
                plot_flight(ticks, self.out_dir / "flight.png", self.obstacles,
                            law=str(summary.get("law", "nmpc")),
                            speed=float(summary.get("reference_speed", math.nan)),
                            events=_events(summary))
            except KeyboardInterrupt:  # Ctrl-C while drawing: the logs are written, draw elsewhere
                log.warning("interrupted while drawing flight.png: a separate process renders it")
                self._render_detached()
            except Exception:  # a figure must never turn a clean exit into a crash
                log.exception("could not write flight.png")
        elif plot == "detached":
            self._render_detached()
        del ticks  # the mapping, then the scratch file
        self._spool.close()
        return summary

    def _render_detached(self) -> None:
        """Start ``python -m mavguide.app.recorder DIR`` on this flight's files, in its own session
        (a second Ctrl-C at the terminal does not reach it); never raises."""
        try:
            subprocess.Popen(
                [sys.executable, "-m", "mavguide.app.recorder", str(self.out_dir)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        except OSError as exc:
            log.warning("could not start the flight.png renderer: %s", exc)


def read_csv(path: str | Path) -> list[TickRecord]:
    """Records back from a guidance.csv (for plotting after the fact)."""
    out: list[TickRecord] = []
    with Path(path).open(newline="") as fh:
        for row in csv.DictReader(fh):
            def num(k: str, row: dict[str, str] = row) -> float:
                v = row.get(k, "")
                return float(v) if v not in ("", None) else math.nan

            clr = row.get("clearance_m", "")
            out.append(TickRecord(
                t_wall_s=num("t_wall_s"), t_ref_s=num("t_ref_s"), t_x_s=num("t_x_s"), t_law_s=num("t_law_s"),
                phase=row["phase"], action=row["action"],
                x=np.array([num(n) for n in STATE_NAMES]),
                x_ref=np.array([num(f"{n}_ref") for n in STATE_NAMES]),
                u=np.array([num(k) for k in ("u_x", "u_y", "u_z", "u_psi")]), horizon=int(row["horizon"]),
                solve_wait_ms=num("solve_wait_ms"), t_p_ms=num("t_p_ms"), status=row["status"],
                fallback=row["fallback"] == "1", slack=num("slack"), lyapunov=num("lyapunov"),
                clearance_m=float(clr) if clr else None, reason=row["reason"],
                cert_bound=num("cert_bound"), cert_scale=num("cert_scale"),
                theta=num("theta"), v_theta=num("v_theta"), contouring_m=num("contouring_m"),
                lag_m=num("lag_m"), cert_v1=num("cert_v1"), t_horizon_ms=num("t_horizon_ms"),
            ))
    return out


def read_ticks(path: str | Path) -> np.ndarray:
    """A guidance.csv's rows as a :data:`TICK_DTYPE` array (6 digits, as written), read row by
    row: about 270 bytes a row, not a :class:`TickRecord` each."""
    with Path(path).open(newline="") as fh:
        n = max(0, sum(1 for _ in fh) - 1)
    out = np.zeros(n, dtype=TICK_DTYPE)
    with Path(path).open(newline="") as fh:
        rd = csv.reader(fh)
        col = {name: k for k, name in enumerate(next(rd, []))}

        def idx(names: Sequence[str]) -> list[int]:
            return [col[c] for c in names]

        special = ("guide", "fallback", "horizon", "x", "x_ref", "u")
        scalars = [c for c in TICK_DTYPE.names or () if c not in special and c in col]
        i_x, i_xr = idx(STATE_NAMES), idx([f"{c}_ref" for c in STATE_NAMES])
        i_u = idx(("u_x", "u_y", "u_z", "u_psi"))

        def num(v: str) -> float:
            return float(v) if v else math.nan

        for k, row in enumerate(rd):
            if k >= n:
                break
            t = out[k]
            for c in scalars:
                t[c] = num(row[col[c]])
            t["guide"] = row[col["action"]] == "guide"
            t["fallback"] = row[col["fallback"]] == "1"
            t["horizon"] = int(row[col["horizon"]])
            t["x"] = [num(row[j]) for j in i_x]
            t["x_ref"] = [num(row[j]) for j in i_xr]
            t["u"] = [num(row[j]) for j in i_u]
    return out


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def plot_flight(records: Sequence[TickRecord] | np.ndarray, path: Path,
                obstacles: Sequence[ObstacleConfig] = (), *, law: str = "nmpc", speed: float = math.nan,
                events: Sequence[tuple[float, str]] = ()) -> Path:
    """PNG of the flight: xy path vs reference with the obstacles and their r_s, z(t), position
    error and N (``law = "lbsc"``, summary.json's ``law``: the error alone, the baseline has no
    horizon), commands with the ticks where the contraction certificate limited the plan's
    first input, V against the bound certified one tick earlier, obstacle clearance, and the
    progress along the path: θ(t) beside the clock's θ = v_t·(t − t_engage) (``speed`` = v_t,
    summary.json's ``reference_speed``; the clock's line is left out when it is not known) with
    dθ/dt, and the contouring and lag errors.  Written to ``path`` + ".part" and renamed, so a
    reader (or a drawing interrupted half-way) never leaves a torn ``path``."""
    fig = flight_figure(records, obstacles, law=law, speed=speed, events=events)
    part = path.with_name(path.name + ".part")  # written whole, then renamed: never a torn PNG
    try:
        fig.savefig(part, format="png")
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)
    return path


def flight_figure(records: Sequence[TickRecord] | np.ndarray, obstacles: Sequence[ObstacleConfig] = (), *,
                  law: str = "nmpc", speed: float = math.nan,
                  events: Sequence[tuple[float, str]] = ()) -> Figure:
    """The figure :func:`plot_flight` saves (4 × 2 panels; a twin N axis only under the NMPC);
    ``events``: (t_wall_s, text) the ground station caused (a parameter set, a mission), marked
    on the error panel.  ``records``: the ticks, or a :data:`TICK_DTYPE` array of them."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Polygon

    fig = Figure(figsize=(10, 13), dpi=72)  # no layout engine: it triples the render time
    # wspace: room between the columns for the twin-axis labels
    fig.subplots_adjust(left=0.07, right=0.93, bottom=0.04, top=0.97, wspace=0.42, hspace=0.38)
    FigureCanvasAgg(fig)
    axs = fig.subplots(4, 2)
    ticks = records if isinstance(records, np.ndarray) else tick_array(records)
    step = max(1, len(ticks) // MAX_PLOT_POINTS)  # decimate: the figure must render in well < 1 s
    d = np.array(ticks[::step])  # a copy of the drawn rows only
    t = d["t_wall_s"]
    x = d["x"].reshape(-1, 8)
    xr = d["x_ref"].reshape(-1, 8)
    u = d["u"].reshape(-1, 4)
    guided = d["guide"].astype(bool)
    # positions are in the path frame from the first guided tick on, in the vehicle's local frame
    # before it (TickRecord): draw positions in one frame only
    framed = np.cumsum(guided) > 0
    ax = axs[0, 0]
    ax.plot(x[framed, 0], x[framed, 1], label="vehicle (from engage)")
    ax.plot(xr[guided, 0], xr[guided, 1], "--", label="reference")
    for j, ob in enumerate(obstacles):
        c = ob.center_m
        label = "r_s (safety region)" if j == 0 else None
        if ob.shape == "polygon":  # the polygon itself (a fence zone); its margin r_s is not drawn
            verts = np.asarray(ob.vertices_m, float) + np.asarray(c[0:2], float)
            ax.add_patch(Polygon(verts, closed=True, fill=not ob.inclusion, color="tab:red",
                                 alpha=0.25 if not ob.inclusion else 0.8, label=label))
        elif ob.inclusion:  # an inclusion circle: its boundary, and the margin inside it
            ax.add_patch(Circle((c[0], c[1]), ob.radius_m, fill=False, color="tab:red", label=label))
            ax.add_patch(Circle((c[0], c[1]), ob.radius_m - ob.safe_radius_m, fill=False, ls=":",
                                color="tab:red"))
        else:
            ax.add_patch(Circle((c[0], c[1]), ob.safe_radius_m, color="tab:red", alpha=0.25, label=label))
            ax.plot(c[0], c[1], "x", color="tab:red", ms=5)
    ax.set(xlabel="x east [m]", ylabel="y north [m]", title="path (ENU)")
    ax.axis("equal")
    ax.legend(loc="upper right", fontsize="small")
    ax = axs[0, 1]
    ax.plot(t[framed], x[framed, 2], label="z (from engage)")
    ax.plot(t[guided], xr[guided, 2], "--", label="z_ref")
    ax.set(xlabel="t [s]", ylabel="z up [m]", title="altitude")
    ax.legend(loc="upper right", fontsize="small")
    ax = axs[1, 0]
    err = np.linalg.norm(x[:, 0:3] - xr[:, 0:3], axis=1)
    ax.plot(t[guided], err[guided], label="‖p − p_r‖ [m]")
    if law == "lbsc":  # sat h(x) every tick: there is no horizon to draw
        ax.set(xlabel="t [s]", ylabel="position error [m]", title="error (LBSC: no horizon)")
    else:
        ax.set(xlabel="t [s]", ylabel="position error [m]", title="error and horizon N")
        ax2 = ax.twinx()
        ax2.step(t, d["horizon"], "g", where="post", lw=0.8, label="N")
        ax2.set_ylabel("N")
    fb = d["fallback"].astype(bool) & guided
    if fb.any():
        ax.plot(t[fb], err[fb], "rx", ms=3, label="h(x) fallback")
    for k, (t_ev, text) in enumerate(events):  # what the ground station changed, when
        ax.axvline(t_ev, color="tab:purple", ls=":", lw=1.0, label="ground station" if k == 0 else None)
        ax.annotate(text, (t_ev, 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top",
                    ha="right", fontsize="x-small", color="tab:purple")
    ax.legend(loc="upper left", fontsize="small")
    ax = axs[1, 1]
    for i, name in enumerate(("u_x", "u_y", "u_z", "u_ψ")):
        ax.plot(t, u[:, i], label=name)
    # every tick where the certificate moved the plan's û₀ toward sat h(x) (not decimated away)
    t_all = np.array(ticks["t_wall_s"], dtype=float)
    scale = np.array(ticks["cert_scale"], dtype=float)
    limited = np.isfinite(scale) & (scale < 1.0)
    if limited.any():
        ax.plot(t_all[limited], np.full(int(limited.sum()), -1.05 * max(1e-9, float(np.nanmax(np.abs(u))))),
                "|", color="k", ms=6, label=f"certificate limited û₀ ({int(limited.sum())} ticks)")
    ax.set(xlabel="t [s]", ylabel="m/s, rad/s", title="commands (FLU) and the certificate")
    ax.legend(loc="upper right", fontsize="small")
    ax = axs[2, 0]
    v = np.array(ticks["lyapunov"], dtype=float)
    bound = np.array(ticks["cert_bound"], dtype=float)
    ax.semilogy(t_all, v, label="V measured")
    if bound.size > 1 and np.isfinite(bound).any():
        ax.semilogy(t_all[1:], bound[:-1], "--", lw=0.8, label="bound certified one tick earlier")
    ax.set(xlabel="t [s]", ylabel="V = ½‖z₁‖² + ½‖z₂‖²", title="Lyapunov function and certificate")
    ax.legend(loc="upper right", fontsize="small")
    ax = axs[2, 1]
    clr = d["clearance_m"]
    if np.isfinite(clr).any():
        ax.plot(t, clr, label="min(distance − r_s)")
        ax.axhline(0.0, color="tab:red", lw=0.8)
        ax.legend(loc="upper right", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no obstacles", ha="center", va="center", transform=ax.transAxes)
    ax.set(xlabel="t [s]", ylabel="clearance [m]", title="obstacle clearance")
    ax = axs[3, 0]
    theta = d["theta"]
    if guided.any():
        t0 = float(t[guided][0])
        ax.plot(t[guided], theta[guided], label="θ flown")
        if math.isfinite(speed):
            th0 = float(theta[guided][0])
            ax.plot(t[guided], th0 + speed * (t[guided] - t0), "--", color="0.5", label="clock θ = v_t·t")
        ax2 = ax.twinx()
        v_theta = d["v_theta"]
        ax2.plot(t[guided], v_theta[guided], color="tab:green", lw=0.8, label="dθ/dt")
        ax2.set_ylabel("dθ/dt [θ/s]")
        ax.legend(loc="upper left", fontsize="small")
    ax.set(xlabel="t [s]", ylabel="θ (path parameter)", title="progress along the path")
    ax = axs[3, 1]
    ec = d["contouring_m"]
    el = d["lag_m"]
    ax.plot(t[guided], ec[guided], label="contouring ‖e_c‖")
    ax.plot(t[guided], el[guided], label="lag e_l (> 0 ahead)")
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set(xlabel="t [s]", ylabel="m", title="contouring and lag error")
    ax.legend(loc="upper right", fontsize="small")
    return fig


def main(argv: list[str] | None = None) -> int:
    """``python -m mavguide.app.recorder DIR``: render DIR/flight.png from DIR/guidance.csv."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        sys.stderr.write("usage: python -m mavguide.app.recorder LOG_DIR\n")
        return 2
    d = Path(args[0])
    try:
        events = _events(json.loads((d / "summary.json").read_text()))
    except (OSError, ValueError):
        events = []
    plot_flight(read_ticks(d / "guidance.csv"), d / "flight.png", read_obstacles(d / "summary.json"),
                law=read_law(d / "summary.json"), speed=read_speed(d / "summary.json"), events=events)
    return 0


def _events(summary: Any) -> list[tuple[float, str]]:
    """summary.json's ground-station events (``ground_station.events``: [t_wall_s, text])."""
    try:
        return [(float(t), str(text)) for t, text in summary.get("ground_station", {}).get("events", [])]
    except (AttributeError, TypeError, ValueError):
        return []


def read_speed(path: str | Path) -> float:
    """The ``reference_speed`` (v_t) a ``summary.json`` names (NaN when missing or bad)."""
    try:
        v = float(json.loads(Path(path).read_text()).get("reference_speed", math.nan))
    except (OSError, ValueError, AttributeError, TypeError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def read_law(path: str | Path) -> str:
    """The ``law`` a ``summary.json`` names (``"nmpc"`` when the file or the key is missing or bad)."""
    try:
        law = json.loads(Path(path).read_text()).get("law", "nmpc")
    except (OSError, ValueError, AttributeError):
        return "nmpc"
    return law if law in ("nmpc", "lbsc") else "nmpc"


def read_obstacles(path: str | Path) -> tuple[ObstacleConfig, ...]:
    """The obstacles a ``summary.json`` lists (none when the file or the key is missing or bad)."""
    try:
        data = json.loads(Path(path).read_text())
        return tuple(ObstacleConfig(shape=o["shape"], center_m=tuple(o["center_m"]),
                                    safe_radius_m=float(o["safe_radius_m"]), weight=float(o["weight"]),
                                    sharpness=float(o["sharpness"]),
                                    vertices_m=tuple(tuple(v) for v in o.get("vertices_m", ())),
                                    inclusion=bool(o.get("inclusion", False)),
                                    radius_m=float(o.get("radius_m", 0.0)))
                     for o in data.get("obstacles", ()))
    except (OSError, ValueError, KeyError, TypeError):
        return ()


if __name__ == "__main__":
    sys.exit(main())
