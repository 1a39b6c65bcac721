"""Fixtures that run the real simulator (``python -m sim``) on loopback UDP.

Reusable by any integration test (the daemon's too)::

    def test_x(sim_factory):
        sim = sim_factory(autopilot="ardupilot", config=hover_config(z_m=2.0))  # or hover(...)
        sim.client.arm()                      # a GCS-like pymavlink client already talking to it
        sim.address                           # the simulator's own (host, port)
        gcs = sim.new_client(system_id=200)   # another client, e.g. a "pilot" switching modes

    def test_y(px4_sim): ...                  # PX4 flavour, on the ground, default config
    def test_z(ardupilot_sim): ...

To point the simulator at another program (e.g. the daemon listening on a port), pass
``udp=("127.0.0.1", port)``: the simulator streams there, and the probe client (which talks to
the simulator's own address) still sees every stream, so the fixture can wait for the first
heartbeat without owning that port.  ``listen=True`` binds a free port instead (``--listen``).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from gcs_streams import request_gcs_streams
from mav_calls import MavCalls

from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.signing import enable_signing

__all__ = ["MavClient", "SimHandle", "free_udp_port", "hover_config", "start_sim", "write_toml"]

REPO = Path(__file__).resolve().parents[2]
Addr = tuple[str, int]
Msg = Any

START_TIMEOUT_S = 15.0


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError("TOML here takes finite numbers only")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def write_toml(path: Path, data: Mapping[str, Any]) -> Path:
    """Write a mavguide config: ``{"section": {"key": value, "sub": {...}, "tables": [{...}]}}``."""
    lines: list[str] = []

    def table(name: str, body: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in body.items() if not isinstance(v, Mapping) and not _is_tables(v)}
        lines.append(f"[{name}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in body.items():
            if isinstance(v, Mapping):
                table(f"{name}.{k}", v)
            elif _is_tables(v):
                for t in v:
                    lines.append(f"[[{name}.{k}]]")
                    lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in t.items())

    for section, body in data.items():
        table(section, body)
    path.write_text("\n".join(lines) + "\n")
    return path


def _is_tables(v: Any) -> bool:
    return isinstance(v, list | tuple) and bool(v) and all(isinstance(t, Mapping) for t in v)


class MavClient(MavCalls):
    """A blocking pymavlink (MAVLink 2) client over a real UDP socket: a GCS or a companion; its
    calls (``wait_for``, ``command_long``, ``arm``, ``stream_setpoints`` ...) are
    :class:`~mav_calls.MavCalls`'.

    Parameters
    ----------
    remote
        Where to send; None learns it from the first datagram received.
    system_id, component_id
        Our ids (default 255/190, a ground station).
    bind
        Local address (port 0 = any free port).
    """

    def __init__(
        self,
        remote: Addr | None = None,
        *,
        system_id: int = 255,
        component_id: int = 190,
        bind: Addr = ("127.0.0.1", 0),
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.remote = remote
        self.codec = MavlinkCodec(system_id, component_id)
        self.target_system = 1

    @property
    def address(self) -> Addr:
        """Our bound (host, port)."""
        host, port = self.sock.getsockname()[:2]
        return host, port

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def send(self, msg: Msg) -> None:
        """Encode and send one message to :attr:`remote`."""
        if self.remote is None:
            raise RuntimeError("remote unknown: receive something first")
        self.sock.sendto(self.codec.encode(msg), self.remote)

    def send_raw(self, data: bytes) -> None:
        """Send bytes as they are (garbage tests)."""
        assert self.remote is not None
        self.sock.sendto(data, self.remote)

    def recv(self, timeout_s: float) -> list[tuple[float, Msg]]:
        """Messages of one datagram (empty on timeout), each with its monotonic arrival time."""
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not r:
            return []
        data, addr = self.sock.recvfrom(65535)
        t = time.monotonic()
        if self.remote is None:
            self.remote = (addr[0], addr[1])
        return [(t, m) for m in self.codec.feed(data)]

    def drain(self) -> None:
        """Drop whatever is queued on the socket."""
        while self.recv(0.0):
            pass

    def now(self) -> float:
        """The clock :meth:`recv` waits on: the monotonic clock (s)."""
        return time.monotonic()


def stop_process(proc: subprocess.Popen[Any], sig: int, timeout_s: float) -> bool:
    """Send ``sig`` to a running ``proc`` and wait, killing it after ``timeout_s``.

    Returns True when the process was still running (and so was signalled).
    """
    if proc.poll() is not None:
        return False
    proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return True


@dataclass
class SimHandle:
    """A running simulator subprocess and a probe client talking to it."""

    proc: subprocess.Popen[str]
    address: Addr
    autopilot: str
    system_id: int
    client: MavClient
    target: Addr | None = None
    log_path: Path | None = None
    stderr_path: Path | None = None
    start_line: str = ""
    _stopped: bool = field(default=False, repr=False)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> int:
        """Signal the process and wait; returns its exit code (kills it after ``timeout_s``)."""
        if not self._stopped:
            self._stopped = True
            self.client.close()
            stop_process(self.proc, sig, timeout_s)
        return int(self.proc.returncode)

    def stderr(self) -> str:
        """What the simulator logged so far."""
        return self.stderr_path.read_text() if self.stderr_path else ""

    def new_client(self, **kw: Any) -> MavClient:
        """Another client (e.g. a companion 1/191 or a second GCS) aimed at the simulator."""
        c = MavClient(self.address, **kw)
        c.target_system = self.system_id
        return c


def start_sim(
    workdir: Path,
    *,
    autopilot: str = "px4",
    config: Mapping[str, Any] | None = None,
    udp: Addr | None = None,
    listen: bool = False,
    system_id: int = 1,
    seed: int | None = None,
    log: bool = False,
    extra_args: Iterable[str] = (),
    verbose: bool = True,
    signing_key: bytes | None = None,
    gcs_streams: bool = True,
) -> SimHandle:
    """Start ``python -m sim`` and wait for its first heartbeat on a probe client.

    Parameters
    ----------
    workdir
        Where the config, the truth CSV (``truth.csv``) and stderr (``sim.stderr``) go.
    autopilot
        ``"px4"`` or ``"ardupilot"``.
    config
        Extra config sections (written as TOML, passed with ``--config``).
    udp
        ``--udp`` target; default: a fresh free loopback port nobody listens on (the
        simulator's own address still answers, which is what the probe client uses).
    listen
        Use ``--listen 127.0.0.1:<free port>`` instead of ``--udp``.
    signing_key
        The probe client signs with this key (for a simulator started with a signing key).
    gcs_streams
        ArduCopter streams nothing but its heartbeat until asked (SRn_* = 0); the probe then
        asks as a ground station does on connect (:func:`request_gcs_streams`).  False: ask
        nothing (a test of what the vehicle sends unasked, or of who asks).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    n = len(list(workdir.glob("sim*.stderr")))
    args = [sys.executable, "-m", "mavguide_sim", "--autopilot", autopilot, "--system-id", str(system_id)]
    if verbose:
        args.append("-v")
    target: Addr | None = None
    if listen:
        args += ["--listen", f"127.0.0.1:{free_udp_port()}"]
    else:
        target = udp or ("127.0.0.1", free_udp_port())
        args += ["--udp", f"{target[0]}:{target[1]}"]
    if config:
        args += ["--config", str(write_toml(workdir / f"sim{n}.toml", config))]
    if seed is not None:
        args += ["--seed", str(seed)]
    log_path = workdir / f"truth{n}.csv" if log else None
    if log_path is not None:
        args += ["--log", str(log_path)]
    args += list(extra_args)
    stderr_path = workdir / f"sim{n}.stderr"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with stderr_path.open("w") as err:
        proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
    line = proc.stdout.readline() if r else ""
    m = re.search(r"on udp ([\d.]+):(\d+)", line)
    if not m:
        proc.kill()
        proc.wait()
        raise AssertionError(f"simulator did not start: {line!r}\n{stderr_path.read_text()}")
    address = (m.group(1), int(m.group(2)))
    client = MavClient(address)
    client.target_system = system_id
    if signing_key is not None:
        enable_signing(client.codec.mav, signing_key, unix_time_s=time.time())
    handle = SimHandle(
        proc, address, autopilot, system_id, client, target, log_path, stderr_path, line.strip()
    )
    try:
        client.heartbeat()  # makes the probe a peer: it gets every stream from now on
        # and ask for a heartbeat now rather than waiting up to a second for the 1 Hz one
        client.send(mavlink2.MAVLink_command_long_message(
            system_id, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0
        ))
        client.wait_for(
            "HEARTBEAT", lambda hb: (hb.get_srcSystem(), hb.get_srcComponent()) == (system_id, 1), 5.0
        )
        if autopilot == "ardupilot" and gcs_streams:
            request_gcs_streams(client, system_id, config or {})
    except AssertionError:
        handle.stop()
        raise
    return handle


@pytest.fixture
def sim_factory(tmp_path: Path) -> Iterator[Callable[..., SimHandle]]:
    """``sim_factory(**start_sim kwargs) -> SimHandle``; every simulator is stopped afterwards."""
    started: list[SimHandle] = []

    def make(**kw: Any) -> SimHandle:
        h = start_sim(tmp_path / f"sim{len(started)}", **kw)
        started.append(h)
        return h

    yield make
    for h in started:
        with contextlib.suppress(Exception):
            h.stop()


@pytest.fixture
def px4_sim(sim_factory: Callable[..., SimHandle]) -> SimHandle:
    """A PX4-flavoured simulator, on the ground, disarmed, in Hold."""
    return sim_factory(autopilot="px4")


@pytest.fixture
def ardupilot_sim(sim_factory: Callable[..., SimHandle]) -> SimHandle:
    """An ArduCopter-flavoured simulator, on the ground, disarmed, in STABILIZE."""
    return sim_factory(autopilot="ardupilot")


def hover_config(z_m: float = 2.0, yaw_enu_rad: float = 0.0, **sim: Any) -> dict[str, Any]:
    """Config that starts the vehicle armed and hovering at (0, 0, z) ENU with heading ψ (rad)."""
    return {
        "sim": {"start_on_ground": False, **sim},
        "truth": {"initial_state": [0.0, 0.0, z_m, yaw_enu_rad, 0.0, 0.0, 0.0, 0.0]},
    }


@pytest.fixture
def hover() -> Callable[..., dict[str, Any]]:
    """:func:`hover_config`, for ``sim_factory(config=hover(z_m=2.0, auto_disarm_s=0))``."""
    return hover_config
