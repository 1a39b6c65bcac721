"""Helpers of the daemon's integration tests: the real daemon and the real simulator as
subprocesses on loopback UDP, with a recording UDP relay between them.

    daemon (127.0.0.1:D)  <-UDP->  Relay (companion side | vehicle side 127.0.0.1:R)  <-UDP->  sim --udp R

The relay forwards every datagram unchanged and records each decoded message with the
monotonic time it passed, in both directions; it can black out the vehicle -> daemon direction
for a time window and inject raw datagrams towards the daemon from the vehicle's side (the
address the daemon answers).  It is a test fixture of ours, not a mock: both ends are the real
programs.  (The simulator has no telemetry-blackout switch, hence the relay.)
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from conftest import REPO, SimHandle, free_udp_port, start_sim, stop_process, write_toml
from flight_base import FLIGHT_BASE

from mavguide.control.horizon import HorizonPolicy
from mavguide.link.codec import MavlinkCodec
from mavguide.link.signing import enable_signing

Addr = tuple[str, int]
Msg = Any

DT_S = float(FLIGHT_BASE["controller"]["dt_s"])
DAEMON_START_TIMEOUT_S = 20.0

#: the tests' common flight (tests/flight_base.py)
BASE_CONFIG: dict[str, Any] = FLIGHT_BASE


#: PX4 needs a setpoint stream faster than 2 Hz to stay in OFFBOARD (MAVLINK.md; COM_OF_LOSS_T is
#: the failsafe beyond it): a longer pause while guiding is a safety failure, not a speed figure
OFFBOARD_FLOOR_GAP_S = 0.5


def algorithm1_pairs(rows: list[dict[str, str]], cfg: Any) -> list[tuple[int, float, int]]:
    """(N, t s, next N) of consecutive guided NMPC ticks whose first solve was flown on time (its
    t_p logged) and whose second had a solve of its own: Algorithm 1 decides the second's N from
    the time it judged the first by alone (``t_horizon_ms``: t_p, or the time from the tick's
    deadline to the result when longer).  Pairs within 0.1 % of a threshold are left out (the
    CSV's 6 digits)."""
    policy = HorizonPolicy.from_config(cfg.horizon, cfg.controller.dt_s)
    edges = (policy.budget_s, policy.omega * policy.budget_s)
    out = []
    for a, b in itertools.pairwise(rows):
        if a["action"] != "guide" or b["action"] != "guide" or a["fallback"] == "1" or b["fallback"] == "1":
            continue
        t_p = float(a["t_horizon_ms"]) / 1e3
        if not math.isfinite(t_p) or any(abs(t_p - e) <= 1e-3 * e for e in edges):
            continue
        out.append((int(a["horizon"]), t_p, int(b["horizon"])))
    return out


def merged(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Section-wise merge of two config dicts (``over`` wins)."""
    out = {k: dict(v) for k, v in base.items()}
    for k, v in over.items():
        out.setdefault(k, {}).update(v)
    return out


@dataclass(frozen=True, slots=True)
class Seen:
    """One message the relay passed: monotonic time (s), direction, message."""

    t: float
    up: bool  # vehicle -> daemon
    msg: Msg


class Relay:
    """Recording UDP relay between the simulator (vehicle side) and the daemon."""

    def __init__(self, daemon: Addr, signing_key: bytes | None = None) -> None:
        self.daemon = daemon
        self.vside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vside.bind(("127.0.0.1", 0))
        self.cside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cside.bind(("127.0.0.1", 0))
        self.other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a third party's socket
        self.other.bind(("127.0.0.1", 0))
        self.port = int(self.vside.getsockname()[1])
        self.sim_addr: Addr | None = None
        self.seen: list[Seen] = []
        self.dropped_up = 0
        self._blackout = (math.inf, math.inf)
        self._up = MavlinkCodec(250, 250)
        self._down = MavlinkCodec(251, 251)
        if signing_key is not None:  # decode only what is validly signed (the rest counts as bad)
            for c in (self._up, self._down):
                enable_signing(c.mav, signing_key, unix_time_s=time.time())
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def blackout(self, start_s: float, duration_s: float) -> None:
        """Drop every vehicle -> daemon datagram in [start_s, start_s + duration_s) (monotonic)."""
        self._blackout = (start_s, start_s + duration_s)

    def inject(self, data: bytes) -> None:
        """Send raw bytes to the daemon from the vehicle's side (the address it answers)."""
        self.cside.sendto(data, self.daemon)

    def inject_to_vehicle(self, data: bytes) -> None:
        """Send raw bytes to the simulator on the daemon's channel (like a GCS behind a router)."""
        if self.sim_addr is not None:
            self.vside.sendto(data, self.sim_addr)

    def inject_elsewhere(self, data: bytes) -> None:
        """Send raw bytes to the daemon from a third address (not the vehicle's)."""
        self.other.sendto(data, self.daemon)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                socks = [self.vside, self.cside]
            try:
                r, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):  # a socket closed meanwhile (close())
                continue
            for sock in r:
                try:
                    data, addr = sock.recvfrom(65536)
                except OSError:
                    continue
                t = time.monotonic()
                if sock is self.vside:
                    self.sim_addr = (addr[0], addr[1])
                    b0, b1 = self._blackout
                    if b0 <= t < b1:
                        self.dropped_up += 1
                        continue
                    self.cside.sendto(data, self.daemon)
                    msgs = self._up.feed(data)
                    up = True
                else:
                    if self.sim_addr is not None:
                        self.vside.sendto(data, self.sim_addr)
                    msgs = self._down.feed(data)
                    up = False
                with self._lock:
                    self.seen.extend(Seen(t, up, m) for m in msgs)

    def messages(self, mtype: str, *, up: bool | None = None, src_comp: int | None = None) -> list[Seen]:
        """Recorded messages of one type (optionally one direction / source component)."""
        with self._lock:
            items = list(self.seen)
        return [s for s in items if s.msg.get_type() == mtype and (up is None or s.up == up)
                and (src_comp is None or s.msg.get_srcComponent() == src_comp)]

    def wait_for(self, pred: Any, timeout_s: float, what: str) -> Seen:
        """Wait until a recorded message satisfies ``pred(seen)``; returns it."""
        deadline = time.monotonic() + timeout_s
        checked = 0
        while time.monotonic() < deadline:
            with self._lock:
                items = self.seen[checked:]
                checked += len(items)
            for s in items:
                if pred(s):
                    return s
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.vside.close()
        self.cside.close()
        self.other.close()


@dataclass(slots=True)
class Daemon:
    """The ``mavguide`` daemon as a subprocess."""

    proc: subprocess.Popen[bytes]
    port: int
    log_dir: Path
    stderr_path: Path
    signalled_at: float = math.nan
    exited_at: float = math.nan

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 5.0) -> int:
        """Signal, wait (kill after ``timeout_s``); records when it was signalled and exited."""
        signalled_at = time.monotonic()
        if stop_process(self.proc, sig, timeout_s):
            self.signalled_at = signalled_at
            self.exited_at = time.monotonic()
        return int(self.proc.returncode)

    def summary(self) -> dict[str, Any]:
        return json.loads((self.log_dir / "summary.json").read_text())

    def csv_rows(self) -> list[dict[str, str]]:
        import csv

        with (self.log_dir / "guidance.csv").open(newline="") as fh:
            return list(csv.DictReader(fh))


#: the daemon program: ``python -m mavguide``
MAVGUIDE: tuple[str, ...] = ("-m", "mavguide")


def faulty_daemon(*fault_args: str) -> tuple[str, ...]:
    """The daemon with a fault-injecting worker controller (``tests/faults.py``), e.g.
    ``faulty_daemon("--fault", "fail", "--window", "3", "5")``."""
    return (str(REPO / "tests" / "faults.py"), *fault_args)


def start_daemon(workdir: Path, config: Mapping[str, Any], *, engage: str = "auto",
                 extra_args: tuple[str, ...] = (), program: tuple[str, ...] = MAVGUIDE) -> Daemon:
    """Start the daemon (``python -m mavguide``, or ``program``: :func:`faulty_daemon`) listening on
    a free loopback port; wait until it listens."""
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_toml(workdir / "daemon.toml", config)
    port = free_udp_port()
    log_dir = workdir / "logs"
    stderr_path = workdir / "daemon.stderr"
    args = [sys.executable, *program, "--udp", f"127.0.0.1:{port}", "--config", str(cfg_path),
            "--engage", engage, "--log-dir", str(log_dir), *extra_args]
    with stderr_path.open("w") as err:
        proc = subprocess.Popen(args, cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    d = Daemon(proc, port, log_dir, stderr_path)
    deadline = time.monotonic() + DAEMON_START_TIMEOUT_S
    while "listening on udp" not in d.stderr():
        if proc.poll() is not None or time.monotonic() > deadline:
            d.stop()
            raise AssertionError(f"daemon did not start:\n{d.stderr()}")
        time.sleep(0.05)
    return d


@dataclass(slots=True)
class Flight:
    """A daemon, a relay and a simulator wired together."""

    daemon: Daemon
    relay: Relay
    sim: SimHandle
    config: dict[str, Any] = field(default_factory=dict)

    def engaged(self, timeout_s: float = 20.0) -> float:
        """Wait for the daemon's log to say guidance engaged; returns the relay time of the first
        vehicle HEARTBEAT showing OFFBOARD/GUIDED (an upper bound on the engage time).  The wait
        includes the solver prebuild and, on PX4, the takeoff climb before the path starts."""
        deadline = time.monotonic() + timeout_s
        while "guidance engaged" not in self.daemon.stderr():
            if time.monotonic() > deadline or self.daemon.proc.poll() is not None:
                raise AssertionError(f"guidance never engaged:\n{self.daemon.stderr()}")
            time.sleep(0.05)
        return time.monotonic()

    def setpoints(self) -> list[Seen]:
        return self.relay.messages("SET_POSITION_TARGET_LOCAL_NED", up=False)


@contextlib.contextmanager
def flight(workdir: Path, config: Mapping[str, Any] | None = None, *, autopilot: str = "px4",
           engage: str = "auto", daemon_args: tuple[str, ...] = (),
           sim_log: bool = False, signing_key: bytes | None = None,
           program: tuple[str, ...] = MAVGUIDE) -> Iterator[Flight]:
    """Start daemon, relay and simulator (in that order); stop all three afterwards.
    ``sim_log``: the simulator writes its truth CSV (``fl.sim.log_path``); ``signing_key``:
    the simulator's probe client signs (for a simulator with ``sim.signing_key_file``);
    ``program``: the daemon program (:func:`faulty_daemon` injects solver faults)."""
    cfg = merged(BASE_CONFIG, config or {})
    daemon = start_daemon(workdir / "daemon", cfg, engage=engage, extra_args=daemon_args, program=program)
    relay = Relay(("127.0.0.1", daemon.port), signing_key)
    sim: SimHandle | None = None
    try:
        # no ground station asks for streams: what the daemon gets, it asked for itself
        sim = start_sim(workdir / "sim", autopilot=autopilot, config=cfg, udp=("127.0.0.1", relay.port),
                        log=sim_log, signing_key=signing_key, gcs_streams=False)
        yield Flight(daemon, relay, sim, cfg)
    finally:
        daemon.stop()
        if sim is not None:
            sim.stop()
        relay.close()


def is_zero(sp: Msg) -> bool:
    """A zero-velocity, zero-yaw-rate setpoint."""
    return sp.vx == 0.0 and sp.vy == 0.0 and sp.vz == 0.0 and sp.yaw_rate == 0.0
