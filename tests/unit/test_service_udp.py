"""The daemon's UDP socket: datagrams already queued are read in the same event-loop iteration, in
order (LOCAL_POSITION_NED and ATTITUDE arrive back to back at 100 Hz each; an iteration per
datagram cost more than the datagram's own work)."""

from __future__ import annotations

import asyncio
import socket
import struct
import time
from pathlib import Path

from mavguide.app.service import DRAIN_MAX, ServiceOptions, _open_udp, _Service
from mavguide.config import from_dict
from mavguide.link.codec import MavlinkCodec, mavlink2


def _tlog_frames(path: Path) -> list[bytes]:
    data, out, k = path.read_bytes(), [], 0
    while k < len(data):
        k += 8  # the timestamp
        n = 12 + data[k + 1] + (13 if data[k + 2] & 1 else 0)
        out.append(data[k:k + n])
        k += n
    return out


def test_queued_datagrams_are_read_in_one_iteration_in_order(tmp_path: Path) -> None:
    cfg = from_dict({"controller": {"law": "lbsc"}})  # no NMPC to build: only the shell is the point
    svc = _Service(cfg, ServiceOptions(listen=("127.0.0.1", 0), log_dir=tmp_path), None, time.monotonic, None)
    sender = MavlinkCodec(7, 1)
    burst = [sender.encode(mavlink2.MAVLink_attitude_message(k, 0.0, 0.0, 0.1 * k, 0.0, 0.0, 0.0))
             for k in range(DRAIN_MAX + 4)]

    async def run() -> list[int]:
        transport, drain = await _open_udp(svc, ("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for data in burst:  # loopback: queued in the daemon's socket when sendto returns
                tx.sendto(data, ("127.0.0.1", port))
            seen = []
            for _ in range(4):  # event-loop iterations, one each
                await asyncio.sleep(0)
                seen.append(svc._rx)
            for _ in range(200):  # a loaded machine: the rest arrives (bounded wait)
                if svc._rx == len(burst):
                    break
                await asyncio.sleep(0.005)
            return seen
        finally:
            tx.close()
            transport.close()
            drain.close()

    try:
        seen = asyncio.run(run())
    finally:
        svc.executor.shutdown(wait=False)
        assert svc.recorder is not None
        svc.recorder.tlog.close()
    # the first wake-up read the one asyncio handed over plus DRAIN_MAX queued ones, the next the rest
    reads = [n for n in seen if n]
    assert reads[:2] == [1 + DRAIN_MAX, len(burst)], seen
    assert svc._rx == len(burst)
    assert _tlog_frames(tmp_path / "flight.tlog") == burst  # every datagram, in the order sent
    assert struct.unpack_from("<I", burst[-1], 10)[0] == len(burst) - 1
