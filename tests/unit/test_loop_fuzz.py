"""Fuzz (issue 8): the pure guidance loop flies on while 10⁵ hostile frames arrive.

CRC-valid MAVLink 2 frames with random payloads of every message id of the dialect, from
foreign system ids and from the vehicle's own ids (from its address every type but the ones it
really streams, HEARTBEAT and the telemetry the daemon uses; from other addresses any type),
plus
truncated and bit-flipped copies, interleaved with the vehicle's real telemetry during a guided
flight on the virtual clock.  Checked: no exception, one setpoint every tick (no gap: the
setpoint period is δ on the virtual clock), every command finite and inside the box, guidance
never dropped out.  The frames go into the pure core (fast); the UDP path is exercised by the
daemon's integration tests.
"""

from __future__ import annotations

import random
import time
from typing import Any

import numpy as np
from test_loop import ARMED, DT, PX4_OFFBOARD, VEH_ADDR, Bench, config, setpoints

from mavguide.link.codec import MavlinkCodec, frame_v2, mavlink2

N_FRAMES = 100_000
#: what a real vehicle streams with its own ids: never forged with them here (a forged
#: LOCAL_POSITION_NED from the vehicle's own address is indistinguishable from the vehicle
#: without signing)
VEHICLE_STREAMS = {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY", "ESTIMATOR_STATUS",
                   "EKF_STATUS_REPORT"}
OTHER_ADDRS = [("127.0.0.1", 40001), ("10.0.0.7", 14550)]


def _frame(rng: random.Random, msg_id: int, cls: Any, sysid: int, compid: int, seq: int) -> bytes:
    """A CRC-valid MAVLink 2 frame of ``msg_id`` with a random payload of any length up to the
    message's full one."""
    n = rng.randint(1, cls.unpacker.size)
    return frame_v2(msg_id, rng.randbytes(n), system_id=sysid, component_id=compid, seq=seq)


def test_hundred_thousand_hostile_frames_during_a_flight() -> None:
    rng = random.Random(8)
    cfg = config(reference={"duration_s": 1000.0}, service={"hold_s": 5.0})
    b = Bench(cfg)
    b.engage()
    b.mode, b.base = PX4_OFFBOARD, ARMED
    classes = sorted(mavlink2.mavlink_map.items())
    ticks = 400
    per_tick = N_FRAMES // ticks
    sent = bad = 0
    sps: list[Any] = []
    t0 = time.perf_counter()
    for k in range(ticks):
        if k % 10 == 0:
            b.heartbeat()
        b.telemetry()
        for j in range(per_tick):
            msg_id, cls = classes[(k * per_tick + j) % len(classes)]
            kind = rng.random()
            elsewhere = kind < 0.25  # the vehicle's ids, any type, from another address: dropped
            own = elsewhere or (kind < 0.5 and cls.msgname not in VEHICLE_STREAMS)
            sysid, compid = (1, 1) if own else (rng.choice([2, 42, 255]), rng.choice([1, 190, 191]))
            data = _frame(rng, msg_id, cls, sysid, compid, rng.randrange(256))
            r = rng.random()
            if r < 0.1:
                data = data[: rng.randrange(1, len(data))]  # truncated
                bad += 1
            elif r < 0.2:
                i = rng.randrange(len(data))
                data = data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1:]  # bit flip
                bad += 1
            if elsewhere:
                addr = rng.choice(OTHER_ADDRS)
            else:
                addr = VEH_ADDR if (own or rng.random() < 0.5) else rng.choice(OTHER_ADDRS)
            b.loop.datagram_received(data, addr, b.t)
            sent += 1
        msgs, end, _job = b.tick()
        b.t += DT
        assert end.record is not None
        assert end.record.action in ("guide", "hold"), end.record
        sp = setpoints(msgs)
        assert len(sp) == 1, f"tick {k}: {len(sp)} setpoints"
        sps += sp
    elapsed = time.perf_counter() - t0
    v = np.array([[s.vx, s.vy, s.vz, s.yaw_rate] for s in sps])
    assert sent >= N_FRAMES
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(v)) <= cfg.controller.u_max + 1e-9
    summary = b.loop.summary_extra()
    assert summary["final_phase"] == "guiding"
    assert summary["link"]["other_address"] > 0.2 * N_FRAMES * 0.8  # forged ids from elsewhere
    assert summary["link"]["repins"] == 0
    guided = sum(not (s.vx == s.vy == s.vz == s.yaw_rate == 0.0) for s in sps)
    assert guided > 0.9 * ticks  # it kept guiding (a forged ACK or mode is no reason to stop)
    assert summary["codec"]["bad"] >= bad // 2  # most corrupted frames fail the CRC
    print(f"{sent} frames ({bad} corrupted) in {elapsed:.1f} s; codec {summary['codec']}; "
          f"companion {summary['companion']}; link other_address {summary['link']['other_address']}")


def test_frame_v2_carries_a_real_payload_that_decodes_back() -> None:
    """The fuzzer's framing is real MAVLink 2: a packed HEARTBEAT's payload, re-framed, decodes to
    the same message (so the random payloads above do reach the loop's message handlers)."""
    tx = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    packed = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(tx)
    payload = packed[10:-2]  # MAVLink 2: 10-byte header, 2-byte CRC
    data = frame_v2(0, payload, system_id=3, component_id=1, seq=packed[4])
    assert data == packed  # byte for byte what pymavlink's own packer writes
    (msg,) = MavlinkCodec(1, 191).feed(data)
    assert (msg.get_type(), msg.custom_mode, msg.get_srcSystem()) == ("HEARTBEAT", 6 << 16, 3)
