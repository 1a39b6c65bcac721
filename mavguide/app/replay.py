"""Replay a daemon flight into the same :class:`~mavguide.link.loop.GuidanceLoop` on a virtual clock.

A daemon run with ``--log-dir`` leaves the loop's whole input in two files (see
:mod:`mavguide.app.recorder`): ``flight.tlog`` holds every datagram received, with its arrival
time in integer µs of the loop clock plus the run's epoch offset (the shell reads its clock in
whole µs, :func:`mavguide.app.service.microsecond_clock`, so that time is exactly the ``now_s``
the loop got), and every frame sent; ``loop_events.csv`` holds every other call of the shell
into the loop (ticks, solve reports with their measured t_p, tick ends, heartbeats, the
worker's readiness, skipped ticks, link errors, the stop) with its time and the number of
datagrams received before it.

:func:`replay` builds a fresh loop and controller from the same configuration, delivers the
datagrams and the events in the recorded order at the recorded times, runs each solve job the
loop hands out at once (the worker's computation, :func:`~mavguide.link.loop.run_job`) and
reports it to the loop at the recorded report time with the recorded t_p, so that Algorithm 1,
the warm start, the deadline and the delay compensation see what they saw in flight.  What the
loop sends is then compared with what the daemon sent: every frame, byte for byte (the
SET_POSITION_TARGET_LOCAL_NED setpoints field by field too), and every ``guidance.csv`` row.

Exact equality is expected, not a tolerance: the times are the same floats (µs integers / 1e6),
the solver is the same deterministic code on the same inputs in the same order (the daemon's
worker runs the jobs one at a time, as the replay does), and the setpoint's float32 fields are
rounded from the same float64 command.  A difference is a finding (nondeterminism, a clock read
inside the loop, a missing event), not noise.  The solver must be the same build (the same
machine and libraries); ``ipopt``'s wall-time cap (``max_wall_time``) makes a capped solve
depend on the machine's speed, so such a solve may differ.

Not replayed (:class:`ReplayError`): serial links (the tlog holds frames, not the read chunks),
signed links, a custom worker or fallback controller (``tests/faults.py``), ``reference.source
= "mission"`` (its solvers are built by the shell while flying).  A received datagram that the
tlog cannot delimit (not whole MAVLink frames: garbage, a truncated frame; or frames from a
component 191, which a tlog reader takes for the daemon's own) is in ``loop_events.csv`` as a
``raw`` row (hex, its CRC-32, its place among the datagrams and its arrival time) and is fed
back in its place (:func:`received`); a raw row that does not check out is a :class:`ReplayError`.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavguide.app.recorder import RAW_EVENT, frame_walk, raw_checksum, tlog_delimits
from mavguide.config import Config, find_config, load
from mavguide.control.guidance import Guidance, StepResult
from mavguide.errors import MavguideError
from mavguide.link.codec import MavlinkCodec
from mavguide.link.loop import Address, Controller, GuidanceLoop, SolveJob, Transmit, run_job
from mavguide.link.messages import COMPANION_COMPONENT_ID
from mavguide.link.schedule import prebuild_solvers

__all__ = ["LoggedFrame", "ReplayError", "ReplayResult", "main", "read_events", "read_tlog", "received",
           "replay"]

log = logging.getLogger(__name__)

class ReplayError(MavguideError):
    """A log that cannot be replayed (missing file, unsupported run, inconsistent events)."""


@dataclass(frozen=True, slots=True)
class LoggedFrame:
    """One tlog record: Unix time (integer µs), the bytes (one datagram of whole frames), whether
    we sent it (its first frame is from component 191) and the MAVLink message id of each frame."""

    t_unix_us: int
    data: bytes
    sent: bool
    msg_ids: tuple[int, ...]


def read_tlog(path: str | Path) -> list[LoggedFrame]:
    """``flight.tlog`` as records: each an 8-byte big-endian µs timestamp and one datagram of
    whole MAVLink frames (a record ends where the next byte is not a frame's magic: a timestamp
    of this era starts with 0x00; :func:`mavguide.app.recorder.frame_walk`).  Raises
    :class:`ReplayError` on bytes that are not frames (a log written before received garbage
    went to ``loop_events.csv``'s ``raw`` rows, or a damaged file)."""
    buf = Path(path).read_bytes()
    out: list[LoggedFrame] = []
    i = 0
    while i < len(buf):
        if i + 8 > len(buf):
            raise ReplayError(f"{path}: truncated timestamp at byte {i}")
        (t_us,) = struct.unpack_from(">Q", buf, i)
        i += 8
        start = i
        i, comp0, ids = frame_walk(buf, i)
        if i > len(buf):
            raise ReplayError(f"{path}: truncated frame at the end (record from byte {start})")
        if not ids:
            raise ReplayError(f"{path}: no whole MAVLink frame at byte {start} (not a datagram of frames)")
        out.append(LoggedFrame(int(t_us), buf[start:i], comp0 == COMPANION_COMPONENT_ID, ids))
    return out


@dataclass(frozen=True, slots=True)
class _Event:
    kind: str
    t_us: int
    rx: int
    job: int | None
    t_p_s: float | None
    n: int | None
    text: str


def read_events(path: str | Path) -> tuple[dict[str, Any], list[_Event]]:
    """``loop_events.csv``: the run's start record (JSON) and the events after it, in order."""
    try:
        with Path(path).open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc} (a daemon log from before loop_events.csv?)") from exc
    if not rows or rows[0]["event"] != "start":
        raise ReplayError(f"{path}: no start record")
    events = [_Event(r["event"], int(r["t_us"]), int(r["rx"]), int(r["job"]) if r["job"] else None,
                     float(r["t_p_s"]) if r["t_p_s"] else None, int(r["n"]) if r["n"] else None, r["text"])
              for r in rows[1:]]
    return json.loads(rows[0]["text"]), events


@dataclass(slots=True)
class ReplayResult:
    """What the replayed loop sent against what the daemon sent.

    ``sent`` / ``logged``: every frame sent, in order (the replay's, the tlog's); ``setpoints``
    and ``logged_setpoints`` the SET_POSITION_TARGET_LOCAL_NED among them as decoded field tuples
    (time_boot_ms, target ids, frame, type_mask, vx, vy, vz, yaw_rate); ``rows`` /
    ``logged_rows`` the guidance.csv rows; ``solves`` the jobs run; ``events`` the events fed.
    """

    sent: list[bytes] = field(default_factory=list)
    logged: list[bytes] = field(default_factory=list)
    setpoints: list[tuple[Any, ...]] = field(default_factory=list)
    logged_setpoints: list[tuple[Any, ...]] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    logged_rows: list[list[str]] = field(default_factory=list)
    solves: int = 0
    events: int = 0
    datagrams: int = 0
    loop: GuidanceLoop | None = None

    def first_difference(self) -> str:
        """Where the replay first differs from the flight ('' when it does not)."""
        pairs: tuple[tuple[str, Sequence[Any], Sequence[Any]], ...] = (
            ("setpoint", self.setpoints, self.logged_setpoints), ("frame sent", self.sent, self.logged),
            ("guidance.csv row", self.rows, self.logged_rows))
        for what, a, b in pairs:
            for k, (x, y) in enumerate(zip(a, b, strict=False)):
                if x != y:
                    return f"{what} {k}: replay {x!r} vs flight {y!r}"
            if len(a) != len(b):
                return f"{what}s: replay {len(a)} vs flight {len(b)}"
        return ""


SETPOINT_ID = 84  # SET_POSITION_TARGET_LOCAL_NED


def _setpoints(frames: Sequence[bytes]) -> list[tuple[Any, ...]]:
    codec = MavlinkCodec(0, 0)
    out: list[tuple[Any, ...]] = []
    for data in frames:
        for m in codec.feed(data):
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                out.append((m.time_boot_ms, m.target_system, m.target_component, m.coordinate_frame,
                            m.type_mask, m.vx, m.vy, m.vz, m.yaw_rate))
    return out


def _addr(text: str) -> Address:
    host, _, port = text.rpartition(":")
    return host, int(port)


def _raw(ev: _Event, row: int, path: Path) -> bytes:
    """The bytes of a ``raw`` row, checked (a clear error for an edited or damaged row)."""
    where = f"{path} row {row} (raw datagram {ev.rx} at {ev.t_us} µs)"
    try:
        data = bytes.fromhex(ev.text)
    except ValueError as exc:
        raise ReplayError(f"{where}: not hex ({exc})") from exc
    if not data:
        raise ReplayError(f"{where}: empty")
    if ev.n is None or raw_checksum(data) != ev.n:
        raise ReplayError(f"{where}: CRC-32 {raw_checksum(data)} of its bytes does not match the recorded "
                          f"{ev.n} (the row was edited or damaged)")
    if tlog_delimits(data):
        raise ReplayError(f"{where}: whole MAVLink frames, which the daemon writes to flight.tlog, "
                          f"not here (the row was edited)")
    return data


def received(frames: Sequence[LoggedFrame], events: Sequence[_Event], epoch_us: int,
             path: Path = Path("loop_events.csv")) -> list[tuple[float, bytes]]:
    """Every datagram the loop received, in order, as (arrival time on the loop clock s, bytes):
    ``flight.tlog``'s received records merged with ``loop_events.csv``'s ``raw`` rows, each of
    which names its place (``rx``) in the sequence.  Raises :class:`ReplayError` when a raw row
    is not what the daemon writes (:func:`_raw`) or names an impossible place."""
    tlog = [((f.t_unix_us - epoch_us) / 1e6, f.data) for f in frames if not f.sent]
    out: list[tuple[float, bytes]] = []
    k = 0
    for row, ev in enumerate(events, start=3):  # the header and the start record come first
        if ev.kind != RAW_EVENT:
            continue
        data = _raw(ev, row, path)
        if ev.rx < len(out):
            raise ReplayError(f"{path} row {row}: raw datagram {ev.rx} comes after datagram {len(out) - 1} "
                              f"(out of order: the row was moved or edited)")
        need = ev.rx - len(out)
        if k + need > len(tlog):
            raise ReplayError(f"{path} row {row}: raw datagram {ev.rx} needs {ev.rx} datagrams before it; "
                              f"flight.tlog and the raw rows before it hold {len(out) + len(tlog) - k}")
        out += tlog[k:k + need]
        k += need
        out.append((ev.t_us / 1e6, data))
    return out + tlog[k:]


def replay(log_dir: str | Path, cfg: Config | None = None) -> ReplayResult:
    """Feed a daemon flight's logged input to a new loop on its recorded clock; what it sends.

    ``cfg``: the configuration the daemon flew (default: the file its start record names).
    Raises :class:`ReplayError` for a run that cannot be replayed or when the replayed loop
    asks for a solve at another moment than the daemon's did (the first divergence)."""
    d = Path(log_dir)
    start, events = read_events(d / "loop_events.csv")
    for key, bad in (("serial", True), ("signing", True)):
        if start.get(key) is bad:
            raise ReplayError(f"{d}: a {key} run is not replayed")
    if start.get("controller") == "custom" or start.get("fallback_controller") == "custom":
        raise ReplayError(f"{d}: a run with a custom controller is not replayed")
    if cfg is None:
        cfg = load(start["config"])
    if cfg.reference.source == "mission":
        raise ReplayError(f"{d}: reference.source = 'mission' is not replayed")
    frames = read_tlog(d / "flight.tlog")
    epoch_us = int(start["epoch_us"])
    udp_out = _addr(start["udp_out"]) if start.get("udp_out") else None
    loop = GuidanceLoop(cfg, now_s=int(start["t0_us"]) / 1e6, engage=start["engage"],
                        system_id=start["system_id"], udp_out=udp_out,
                        exit_after_finish_s=start["exit_after_finish_s"],
                        unix_offset_s=epoch_us / 1e6)
    controller: Controller = Guidance(cfg, controller=cfg.controller.law)
    prebuild_solvers(getattr(controller, "nmpc", None), cfg)  # what the daemon's worker builds first
    res = ReplayResult(loop=loop)
    inputs = received(frames, events, epoch_us, d / "loop_events.csv")
    res.logged = [f.data for f in frames if f.sent]
    addr: Address = ("127.0.0.1", 0)
    done: dict[int, tuple[StepResult | None, str]] = {}
    save = None
    k = 0

    def send(out: Sequence[Transmit]) -> None:
        res.sent.extend(data for data, _ in out)

    def deliver(upto: int) -> None:
        nonlocal k, save
        if upto > len(inputs):
            raise ReplayError(f"events refer to datagram {upto} of the {len(inputs)} received "
                              f"(flight.tlog and loop_events.csv's raw rows)")
        while k < upto:
            t_s, data = inputs[k]
            send(loop.datagram_received(data, addr, t_s))
            res.datagrams += 1
            k += 1
            save = loop.take_param_save() or save

    def run(job: SolveJob) -> None:
        try:
            done[job.job_id] = (run_job(job, controller), "")
        except Exception as exc:  # as the daemon's worker: the loop flies h(x)
            done[job.job_id] = (None, f"{type(exc).__name__}: {exc}")
        res.solves += 1

    for ev in events:
        if ev.kind == RAW_EVENT:  # a datagram, not a call: delivered in its place by deliver()
            continue
        if ev.kind == "addr":  # the datagrams from ev.rx on come from here
            deliver(ev.rx)
            addr = _addr(ev.text)
            continue
        deliver(ev.rx)
        now = ev.t_us / 1e6
        res.events += 1
        if ev.kind == "tick":  # n: its lateness behind its deadline (µs; a log before it: none)
            ts = loop.tick(now, due_s=(ev.t_us - int(ev.n or 0)) / 1e6)
            send(ts.transmits)
            if ts.job is not None:
                run(ts.job)
        elif ev.kind == "solved":
            if ev.job not in done or ev.t_p_s is None:
                raise ReplayError(f"the daemon's job {ev.job} (reported at {now:.6f} s) was never handed out "
                                  f"in the replay")
            result, err = done.pop(ev.job)
            loop.solve_finished(ev.job, result, ev.t_p_s, err, now)
        elif ev.kind == "finish":
            end = loop.finish_tick(now)
            send(end.transmits)
            if end.record is not None:
                res.rows.append([str(v) for v in end.record.row()])
        elif ev.kind == "heartbeat":
            send(loop.heartbeat(now))
        elif ev.kind == "ready":
            loop.worker_ready(now)
        elif ev.kind == "skipped":
            loop.ticks_skipped(int(ev.n or 0), now)
        elif ev.kind == "link_error":
            loop.link_error(ev.text, now)
        elif ev.kind == "param_saved":
            if save is None:
                raise ReplayError(f"the daemon saved parameters at {now:.6f} s; the replay was not asked to")
            send(loop.param_file_written(save, bool(ev.n), ev.text, now))
            save = None
        elif ev.kind == "stop":
            send(loop.stop(ev.text, now))
        else:
            raise ReplayError(f"event {ev.kind!r} at {now:.6f} s is not replayed")
    deliver(len(inputs))
    res.setpoints = _setpoints(res.sent)
    res.logged_setpoints = _setpoints(res.logged)
    if (d / "guidance.csv").exists():
        with (d / "guidance.csv").open(newline="") as fh:
            res.logged_rows = list(csv.reader(fh))[1:]
    return res


def main(argv: Sequence[str] | None = None) -> int:
    """``mavguide replay LOG_DIR``: replay a daemon flight, print whether the loop sent what the
    daemon sent (exit 0) or where it first differs (exit 1)."""
    ap = argparse.ArgumentParser(
        prog="mavguide replay",
        description="Feed a daemon flight's logs (flight.tlog, loop_events.csv of --log-dir) to a new "
                    "guidance loop and solver on the recorded clock; compare what it sends with what the "
                    "daemon sent.")
    ap.add_argument("log_dir", type=Path, help="the daemon's --log-dir")
    ap.add_argument("--config", default=None,
                    help="the config the daemon flew (default: the file its loop_events.csv names)")
    a = ap.parse_args(argv)
    cfg = load(find_config(a.config)) if a.config else None
    res = replay(a.log_dir, cfg)
    diff = res.first_difference()
    print(f"{a.log_dir}: {res.datagrams} datagrams and {res.events} events fed, {res.solves} solves; "
          f"{len(res.sent)} frames sent ({len(res.logged)} in the flight), {len(res.setpoints)} setpoints, "
          f"{len(res.rows)} guidance.csv rows")
    print(f"first difference: {diff}" if diff else "identical to the flight: every frame, setpoint and row")
    return 1 if diff else 0
