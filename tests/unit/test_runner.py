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


def _linked_vehicle() -> Any:
    from mavguide_sim.vehicle import TruthVehicle

    p = config.Config().model
    return TruthVehicle(p, (0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0), substeps=1)


def test_linked_plant_hands_over_every_sample_once_rtt_half_late_with_its_timestamp() -> None:
    """Telemetry at 50 Hz over a 60 ms round trip, sampled every 20 ms: each sample reaches the
    controller at the first sample instant ≥ taken + 30 ms, exactly once, carrying its vehicle
    timestamp and (without noise) the true state of that instant; ``measure`` repeats until ``step``."""
    from mavguide.config import NoiseSpec
    from mavguide_sim.linked import LinkedPlant, LinkSpec

    dt = 0.02
    plant = LinkedPlant(_linked_vehicle(), LinkSpec(rtt_s=0.06, telemetry_hz=50.0), NoiseSpec(), dt_s=dt)
    truth: dict[int, np.ndarray] = {-1: plant.state}
    seen: list[float] = []
    for k in range(40):
        t = k * dt
        rows = plant.measure()
        np.testing.assert_array_equal(plant.measure(), rows)  # the same until the next step
        truth[k] = plant.state
        for row in rows:
            assert row[0] <= t - 0.03 + 1e-9            # at least rtt/2 old
            assert row[0] > t - dt - 0.03 - 1e-9        # and handed over at the first chance
            np.testing.assert_array_equal(row[1:], truth[max(round(row[0] / dt), -1)])
            seen.append(float(row[0]))
        plant.step((0.3, -0.2, 0.1, 0.2), dt)
    assert np.allclose(np.diff(seen), dt)       # none lost, none twice, in order
    assert seen[0] == pytest.approx(-dt)        # the one taken before t = 0 was in flight


def test_linked_plant_command_acts_after_solve_uplink_and_actuation_delay() -> None:
    """A command sent at t = 0 leaves at solve_s = 5 ms, crosses rtt/2 = 30 ms and the vehicle's
    15 ms actuation delay: the vehicle at rest does not move before t = 50 ms and moves after."""
    from mavguide.config import NoiseSpec
    from mavguide_sim.linked import LinkedPlant, LinkSpec

    dt = 0.01
    link = LinkSpec(rtt_s=0.06, solve_s=0.005, actuation_delay_s=0.015)
    plant = LinkedPlant(_linked_vehicle(), link, NoiseSpec(), dt_s=dt)
    x0 = plant.state
    plant.step((1.0, 0.0, 0.0, 0.0), dt)
    for _ in range(4):                          # t = 0.01 … 0.05
        np.testing.assert_array_equal(plant.state, x0)
        plant.step((1.0, 0.0, 0.0, 0.0), dt)
    np.testing.assert_array_equal(plant.state, x0)  # t = 0.05: it acts from here on
    plant.step((1.0, 0.0, 0.0, 0.0), dt)
    assert plant.state[4] > 0.0
    assert plant.state[0] > 0.0


def test_linked_plant_jitter_delays_each_datagram_in_order_with_the_same_noise() -> None:
    """With 5 ms of jitter each sample arrives between rtt/2 and rtt/2 + 5 ms after it was taken,
    never before the one taken earlier, carrying the same noisy values as without jitter; a
    command acts between solve + rtt/2 and that + 5 ms after it left."""
    from mavguide.config import NoiseSpec
    from mavguide_sim.linked import LinkedPlant, LinkSpec

    dt = 0.001  # sample instants every 1 ms: the arrival is known to the millisecond
    noise = NoiseSpec(pos_m=0.01, vel_m_s=0.02)
    plain = LinkedPlant(_linked_vehicle(), LinkSpec(rtt_s=0.06), noise, dt_s=dt, seed=3)
    jit = LinkedPlant(_linked_vehicle(), LinkSpec(rtt_s=0.06, jitter_s=0.005), noise, dt_s=dt, seed=3)
    got: dict[float, tuple[float, np.ndarray]] = {}
    ref: dict[float, np.ndarray] = {}
    order: list[float] = []
    for k in range(400):
        for row in jit.measure():
            got[round(float(row[0]), 6)] = (k * dt, row[1:])
            order.append(float(row[0]))
        for row in plain.measure():
            ref[round(float(row[0]), 6)] = row[1:]
        jit.step((0.0, 0.0, 0.0, 0.0), dt)
        plain.step((0.0, 0.0, 0.0, 0.0), dt)
    late = np.array([arr - taken for taken, (arr, _) in got.items()])
    assert np.all(late >= 0.03 - 1e-9)
    assert np.all(late <= 0.035 + dt + 1e-9)
    assert np.ptp(late) > 0.003                    # it does jitter
    assert order == sorted(order)                  # in order
    for taken, (_, z) in got.items():
        if taken in ref:
            np.testing.assert_array_equal(z, ref[taken])
    acts = []
    for seed in range(20):
        p = LinkedPlant(_linked_vehicle(), LinkSpec(rtt_s=0.06, solve_s=0.005, jitter_s=0.005), NoiseSpec(),
                        dt_s=dt, seed=seed)
        x0 = p.state
        p.step((1.0, 0.0, 0.0, 0.0), dt)
        k = 1
        while np.array_equal(p.state, x0):
            p.step((1.0, 0.0, 0.0, 0.0), dt)
            k += 1
        acts.append(k * dt)
    assert min(acts) >= 0.035
    assert max(acts) <= 0.040 + 2 * dt
    assert max(acts) - min(acts) > 0.002


def test_linked_run_reports_the_estimator_error_floor() -> None:
    """``rmse_estimate_pos_m``: the front end's position estimate against the truth.  With 2 cm of
    position noise the filter's estimate is well inside the raw samples' error; without the filter
    it is the latest raw sample, whose error is the noise plus the age of the sample (rtt/2 at the
    vehicle's speed), so above σ·√3; the tracking error is bounded below by neither."""
    base = config.from_dict({
        "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0], "speed": 0.5,
                      "duration_s": 10.0},
        "truth": {"initial_state": [0.0, 0.0, 1.5, 1.5708, 0.0, 0.0, 0.0, 0.0],
                  "noise": {"pos_m": 0.02, "vel_m_s": 0.04},
                  "link": {"enabled": True, "rtt_s": 0.06, "jitter_s": 0.005}},
    })
    run = RunConfig(label="lbsc", controller="lbsc")
    filt = runner.summarize(runner.run_config(base, run))
    raw_cfg = dataclasses.replace(base, compensation=dataclasses.replace(base.compensation, filter=False))
    raw = runner.summarize(runner.run_config(raw_cfg, run))
    sigma3 = 0.02 * math.sqrt(3.0)
    assert raw["rmse_estimate_pos_m"] > sigma3
    assert filt["rmse_estimate_pos_m"] < 0.5 * sigma3
    circle = config.load(CONFIGS / "circle.toml")
    direct = runner.summarize(runner.run_config(circle, RunConfig(label="x"), 2.0))
    assert direct["rmse_estimate_pos_m"] is None  # no front end, no estimate


def test_fly_linked_is_the_runners_loop() -> None:
    """`mavguide evaluate`'s linked flight is the runner's `fly` of `linked_loop`, the same numbers."""
    from mavguide.app.evaluate import LinkSpec, fly_linked
    from mavguide.control.metrics import summarize as summarize_arrays

    cfg = config.load(CONFIGS / "circle.toml")
    link = LinkSpec(rtt_s=0.1, telemetry_hz=30.0, actuation_delay_s=0.02)
    loop, plant, g = runner.linked_loop(cfg, link, controller="nmpc", seed=4)
    dt = cfg.controller.dt_s
    tr = runner.fly(loop, plant, dt_s=dt, samples=round(3.0 / dt) + 1, reference=g.reference,
                    obstacles=cfg.obstacles, label="nmpc")
    ours = summarize_arrays(tr.t_s, tr.state, tr.ref, tr.command, fallback=tr.fallback, slack=tr.slack,
                            clearance_m=tr.clearance_m, solve_ms=tr.solve_ms, horizon=tr.horizon,
                            label="nmpc")
    assert fly_linked(cfg, link=link, seed=4, duration_s=3.0) == ours
    assert np.all(tr.horizon == cfg.controller.horizon)


@pytest.mark.parametrize("disturbances", [True, False])
def test_direct_plant_applies_truth_actuation_delay(disturbances: bool) -> None:
    """`truth.actuation_delay_s` acts on the direct in-process plant too (it was ignored there):
    from rest, a 1 m/s forward command given at t = 0 and held for δ = 0.1 s moves the vehicle
    only after 30 ms, the first-order response u(δ) = K·(1 − exp(−(δ − d)/τ))."""
    base = config.load(CONFIGS / "default.toml")
    cfg = dataclasses.replace(base, truth=dataclasses.replace(base.truth, actuation_delay_s=0.03, gusts=(),
                                                             noise=config.NoiseSpec()))
    plant = runner.make_plant(cfg, disturbances=disturbances)
    k, tau = plant.params.gain[0], plant.params.tau_s[0]
    plant.step((1.0, 0.0, 0.0, 0.0), 0.1)
    assert plant.state[4] == pytest.approx(k * (1.0 - math.exp(-0.07 / tau)), rel=1e-5)
    undelayed = runner.make_plant(base, disturbances=False)
    undelayed.step((1.0, 0.0, 0.0, 0.0), 0.1)
    assert undelayed.state[4] == pytest.approx(k * (1.0 - math.exp(-0.1 / tau)), rel=1e-5)
