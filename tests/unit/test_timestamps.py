"""Telemetry timestamps are not trusted (issue 17 item 5), on the virtual clock of test_loop.

A forged ``time_boot_ms`` ahead of the vehicle-clock mapping is ignored (it neither skips the
position-jump check nor makes the genuine samples after it "time going backwards", nor looks like
a reboot); freshness is judged on the mapped sample time, so a burst of queued old samples is not
fresh; the link getting faster (every sample ahead, consistently) moves the mapping.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_loop import DT, VEH_ADDR, Bench, config

from mavguide.link.codec import mavlink2
from mavguide.link.sample_gate import REMAP_SAMPLES


def _lpn(b: Bench, boot_ms: int, north_off_m: float = 0.0) -> bytes:
    n, e, d = b.pos_ned
    msg = mavlink2.MAVLink_local_position_ned_message(boot_ms, n + north_off_m, e, d, 0.0, 0.0, 0.0)
    return b.tx.encode(msg)


def _att(b: Bench, boot_ms: int) -> bytes:
    return b.tx.encode(mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))


def _flying() -> Bench:
    b = Bench(config(reference={"duration_s": 100.0}, service={"hold_s": 5.0}))
    b.engage()
    for _ in range(10):
        b.step()
    return b


@pytest.mark.parametrize("ahead_s", [0.15, 5.0, 4.0e6])
def test_a_forged_timestamp_from_the_future_is_ignored_mid_flight(ahead_s: float) -> None:
    """One CRC-valid LOCAL_POSITION_NED from the vehicle's address, 2 m off, ``ahead_s`` ahead of
    the vehicle's clock now (4e6 s: near the uint32 limit of time_boot_ms)."""
    b = _flying()
    x_true = b.loop.companion.state()
    forged_ms = min(b.boot_ms + round((DT + ahead_s) * 1000), 2**32 - 1)  # the last sample is DT old
    b.loop.datagram_received(_lpn(b, forged_ms, north_off_m=2.0), VEH_ADDR, b.t)
    recs: list[Any] = []
    for _ in range(30):  # 3 s of genuine telemetry after it
        _msgs, end, _job = b.step()
        recs.append(end.record)
    assert [r.action for r in recs] == ["guide"] * 30  # no hold, no stop
    xs = np.array([r.x for r in recs])
    np.testing.assert_allclose(xs[:, 0:3], np.tile(x_true[0:3], (30, 1)), atol=1e-9)  # never the forged one
    st = b.loop.companion.stats
    assert (st.time_ahead, st.time_backwards, st.reboots, st.glitches) == (1, 0, 0, 0)
    assert str(b.loop.companion.phase) == "guiding"


def test_a_forged_timestamp_within_the_margin_meets_the_jump_check() -> None:
    """0.05 s ahead (inside service.time_ahead_max_s): accepted as a sample, so the position-jump
    check judges it: a 2 m glitch, zero velocity until the genuine estimate is back; of the genuine
    samples after it only those within 0.05 s of it (here the next one) are "time going backwards"."""
    b = _flying()
    forged_ms = b.boot_ms + round((DT + 0.05) * 1000)
    b.loop.datagram_received(_lpn(b, forged_ms, north_off_m=2.0), VEH_ADDR, b.t)
    actions = []
    for _ in range(10):
        _msgs, end, _job = b.step()
        assert end.record is not None
        actions.append(end.record.action)
    st = b.loop.companion.stats
    assert (st.time_ahead, st.time_backwards, st.reboots, st.glitches) == (0, 1, 0, 1)
    assert actions[0] == "hold"  # the forged sample is held as a glitch, never flown
    assert actions[-1] == "guide"  # the genuine estimate came back


def test_a_queued_burst_of_old_samples_is_not_fresh() -> None:
    """The link stalls 1 s; then the samples of its first half arrive at once (0.5-1.0 s old):
    on arrival they are new, by their time they are stale: zero velocity, not guidance."""
    b = _flying()
    queued: list[bytes] = []
    for k in range(10):  # 1 s in which the vehicle samples on but nothing arrives
        b.boot_ms += round(DT * 1000)
        if k < 5:
            queued += [_lpn(b, b.boot_ms), _att(b, b.boot_ms)]
        _msgs, end, _job = b.step(telemetry=False)
    for f in queued:  # the burst: accepted (new, in order), but old
        b.loop.datagram_received(f, VEH_ADDR, b.t)
    assert b.loop.companion.stats.time_backwards == 0
    _msgs, end, job = b.step(telemetry=False)
    assert end.record is not None
    assert end.record.action == "hold"
    assert job is None
    b._tel_t = b.t - DT  # the stream resumes at the vehicle's current time
    _msgs, end, job = b.step()
    assert end.record is not None
    assert end.record.action == "guide"  # a sample of now: fresh again


def test_the_link_getting_faster_moves_the_mapping() -> None:
    """Every sample from some point on arrives 0.4 s sooner than any before (a queue drained):
    a few are ignored, then the mapping moves; no reboot, no glitch, guidance goes on."""
    b = _flying()
    b.boot_ms += 400
    actions = []
    for _ in range(15):
        _msgs, end, _job = b.step()
        assert end.record is not None
        actions.append(end.record.action)
    st = b.loop.companion.stats
    assert st.time_ahead == 2 * (REMAP_SAMPLES - 1)  # both streams
    assert (st.reboots, st.time_backwards, st.glitches) == (0, 0, 0)
    assert actions[REMAP_SAMPLES - 1:] == ["guide"] * (15 - REMAP_SAMPLES + 1)
    assert str(b.loop.companion.phase) == "guiding"


def test_a_mapping_margin_not_below_the_state_timeout_is_refused() -> None:
    from mavguide.config import ConfigError

    with pytest.raises(ConfigError, match=r"service\.time_ahead_max_s"):
        config(service={"time_ahead_max_s": 0.3, "state_timeout_s": 0.3})
