"""The simulator's asyncio UDP layer: moves datagrams, schedules :class:`mavguide_sim.autopilot.Simulation`.

Only I/O lives here.  ``datagram_received`` feeds the codec and hands decoded messages to the
pure simulation; one task sleeps until the simulation's next deadline (physics step or
telemetry stream) against the loop's monotonic clock and sends what falls due.

The link (``[sim]`` ``uplink_*`` / ``downlink_*``, bursts ``burst_*``, :mod:`mavguide_sim.link`)
delays, jitters and drops datagrams in each direction: a datagram received is handed to the simulation at its
delivery time, one sent is written to the socket at its delivery time (``loop.call_at``).
A reboot of the simulated autopilot restarts the heartbeat sequence number.

Peers: the ``--udp`` target (if any) is permanent; every address that sends a valid MAVLink
frame becomes a peer for :data:`PEER_TIMEOUT_S` after its last frame.  Streams go to every
peer, replies (COMMAND_ACK, requested messages) only to the sender.  Frames addressed to another
peer (a ground station's PARAM_SET to the companion's component, the companion's STATUSTEXT) are
forwarded to it as an autopilot routes between its links (:mod:`mavguide_sim.routing`).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import ipaddress
import logging
from collections.abc import Callable
from pathlib import Path
from typing import IO

from mavguide.link.codec import MavlinkCodec
from mavguide_sim.link import LinkModel, links_from_config
from mavguide_sim.routing import Router
from mavguide_sim.simulation import Simulation, TruthRow
from mavguide_sim.telemetry import Outgoing

__all__ = ["PEER_TIMEOUT_S", "SimServer", "TruthLog", "parse_hostport"]

log = logging.getLogger(__name__)

PEER_TIMEOUT_S = 10.0
Addr = tuple[str, int]


def parse_hostport(text: str) -> Addr:
    """``"HOST:PORT"`` -> (host, port); raises ``ValueError`` naming the problem."""
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"port in {text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range 0..65535")
    return host.strip("[]"), port


class TruthLog:
    """CSV writer of :class:`TruthRow` (t, ENU state, command applied, wind, mode, armed)."""

    def __init__(self, path: str | Path) -> None:
        self._fh: IO[str] = Path(path).open("w", newline="")
        self._w = csv.writer(self._fh)
        self._w.writerow(TruthRow.HEADER)
        self.rows = 0

    def __call__(self, row: TruthRow) -> None:
        self._w.writerow(row.values())
        self.rows += 1

    def close(self) -> None:
        """Flush and close the file."""
        self._fh.close()


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Addr], None]) -> None:
        self._on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: Addr) -> None:  # type: ignore[override]
        self._on_datagram(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        log.debug("socket error (ignored): %s", exc)  # e.g. ICMP port unreachable


class SimServer:
    """Run a :class:`Simulation` as a MAVLink vehicle on one UDP socket.

    Parameters
    ----------
    sim
        The pure simulation (its clock must be the running loop's ``loop.time()``).
    codec
        MAVLink 2 codec with the vehicle's ids (system id, component 1).
    bind
        Local (host, port) to bind; port 0 picks a free one.
    target
        (host, port) to stream to from the start (``--udp``); None waits for a peer (``--listen``).
    """

    def __init__(
        self,
        sim: Simulation,
        codec: MavlinkCodec,
        *,
        bind: Addr,
        target: Addr | None,
        links: tuple[LinkModel, LinkModel] | None = None,
    ) -> None:
        self.sim = sim
        self.codec = codec
        self.uplink, self.downlink = links if links is not None else links_from_config(sim.cfg)
        self._boot_seen = sim.boot_count
        self.bind = bind
        self.target = target
        self.peers: dict[Addr, float] = {}
        #: forwards between peers what is addressed to another of them (a GCS <-> a companion)
        self.router = Router(codec.system_id)
        self.transport: asyncio.DatagramTransport | None = None
        self.sent = 0
        self.started = asyncio.Event()

    @property
    def local_address(self) -> Addr:
        """The bound (host, port), once :meth:`run` has started."""
        if self.transport is None:
            raise RuntimeError("server not started")
        host, port = self.transport.get_extra_info("sockname")[:2]
        return host, port

    @staticmethod
    def default_bind(target: Addr) -> Addr:
        """Bind address for ``--udp``: loopback when the target is loopback, else any."""
        try:
            loop = ipaddress.ip_address(target[0]).is_loopback
        except ValueError:
            loop = target[0] == "localhost"
        return ("127.0.0.1" if loop else "0.0.0.0", 0)

    def _on_datagram(self, data: bytes, addr: Addr) -> None:
        loop = asyncio.get_running_loop()
        now = loop.time()
        if self.uplink.immediate:
            self._deliver(data, addr)
            return
        t = self.uplink.schedule(now, len(data))
        if t is not None:
            loop.call_at(t, self._deliver, data, addr)

    def _deliver(self, data: bytes, addr: Addr) -> None:
        """A datagram comes out of the uplink: decode it and hand it to the simulation."""
        msgs = self.codec.feed(data)
        if not msgs:
            return
        now = asyncio.get_running_loop().time()
        self.peers[addr] = now
        for m in msgs:
            for dest in self.router.forward(m, addr, self._destinations()):
                self._transmit(bytes(m.get_msgbuf()), dest)
            self._send(self.sim.receive(m, now), addr)

    def _send(self, out: list[Outgoing], reply_to: Addr | None) -> None:
        if self.transport is None or not out:
            return
        self._check_boot()
        for o in out:
            data = self.codec.encode(o.msg)
            if o.to == "reply":
                if reply_to is not None:
                    self._transmit(data, reply_to, o.delay_s)
                continue
            for addr in self._destinations():
                self._transmit(data, addr, o.delay_s)

    def _transmit(self, data: bytes, addr: Addr, delay_s: float = 0.0) -> None:
        """Put one datagram on the downlink (now, later, or never), ``delay_s`` after now (s: the
        vehicle's serial transmit queue)."""
        if self.downlink.immediate and delay_s <= 0.0:
            self._sendto(data, addr)
            return
        loop = asyncio.get_running_loop()
        t = self.downlink.schedule(loop.time(), extra_s=delay_s)
        if t is not None:
            loop.call_at(t, self._sendto, data, addr)

    def _sendto(self, data: bytes, addr: Addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)
            self.sent += 1

    def _check_boot(self) -> None:
        """After a reboot the new autopilot's MAVLink sequence starts again at 0."""
        if self.sim.boot_count != self._boot_seen:
            self._boot_seen = self.sim.boot_count
            self.codec.mav.seq = 0

    def _destinations(self) -> list[Addr]:
        dest = list(self.peers)
        if self.target is not None and self.target not in self.peers:
            dest.append(self.target)
        return dest

    def _expire_peers(self, now: float) -> None:
        for addr, t in list(self.peers.items()):
            if now - t > PEER_TIMEOUT_S:
                del self.peers[addr]
                self.router.forget(addr)
                log.info("peer %s:%d silent for %.0f s; no longer streaming to it", *addr, PEER_TIMEOUT_S)

    async def run(self) -> None:
        """Serve until cancelled: the socket, the fixed-step physics and the telemetry."""
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self._on_datagram), local_addr=self.bind
        )
        self.started.set()
        try:
            while True:
                now = loop.time()
                self._send(self.sim.advance(now), None)
                self._expire_peers(now)
                # deadline-based sleep: no drift, whatever the work took
                await asyncio.sleep(max(0.0, self.sim.next_deadline() - loop.time()))
        finally:
            self.transport.close()
            st = self.codec.stats
            sig = self.codec.mav.signing
            log.info(
                "stopped: %d datagrams in, %d messages, %d bad dropped; %d sent; %.1f s simulated; "
                "link lost %d of %d in, %d of %d out (%d, %d of them in %d loss bursts)",
                st.datagrams, st.messages, st.bad, self.sent, self.sim.sim_time_s,
                self.uplink.lost, self.uplink.sent, self.downlink.lost, self.downlink.sent,
                self.uplink.lost_in_burst, self.downlink.lost_in_burst,
                self.uplink.burst.bursts if self.uplink.burst is not None else 0,
            )
            if sig.secret_key is not None:
                log.warning(
                    "signing: %d refused (%d with a wrong signature, %d unsigned), %d good signatures",
                    sig.reject_count, sig.badsig_count, sig.reject_count - sig.badsig_count,
                    sig.goodsig_count,
                )


async def serve(
    sim_factory: Callable[[float], Simulation],
    codec: MavlinkCodec,
    *,
    bind: Addr,
    target: Addr | None,
    on_started: Callable[[SimServer], None] | None = None,
) -> None:
    """Build the simulation on the running loop's clock and serve it until cancelled."""
    loop = asyncio.get_running_loop()
    server = SimServer(sim_factory(loop.time()), codec, bind=bind, target=target)
    task = asyncio.create_task(server.run())
    started = asyncio.create_task(server.started.wait())
    await asyncio.wait({task, started}, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        started.cancel()
        await task  # raises the bind error
    if on_started is not None:
        on_started(server)
    try:
        await task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
