"""Fuzz (issue 8): the pure guidance loop flies on while 10⁵ hostile frames arrive.

CRC-valid MAVLink 2 frames with random payloads of every message id of the dialect, from
foreign system ids and from the vehicle's own ids (from its address every type but the ones it
really streams, HEARTBEAT and the telemetry the daemon uses; from other addresses any type),
plus
truncated and bit-flipped copies, interleaved with the vehicle's real telemetry during a guided
flight on the virtual clock; and, from the vehicle's own ids and address, LOCAL_POSITION_NED /
ATTITUDE with forged timestamps (0.15 s to 10⁶ s ahead of the vehicle's clock, metres off) and
stalls of the real telemetry whose queued samples then arrive in a burst, oldest first.  Checked:
no exception, one setpoint every tick (no gap: the setpoint period is δ on the virtual clock),
every command finite and inside the box, no guidance from a sample older than state_timeout_s
by its vehicle time (a burst of old samples is not fresh), never from a forged one, no reboot,
guidance never dropped out while the real state was fresh.  The frames go into the pure core
(fast); the UDP path is exercised by the daemon's integration tests.
"""

from __future__ import annotations

import math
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
    sent = bad = forged = 0
    sps: list[Any] = []
    queued: list[tuple[float, bytes]] = []  # (vehicle time on the loop clock, frame) held back by a stall
    newest_s = b.t - DT  # the newest real sample delivered (its vehicle time on the loop clock)
    fresh_ticks = 0
    guided_x: list[np.ndarray] = []
    t0 = time.perf_counter()
    for k in range(ticks):
        if k % 10 == 0:
            b.heartbeat()
        # the real telemetry of this tick (the vehicle's clock runs at the loop's rate)
        b.boot_ms += round(DT * 1000)
        real = [b.tx.encode(mavlink2.MAVLink_local_position_ned_message(b.boot_ms, *b.pos_ned, 0, 0, 0)),
                b.tx.encode(mavlink2.MAVLink_attitude_message(b.boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))]
        queued += [(b.t, f) for f in real]
        phase = k % 80
        if 40 <= phase < 50:
            pass  # a stall: the link holds the samples back
        elif phase == 50:  # the stall ends: the first half of the queue arrives in a burst (0.5-1 s old)
            for _tv, f in queued[:10]:
                b.loop.datagram_received(f, VEH_ADDR, b.t)
            newest_s = queued[9][0]
            queued = queued[10:]
        else:
            for tv, f in queued:
                b.loop.datagram_received(f, VEH_ADDR, b.t)
                newest_s = tv
            queued = []
        if rng.random() < 0.3:  # a forged timestamp from the vehicle's own ids and address
            ahead_ms = round(10 ** rng.uniform(math.log10(150.0), 9.0))
            ms = min(b.boot_ms + ahead_ms, 2**32 - 1)
            off = rng.uniform(2.0, 50.0)
            n, e, d = b.pos_ned
            msg = (mavlink2.MAVLink_local_position_ned_message(ms, n + off, e - off, d, 1.0, 0.0, 0.0)
                   if rng.random() < 0.5 else
                   mavlink2.MAVLink_attitude_message(ms, 0.1, 0.1, 0.3 + off / 10, 0.0, 0.0, 1.0))
            b.loop.datagram_received(b.tx.encode(msg), VEH_ADDR, b.t)
            forged += 1
        fresh = b.t - newest_s <= cfg.service.state_timeout_s + 1e-9
        fresh_ticks += fresh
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
        if not fresh:
            age = b.t - DT - newest_s
            assert end.record.action == "hold", f"tick {k}: guided from a sample {age:.2f} s old"
        if end.record.action == "guide":
            guided_x.append(end.record.x[0:3])
        sp = setpoints(msgs)
        assert len(sp) == 1, f"tick {k}: {len(sp)} setpoints"
        sps += sp
    elapsed = time.perf_counter() - t0
    v = np.array([[s.vx, s.vy, s.vz, s.yaw_rate] for s in sps])
    # in the vehicle's heading frame (the box is on the body command): LOCAL_NED setpoints (the
    # daemon's choice while the firmware is unknown) rotated back by the real yaw (0.3 rad)
    c, sn = math.cos(0.3), math.sin(0.3)
    for k, s in enumerate(sps):
        if s.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED:
            v[k, 0:2] = (c * s.vx + sn * s.vy, -sn * s.vx + c * s.vy)
    assert sent >= N_FRAMES
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(v)) <= cfg.controller.u_max * (1 + 1e-6)  # float32 fields
    summary = b.loop.summary_extra()
    assert summary["final_phase"] == "guiding"
    c = summary["companion"]
    assert c["reboots"] == 0
    assert c["time_ahead"] == forged  # every forged timestamp ignored
    assert c["glitches"] == 0  # ... so none was ever compared with the real estimate
    xs = np.array(guided_x)
    np.testing.assert_allclose(xs, np.tile(xs[0], (len(xs), 1)), atol=1e-9)  # only the real position flew
    assert summary["link"]["other_address"] > 0.2 * N_FRAMES * 0.8  # forged ids from elsewhere
    assert summary["link"]["repins"] == 0
    guided = sum(not (s.vx == s.vy == s.vz == s.yaw_rate == 0.0) for s in sps)
    assert guided > 0.9 * fresh_ticks  # it kept guiding (a forged ACK, mode or timestamp: no reason to stop)
    assert fresh_ticks < ticks - 20  # the stalls made the state stale for a while
    assert summary["codec"]["bad"] >= bad // 2  # most corrupted frames fail the CRC
    print(f"{sent} frames ({bad} corrupted, {forged} forged timestamps) in {elapsed:.1f} s; "
          f"codec {summary['codec']}; "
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
