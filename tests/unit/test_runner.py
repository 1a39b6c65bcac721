"""The one closed loop (mavguide_sim.runner) and the one summary (mavguide.control.metrics)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mavguide import config
from mavguide.app.recorder import TickRecord
from mavguide.app.recorder import summarize as summarize_flight
from mavguide.config import RunConfig
from mavguide.control.guidance import Guidance
from mavguide.control.metrics import SUMMARY_KEYS
from mavguide_sim import runner

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TIMING = {"solve_ms_p50", "solve_ms_p99"}


def _no_timing(s: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in s.items() if k not in TIMING}


def test_cached_guidance_flies_exactly_like_a_fresh_one() -> None:
    """A guidance law reused from the cache (a sweep worker's built solvers) gives the same run as a
    freshly built one, also after it flew another vehicle in between."""
    cfg = config.load(CONFIGS / "sinusoid-wind.toml")
    run = RunConfig(label="n7", horizon=7)
    cache: dict[Any, Guidance] = {}
    first = runner.summarize(runner.run_config(cfg, run, 4.0, cache=cache))
    other = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, gain_factor=0.7))
    moved = runner.summarize(runner.run_config(other, run, 4.0, cache=cache))
    assert len(cache) == 1  # the true vehicle is not part of the controller
    again = runner.summarize(runner.run_config(cfg, run, 4.0, cache=cache))
    fresh = runner.summarize(runner.run_config(cfg, run, 4.0))
    assert _no_timing(again) == _no_timing(first) == _no_timing(fresh)
    assert moved["rmse_pos_m"] != first["rmse_pos_m"]
    # without a clock nothing is timed: no solve times, N stays as configured
    assert first["solve_ms_p50"] is None
    assert first["horizon_min"] == first["horizon_max"] == 7


def test_flight_summary_and_run_summary_are_one_definition() -> None:
    """The daemon's flight summary over ticks built from an in-process trace equals the trace's summary."""
    cfg = config.load(CONFIGS / "obstacle.toml")
    tr = runner.run_config(cfg, RunConfig(label="x"), 6.0, clock=iter(np.arange(0.0, 1e3, 1e-3)).__next__)
    recs = [
        TickRecord(t_wall_s=float(t), t_ref_s=float(t), phase="guide", action="guide", x=tr.state[i],
                   x_ref=tr.ref[i], u=tr.command[i], horizon=int(tr.horizon[i]),
                   solve_wait_ms=float(tr.solve_ms[i]),
                   status=tr.status[i], fallback=bool(tr.fallback[i]), slack=float(tr.slack[i]),
                   clearance_m=None if math.isnan(tr.clearance_m[i]) else float(tr.clearance_m[i]))
        for i, t in enumerate(tr.t_s)
    ]
    a, b = runner.summarize(tr), summarize_flight(recs, "x")
    for k in (*SUMMARY_KEYS, "max_pos_err_second_half_m", "u_total_variation", "entered_safety_region"):
        assert a[k] == pytest.approx(b[k], rel=1e-12), k
    assert a["min_obstacle_clearance_m"] is not None
    assert a["solve_ms_p50"] == pytest.approx(1.0)  # the injected clock advances 1 ms per call pair
