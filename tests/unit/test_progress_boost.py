"""The obstacle boost of progress timing (``controller.progress_boost``): while the obstacle
penalty acts at the vehicle (σ ≥ :data:`~mavguide.control.progress.NEAR_SIGMA`), the path ahead is
clear and the patience floor is off, the reference may advance faster than the path's speed (up to
``progress_boost``·v_t), so a vehicle the penalty pushes off the path passes the obstacle instead of
dwelling beside it; elsewhere the rate's box top is s_max, reached from a boosted rate no faster
than the reward speeds the reference up.

The cap is a run-time box (the parameter vector's last entry): the compiled step (fastrti) and rti
keep the rate at or below it at every stage, and with the boost off (1) the problem is the one
without it (the default is 2).
"""

from __future__ import annotations

import numpy as np
import pytest

from mavguide.config import Config, RunConfig, from_dict
from mavguide.control.guidance import Guidance
from mavguide.control.nmpc import Nmpc
from mavguide.control.obstacles import activation
from mavguide.control.progress import NEAR_SIGMA, Hold
from mavguide.control.reference import build_reference
from mavguide_sim import scenarios

CIRCLE = {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0,
          "timing": "progress"}


def _circle(solver: str, boost: float) -> Config:
    return from_dict({"profile": "paper", "reference": CIRCLE,
                      "controller": {"solver": solver, "progress_boost": boost}})


@pytest.mark.parametrize("solver", ["rti", "fastrti", "sqp"])
def test_the_cap_is_a_run_time_box_on_every_stage(solver: str) -> None:
    """Free flight on the circle (nothing holds the vehicle back, so the linear reward puts the
    rate at its box top): with the cap at s_max = 1 every stage's rate is at most 1, with the cap at
    the boost (2) the rate goes above 1; a cap outside [s_max, boost] is clamped into it."""
    if solver == "fastrti":
        from mavguide.control import fastrti

        if fastrti.compiler() is None:
            pytest.skip("no C compiler: fastrti flies as rti")
    cfg = _circle(solver, 2.0)
    ref = build_reference(cfg.reference)
    nmpc = Nmpc(cfg.model, cfg.controller, ref)
    assert nmpc.rate_max == 2.0
    assert nmpc.rate_cap == 1.0
    tops = {}
    for cap in (1.0, 2.0, 0.5, 5.0):
        plan = None
        for k in range(25):
            tau = 0.1 * k
            plan = nmpc.solve(ref.at(tau)[0], tau, horizon=10, previous=plan,
                              rate_prev=plan.rate0 if plan is not None else 1.0, rate_cap=cap)
            assert plan.success, plan.status
            assert np.all(plan.rate <= max(min(cap, 2.0), 1.0) + 1e-6)
        assert plan is not None
        tops[cap] = float(plan.rate[0])
    assert tops[1.0] == pytest.approx(1.0, abs=1e-6)
    assert tops[2.0] > 1.5
    assert tops[0.5] == pytest.approx(tops[1.0], abs=1e-9)  # clamped up to s_max
    assert tops[5.0] == pytest.approx(tops[2.0], abs=1e-9)  # clamped down to the box's top


def test_the_compiled_step_plans_as_rti_with_the_cap() -> None:
    from mavguide.control import fastrti

    if fastrti.compiler() is None:
        pytest.skip("no C compiler: fastrti flies as rti")
    a_cfg, b_cfg = _circle("rti", 2.0), _circle("fastrti", 2.0)
    ref = build_reference(a_cfg.reference)
    a = Nmpc(a_cfg.model, a_cfg.controller, ref)
    b = Nmpc(b_cfg.model, b_cfg.controller, ref)
    rng = np.random.default_rng(3)
    pa = pb = None
    for k in range(30):
        tau = 0.08 * k
        cap = 1.0 + 0.8 * (k % 3) / 2.0  # 1, 1.4, 1.8, ...
        x0 = ref.at(tau)[0] + rng.normal(0.0, 0.1, 8)
        pa = a.solve(x0, tau, horizon=7, previous=pa, rate_prev=1.0, rate_cap=cap)
        pb = b.solve(x0, tau, horizon=7, previous=pb, rate_prev=1.0, rate_cap=cap)
        assert pa.success, pa.status
        assert pb.success, pb.status
        np.testing.assert_allclose(pb.u, pa.u, atol=1e-5)
        np.testing.assert_allclose(pb.rate, pa.rate, atol=1e-5)
        assert np.all(pb.rate <= cap + 1e-6)


def test_the_boost_acts_only_beside_an_obstacle_with_the_path_ahead_clear() -> None:
    sphere = [{"shape": "sphere", "center_m": [5.0, 5.0, 5.0]}]
    cfg = from_dict({"reference": {**CIRCLE, "speed": 0.2}, "controller": {"progress_boost": 2.0},
                     "obstacles": sphere})
    g = Guidance(cfg)
    near, far = Hold(lag_m=0.0, blocked=False, sigma=0.2), Hold(lag_m=0.0, blocked=False, sigma=0.0)
    assert g.rate_cap(near, 1.0) == 2.0
    assert g.rate_cap(Hold(lag_m=0.0, blocked=True, sigma=0.2), 1.0) == 1.0  # it waits there
    assert g.rate_cap(near, 1.0, rate_min=1.0) == 1.0  # the patience floor moves it at v_t
    assert g.rate_cap(far, 1.0) == 1.0
    # from a boosted rate the cap comes down by q_v/(2 q_Δ) m/s per tick, here 0.02 / 0.2 = 0.1
    c = cfg.controller
    slew = c.progress_weight / (2.0 * c.progress_rate_weight * 0.2)
    assert g.rate_cap(far, 2.0) == pytest.approx(2.0 - slew)
    assert g.rate_cap(far, 1.05) == 1.0
    off = Guidance(from_dict({"reference": {**CIRCLE, "speed": 0.2}, "controller": {"progress_boost": 1.0},
                              "obstacles": sphere}))
    assert off.rate_cap(near, 1.0) == 1.0
    # a late or failed solve flies h(x) at the last rate flown: a boosted one stays boosted
    x = g.reference.at(3.0)[0]
    assert g.fallback(x, 3.0, rate=1.8).rate == pytest.approx(1.8)
    assert g.fallback(x, 3.0, rate=5.0).rate == pytest.approx(2.0)
    assert off.fallback(x, 3.0, rate=1.8).rate == pytest.approx(1.0)
    free = Guidance(from_dict({"reference": {**CIRCLE, "speed": 0.2}}))  # no obstacle: nothing to boost
    assert free.fallback(x, 3.0, rate=1.8).rate == pytest.approx(1.0)
    # with max_speed at the boost or above there is nothing to boost: the cap is s_max
    fast = Guidance(from_dict({"reference": {**CIRCLE, "speed": 0.2, "max_speed": 0.4}, "obstacles": sphere}))
    assert fast.rate_cap(near, 1.0) == 2.0
    assert fast.rate_cap(far, 2.0) == 2.0


def _line(timing: str, boost: float) -> Config:
    """A line at 0.2 m/s, a sphere (r_s 0.3 m, the default λ = 2000, k = 5) whose r_s ends 0.05 m
    beside it: the penalty pushes the vehicle off the path by up to about 0.5 m."""
    return from_dict({
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.2,
                      "duration_s": 15.0, "timing": timing},
        "controller": {"solver": "fastrti", "progress_boost": boost},
        "horizon": {"adaptive": False},
        "obstacles": [{"shape": "sphere", "center_m": list(OBSTACLE), "safe_radius_m": 0.3}],
        "truth": {"gain_factor": 1.0, "initial_state": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    })


OBSTACLE = (1.5, 0.35, 1.0)


def test_beside_an_obstacle_the_boost_passes_it_closer_to_the_path_than_the_clock() -> None:
    """The one loop on the virtual clock.  Progress at the path's speed spends longer beside the
    obstacle than the clock's vehicle (which falls behind and then rushes): its contouring RMSE
    (time-averaged, the issue's metric) is above the clock's.  With the boost it passes faster and
    is below the clock's, outside the r_s; the rate is above s_max only where the penalty acts
    at the vehicle or while it comes down after it."""
    rmse = {}
    for timing, boost in (("clock", 1.0), ("progress", 1.0), ("progress", 2.0)):
        cfg = _line(timing, boost)
        tr = scenarios.run_config(cfg, RunConfig(label=timing))
        p = tr.state[:, 0:3]
        dist = np.hypot(p[:, 1], p[:, 2] - 1.0)
        done = np.flatnonzero(p[:, 0] >= 3.0 - 0.05)
        assert done.size, "the path's end was not reached"
        rmse[(timing, boost)] = float(np.sqrt(np.mean(dist[: done[0] + 1] ** 2)))
        clearance = np.linalg.norm(p - np.asarray(OBSTACLE), axis=1) - 0.3
        assert clearance.min() > 0.3
        if timing == "progress":
            sigma = np.array([float(activation(q, cfg.obstacles)) for q in p])
            fast = tr.rate > 1.0 + 1e-6
            assert np.any(fast) == (boost > 1.0)
            # above s_max away from the penalty only on the way down (never rising there)
            away = fast[1:] & (sigma[1:] < 0.5 * NEAR_SIGMA)
            assert np.all(tr.rate[1:][away] <= tr.rate[:-1][away] + 1e-6)
            assert np.max(tr.rate) <= boost + 1e-6
    assert rmse[("progress", 1.0)] > rmse[("clock", 1.0)]
    assert rmse[("progress", 2.0)] < rmse[("clock", 1.0)]


def test_check_reports_the_boost_and_bounds_the_reference_at_the_box_top(tmp_path: object) -> None:
    """`mavguide check`: with an obstacle the reference's derivative bounds are those at the boosted
    rate (η̇_r scales with the rate), without one at s_max (the boost never acts there)."""
    import re
    from pathlib import Path

    from mavguide.app.check import check_report

    base = '[reference]\ntiming = "progress"\nspeed = 0.2\nduration_s = 10.0\n'
    free, near = Path(str(tmp_path)) / "free.toml", Path(str(tmp_path)) / "near.toml"
    free.write_text(base)
    near.write_text(base + '[[obstacles]]\nshape = "sphere"\ncenter_m = [5.0, 5.0, 5.0]\n')
    texts = {k: check_report(p) for k, p in (("free", free), ("near", near))}
    assert "up to 2 × v_t while the obstacle penalty acts" in texts["near"]
    eta = {k: float(re.search(r"η̄₁ = ([0-9.e+-]+)", t).group(1)) for k, t in texts.items()}  # type: ignore[union-attr]
    assert eta["near"] == pytest.approx(2.0 * eta["free"], rel=1e-3)
