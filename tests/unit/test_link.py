"""The simulator's link model: bursty (Gilbert-Elliott) loss beside i.i.d. loss, by its statistics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mavguide.config import SimConfig
from mavguide_sim.link import BurstChannel, LinkModel, links_from_config


def _runs(flags: list[bool]) -> list[int]:
    """Lengths of the runs of True in ``flags``."""
    return [len(list(g)) for k, g in itertools.groupby(flags) if k]


def test_burst_channel_has_its_sojourns_and_its_time_fraction() -> None:
    ch = BurstChannel(2.0, 0.2, 1.0, np.random.default_rng(4))
    spans = ch.intervals(0.0, 4000.0)
    lengths = np.array([e - s for s, e in spans])
    gaps = np.array([b[0] - a[1] for a, b in itertools.pairwise(spans)])
    assert len(spans) == pytest.approx(4000.0 / 2.2, rel=0.1)
    assert lengths.mean() == pytest.approx(0.2, rel=0.08)
    assert gaps.mean() == pytest.approx(2.0, rel=0.08)
    assert lengths.std() == pytest.approx(lengths.mean(), rel=0.15)  # exponential: σ = mean
    assert (gaps > 0).all()
    assert lengths.sum() / 4000.0 == pytest.approx(0.2 / 2.2, rel=0.1)
    # bad() agrees with the intervals, also for queries a little out of order (two directions)
    probe = np.random.default_rng(0).uniform(3970.0, 3999.0, 2000)
    for t in sorted(probe)[::-1][:50] + list(probe):
        assert ch.bad(float(t)) == any(s <= t < e for s, e in spans)


def test_bursty_link_loses_in_runs_a_50_hz_stream_sees_as_drops_of_the_burst_length() -> None:
    """A 50 Hz stream over a link with 0.2 s bursts every 2 s: ~9 % lost as with i.i.d. loss of
    the same rate, but in runs of ~10 datagrams (0.2 s), and a loss follows a loss ~90 % of the
    time (i.i.d.: 9 %)."""
    dt = 0.02
    burst = BurstChannel(2.0, 0.2, 1.0, np.random.default_rng(11))
    bursty = LinkModel(0.01, 0.0, 0.0, np.random.default_rng(1), burst)
    iid = LinkModel(0.01, 0.0, 0.2 / 2.2, np.random.default_rng(2))
    n = 200_000
    lost_b = [bursty.schedule(k * dt) is None for k in range(n)]
    lost_i = [iid.schedule(k * dt) is None for k in range(n)]
    frac = 0.2 / 2.2
    assert np.mean(lost_b) == pytest.approx(frac, rel=0.1)
    assert np.mean(lost_i) == pytest.approx(frac, rel=0.1)
    assert bursty.lost == bursty.lost_in_burst == sum(lost_b)
    runs_b, runs_i = _runs(lost_b), _runs(lost_i)
    assert np.mean(runs_b) * dt == pytest.approx(0.2 + dt / 2, rel=0.15)  # a run covers the burst
    assert np.mean(runs_i) < 1.2
    lb, li = np.array(lost_b), np.array(lost_i)
    assert lb[1:][lb[:-1]].mean() > 0.8  # P(lost | previous lost)
    assert li[1:][li[:-1]].mean() == pytest.approx(frac, abs=0.02)
    # the longest silence the stream sees: bursts of 0.1-0.3 s and longer ones (exponential tail)
    assert 0.3 < max(runs_b) * dt < 2.0


def test_partial_loss_in_a_burst_and_good_state_loss_both_apply() -> None:
    burst = BurstChannel(0.5, 0.5, 0.5, np.random.default_rng(3))
    link = LinkModel(0.0, 0.0, 0.1, np.random.default_rng(5), burst)
    n, dt = 100_000, 0.01
    bad, lost = [], []
    for k in range(n):
        bad.append(burst.bad(k * dt))
        lost.append(link.schedule(k * dt) is None)
    lb = [lo for lo, b in zip(lost, bad, strict=True) if b]
    lg = [lo for lo, b in zip(lost, bad, strict=True) if not b]
    assert np.mean(lb) == pytest.approx(0.5, abs=0.02)
    assert np.mean(lg) == pytest.approx(0.1, abs=0.01)
    assert not link.immediate


def test_links_from_config_share_one_burst_channel_and_keep_the_iid_streams() -> None:
    up, down = links_from_config(SimConfig(burst_good_s=1.0, burst_bad_s=0.25, uplink_loss=0.1, seed=7))
    assert up.burst is not None
    assert up.burst is down.burst
    assert (up.burst.good_mean_s, up.burst.bad_mean_s, up.burst.bad_loss) == (1.0, 0.25, 1.0)
    # both directions fall silent together: every datagram sent inside a burst is lost
    ts = np.arange(0.0, 60.0, 0.01)
    for t in ts:
        if up.burst.bad(float(t)):
            assert up.schedule(float(t)) is None
            assert down.schedule(float(t)) is None
    plain_up, plain_down = links_from_config(SimConfig(uplink_loss=0.1, seed=7))
    assert plain_up.burst is None
    assert plain_down.burst is None
    # without bursts the i.i.d. draws are those of before (the seed's first two streams)
    ref = LinkModel(0.002, 0.001, 0.1, np.random.default_rng(np.random.SeedSequence(7).spawn(2)[0]))
    assert [plain_up.schedule(k * 0.01) for k in range(500)] == [ref.schedule(k * 0.01) for k in range(500)]


def test_burst_channel_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="burst channel"):
        BurstChannel(0.0, 0.2, 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="burst channel"):
        BurstChannel(1.0, 0.2, 1.5, np.random.default_rng(0))


def test_link_latency_is_half_the_median_of_the_last_window_after_every_answer() -> None:
    """one_way_s is kept from the last answer (read on every telemetry sample): after each answer
    it is half the median of the last ``window`` round trips, unchanged by ignored answers, None
    after a reset."""
    import random
    import statistics

    from mavguide.link.timesync import LinkLatency

    rnd = random.Random(4)
    lat = LinkLatency(window=5)
    assert lat.one_way_s is None
    rtts: list[float] = []
    t = 0.0
    for _ in range(60):
        t += 0.5
        ts1 = lat.request(t)
        rtt = rnd.choice([rnd.uniform(0.01, 0.2), 3.0])  # 3 s: beyond max_rtt_s, ignored
        before = lat.one_way_s
        got = lat.handle(tc1=1, ts1=ts1, now_s=t + rtt)  # the round trip as the clock measured it
        if got is None:
            assert lat.one_way_s == before
            continue
        rtts.append(got)
        assert lat.one_way_s == 0.5 * statistics.median(rtts[-5:])
    lat.reset()
    assert lat.one_way_s is None
