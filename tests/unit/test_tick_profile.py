"""The daemon's own measurements of a flight (issue 22): the per-section profile of the event-loop
thread, its bounded histograms, and the telemetry-to-setpoint latency in summary.json."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from sim_pair import SimPair

from mavguide.config import Config, from_dict
from mavguide.link.loop import GuidanceLoop
from mavguide.link.tick_profile import SECTIONS, Histogram, TickProfile


def test_histogram_percentiles_are_within_its_resolution() -> None:
    rng = np.random.default_rng(3)
    values = rng.lognormal(mean=-2.0, sigma=1.5, size=20000)  # ms, 0.001 .. 10
    h = Histogram()
    for v in values:
        h.add(float(v))
    h.add(math.nan)
    h.add(-1.0)  # ignored
    assert h.count == values.size
    assert h.max == pytest.approx(values.max())
    assert h.sum == pytest.approx(values.sum())
    for q in (50, 90, 99):
        assert h.percentile(q) == pytest.approx(float(np.percentile(values, q)), rel=0.011)
    assert len(h._counts) < 1000  # bounded by the range of the values, not their number
    assert Histogram().summary()["p99"] is None


def test_laps_go_to_their_sections_and_only_guided_periods_count() -> None:
    clock = iter(range(0, 10**9, 1000))  # every read advances 1 µs
    prof = TickProfile(lambda: next(clock))
    prof.start()
    prof.lap("decode")        # 1 µs
    prof.lap("estimator")     # 1 µs
    prof.period()             # not guided: dropped
    prof.start()
    prof.lap("prediction")
    prof.lap("prediction")
    prof.guided()
    prof.lap("encode")
    prof.period()
    rep = prof.as_dict()
    assert rep is not None
    assert rep["guided_periods"] == 1
    s = rep["sections"]
    assert s["prediction"]["max"] == pytest.approx(0.002, rel=0.02)
    assert s["encode"]["max"] == pytest.approx(0.001, rel=0.02)
    assert s["decode"]["max"] == 0.0
    assert rep["total"]["max"] == pytest.approx(0.003, rel=0.02)
    assert set(s) == set(SECTIONS)
    off = TickProfile()
    off.start()
    off.lap("decode")
    off.period()
    assert off.as_dict() is None


FIFTY_HZ: dict[str, Any] = {
    "controller": {"dt_s": 0.02, "law": "lbsc", "u_max": 1.0},
    "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                  "speed": 0.3, "origin": "engage", "duration_s": 4.0},
    "service": {"telemetry_rate_hz": 100.0},
    "compensation": {"filter": True, "predict": True},
    "sim": {"ekf_noise_pos_m": 0.0, "uplink_delay_s": 0.0, "uplink_jitter_s": 0.0,
            "downlink_delay_s": 0.0, "downlink_jitter_s": 0.0},
}


def test_fifty_hz_flight_reports_latency_and_profile() -> None:
    """50 Hz control on 100 Hz telemetry over an ideal link: every guided setpoint leaves within
    one telemetry period (10 ms) of the newest sample's arrival, and the profile saw every guided
    period with the telemetry work in it."""
    cfg: Config = from_dict(FIFTY_HZ)
    pair = SimPair(cfg)
    pair.loop = GuidanceLoop(cfg, now_s=pair.t0, engage="auto",
                             profile=TickProfile(itertools.count(0, 1000).__next__))
    pair.loop.worker_ready(pair.t0)
    pair.run(12.0)
    guided = [r for r in pair.records if r.action == "guide"]
    assert len(guided) >= 150
    extra = pair.loop.summary_extra()
    lat = extra["telemetry_to_setpoint_ms"]
    not_guided = sum(r.action in ("hold", "climb") for r in pair.records)
    assert lat["count"] == pair.loop.metrics.setpoints - not_guided
    assert 0.0 <= lat["p50"] <= lat["p99"] <= lat["max"] <= 10.0 + 1e-6
    prof = extra["profile"]
    assert prof["guided_periods"] >= len(guided) - 1
    for name in ("decode", "companion", "estimator", "prediction", "law", "encode", "record"):
        assert prof["sections"][name]["p50"] > 0.0, name


def test_every_telemetry_sample_reaches_the_filter_once() -> None:
    """100 Hz LOCAL_POSITION_NED and ATTITUDE at 50 Hz control: each position sample is one full
    filter update, each attitude sample one heading update (a position sample used to be fused
    again with every ATTITUDE)."""
    cfg: Config = from_dict(FIFTY_HZ)
    pair = SimPair(cfg)
    comp = pair.loop.compensator
    assert comp is not None
    calls = {"full": 0, "heading": 0}
    full, heading = comp.observe, comp.observe_heading

    def count_full(z: Any, t: float) -> None:
        calls["full"] += 1
        full(z, t)

    def count_heading(z: Any, t: float) -> None:
        calls["heading"] += 1
        heading(z, t)

    comp.observe, comp.observe_heading = count_full, count_heading  # type: ignore[method-assign,assignment]
    pair.run(6.0)
    stats = pair.loop.companion.stats
    assert stats.local_position >= 500
    assert stats.attitude >= 500
    assert stats.local_position - 2 <= calls["full"] <= stats.local_position + 2  # + the engage's restart
    assert stats.attitude - 2 <= calls["heading"] <= stats.attitude


def test_thread_cpu_is_read_once_per_period_and_kept_for_guided_ones() -> None:
    wall = iter(range(0, 10**9, 1000))
    cpu = iter([0, 500_000, 1_700_000, 1_900_000])  # ns at start and at each period's end
    prof = TickProfile(lambda: next(wall), lambda: next(cpu))
    prof.period()          # not guided: 0.5 ms of CPU dropped
    prof.guided()
    prof.period()          # guided: 1.2 ms
    prof.guided()
    prof.period()          # guided: 0.2 ms
    rep = prof.as_dict()
    assert rep is not None
    assert rep["thread_cpu"]["count"] == 2
    assert rep["thread_cpu"]["max"] == pytest.approx(1.2)
    assert rep["thread_cpu"]["p50"] == pytest.approx(0.2, rel=0.02)
    assert TickProfile(lambda: 0).as_dict()["thread_cpu"] is None  # type: ignore[index]
