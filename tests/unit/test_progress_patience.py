"""The patience of progress timing (:class:`mavguide.control.progress.Patience`): where the path
ahead is clear of every r_s and the obstacle penalty holds the reference back, the reference moves
on at the path's speed after ``controller.progress_patience_s``; where the path ahead enters an r_s
it waits (:meth:`Guidance.path_blocked`).  And the guarantees with the floor on: the certificate
and h(x) are defined against the reference at the current τ advancing at the plan's first rate,
whatever the floor made that rate, and V decreases tick after tick when nothing holds the vehicle
back (the paper's NMPC on its circle, the nominal plant, as tests/unit/test_progress.py).

The passage itself (the randomised evaluation's d0040) is tests/unit/test_progress_passage.py, the
blocker tests/unit/test_progress_blocker.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavguide.config import Config, from_dict
from mavguide.control import backstepping as bs
from mavguide.control.guidance import Guidance
from mavguide.control.model import step_np
from mavguide.control.progress import HOLD_RATE, NEAR_SIGMA, Hold, Patience
from mavguide_sim.vehicle import TruthVehicle

CIRCLE = {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0,
          "timing": "progress"}


def _circle(**extra: object) -> Config:
    return from_dict({"profile": "paper", "reference": CIRCLE, "controller": {"solver": "fastrti"}, **extra})


def _line(obstacle_x: float) -> Config:
    return from_dict({
        "controller": {"solver": "fastrti"},
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.3,
                      "duration_s": 12.0, "timing": "progress"},
        "obstacles": [{"shape": "sphere", "center_m": [obstacle_x, 0.0, 1.0], "safe_radius_m": 0.3}],
    })


def test_patience_moves_on_only_when_the_penalty_holds_it_beside_a_clear_path() -> None:
    p = Patience(1.0, rate_max=1.0, deadband_m=0.1)
    near = Hold(lag_m=-0.02, blocked=False, sigma=2 * NEAR_SIGMA)
    # held for less than the patience: no floor; a fast tick or a tick without the penalty resets
    for e in (0.0, 0.5, 0.9):
        p.update(e, 0.0, near)
    assert p.floor == 0.0
    p.update(0.95, HOLD_RATE, near)
    p.update(1.5, 0.0, dataclasses.replace(near, sigma=0.5 * NEAR_SIGMA))
    p.update(1.6, 0.0, near)
    p.update(2.5, 0.0, near)
    assert p.floor == 0.0
    p.update(2.6, 0.0, near)
    assert p.floor == 1.0  # 1 s held (1.6 .. 2.6): the reference moves on at v_t
    assert p.moves == 1
    # a tick that tells nothing (h(x) flew) keeps the state
    p.update(2.7, 0.0, None)
    assert p.floor == 1.0
    # on for at least the patience, then until the vehicle is back within the deadband
    p.update(3.0, 1.0, dataclasses.replace(near, lag_m=0.0))
    assert p.floor == 1.0
    p.update(3.7, 1.0, dataclasses.replace(near, lag_m=-0.3))
    assert p.floor == 1.0
    p.update(4.0, 1.0, dataclasses.replace(near, lag_m=-0.09))
    assert p.floor == 0.0
    # where the path ahead enters an r_s it never moves on, and a blocked tick switches it off
    for e in np.arange(5.0, 20.0, 0.1):
        p.update(float(e), 0.0, dataclasses.replace(near, blocked=True))
    assert p.floor == 0.0
    for e in np.arange(20.0, 21.05, 0.1):
        p.update(float(e), 0.0, near)
    assert p.floor == 1.0
    p.update(21.1, 1.0, dataclasses.replace(near, blocked=True, lag_m=-0.5))
    assert p.floor == 0.0
    # the floor never asks more than s_max
    assert Patience(0.0, rate_max=0.5, deadband_m=0.1).level == 0.5


def test_the_path_is_blocked_where_it_enters_an_r_s_within_the_lookahead() -> None:
    g = Guidance(_line(2.0))  # r_s 0.3 m: the line enters it at x = 1.7 m
    ob = g.cfg.obstacles
    look = g.cfg.controller.hold_lookahead_m
    assert look == 1.0
    v_t = 0.3
    # the reference at x: blocked once x + lookahead reaches 1.7 m, until past the sphere
    assert not g.path_blocked(0.6 / v_t, ob)
    assert g.path_blocked(0.8 / v_t, ob)
    assert g.path_blocked(2.0 / v_t, ob)
    assert not g.path_blocked(2.4 / v_t, ob)
    assert not g.path_blocked(0.0, ())
    # the obstacle moved off the line (its current position is what counts)
    moved = (dataclasses.replace(ob[0], center_m=(2.0, 0.35, 1.0)),)
    assert not g.path_blocked(1.5 / v_t, moved)
    # the path's end ends the look ahead: a sphere beyond it blocks nothing
    beyond = Guidance(_line(4.0))  # the line ends at x = 0.3·12 = 3.6 m, this r_s begins at 3.7 m
    assert not beyond.path_blocked(3.0 / v_t, beyond.cfg.obstacles)
    before = Guidance(_line(3.8))  # r_s from 3.5 m
    assert before.path_blocked(3.0 / v_t, before.cfg.obstacles)


def test_the_blocked_path_bound_agrees_with_sampling_every_point() -> None:
    """path_blocked skips the sampling when S(θ) is farther than the look ahead from every r_s
    (a sphere's or a cylinder's clearance changes by at most the distance moved): on a sinusoid
    past a sphere and a cylinder, at τ all along it and under another timing law, the answer is
    the one of checking every sampled point within the look ahead."""
    cfg = from_dict({
        "controller": {"solver": "fastrti"},
        "reference": {"path": "sinusoid", "start_m": [0.0, 0.0, 1.0], "amplitude_m": 0.5, "wavenumber": 1.0,
                      "speed": 0.25, "duration_s": 24.0, "timing": "progress"},
        "obstacles": [{"shape": "sphere", "center_m": [2.0, 0.6, 1.1], "safe_radius_m": 0.3},
                      {"shape": "cylinder", "center_m": [4.7, -0.7, 0.0], "safe_radius_m": 0.25}],
    })
    g = Guidance(cfg)
    obs = cfg.obstacles
    look, end = cfg.controller.hold_lookahead_m, cfg.reference.duration_s

    def every_point(t_s: float, timing: tuple[float, float]) -> bool:
        xr, _ = g.reference.at(min(t_s, end), timing=timing)
        span = min(2.0 * look / max(math.hypot(xr[4], xr[6]), 1e-3), max(end - t_s, 0.0))
        if span <= 0.0:
            return False
        pts, _ = g.reference.sample(t_s + np.linspace(0.0, span, 41), timing=timing)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, 0:3], axis=0), axis=1))])
        return any(min(float(np.linalg.norm((q - np.array(o.center_m))[0:3 if o.shape == "sphere" else 2]))
                       - o.safe_radius_m for o in obs) <= 0.0 for q in pts[arc <= look, 0:3])

    answers = []
    for timing in ((0.25, 0.0), (0.2, 0.3)):
        for t in np.arange(0.0, end, 0.25):
            answers.append(g.path_blocked(float(t), obs, timing=timing))
            assert answers[-1] == every_point(float(t), timing), (timing, t)
    assert any(answers)  # both answers occur
    assert not all(answers)


def test_with_the_floor_on_the_vehicle_follows_as_it_would_a_clock() -> None:
    """With the patience floor on, the reference moves on at v_t and the lag barrier q_l is off: a
    vehicle 0.2-0.3 m behind (past the 0.1 m deadband) on a clear line gets the clock's first
    command at the same lag, not the barrier's saturated pull (it dragged d0040 into an r_s)."""
    cfg = _line(10.0)  # the sphere beyond the path's end: nothing holds the vehicle
    progress = Guidance(cfg)
    clock = Guidance(dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, timing="clock")))
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for lag in (0.2, 0.3):
        tau = lag / 0.3
        floored = progress.step(x, tau, rate_prev=1.0, rate_min=1.0)
        free = progress.step(x, tau, rate_prev=1.0)
        u_clock = clock.step(x, tau).command
        assert floored.rate == pytest.approx(1.0, abs=1e-3)
        assert u_clock[0] < 0.9  # not at the limit
        np.testing.assert_allclose(floored.command, u_clock, atol=1e-3)
        assert free.command[0] > u_clock[0] + 0.1  # without the floor the barrier pulls harder


def test_a_blocked_path_ignores_the_floor() -> None:
    g = Guidance(_line(1.6))
    x = np.array([0.6, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    tau = 0.65 / 0.3
    free = g.step(x, tau, rate_prev=0.0)
    floored = g.step(x, tau, rate_prev=0.0, rate_min=1.0)
    assert free.hold is not None
    assert free.hold.blocked
    assert floored.plan is not None
    assert free.plan is not None
    np.testing.assert_array_equal(floored.plan.rate, free.plan.rate)
    np.testing.assert_array_equal(floored.command, free.command)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_the_floor_the_certificate_is_against_the_reference_at_tau_at_the_first_rate(seed: int) -> None:
    """The floor moves the plan's rates, not the definitions: x_r0, x_r1 are S at τ and τ + δŝ₀
    advancing at ŝ₀, and the flown command meets the certificate's bound built from sat h(x)
    against that reference; the floor holds the rate at the path's speed."""
    cfg = _circle()
    g = Guidance(cfg)
    assert g.nmpc is not None
    ref, c, dt = g.reference, cfg.controller, cfg.controller.dt_s
    rng = np.random.default_rng(seed)
    for _ in range(8):
        tau = float(rng.uniform(0.0, 30.0))
        x = ref.at(tau)[0] + np.concatenate([rng.normal(0, 0.15, 3), rng.normal(0, 0.2, 1),
                                             rng.normal(0, 0.1, 4)])
        free = g.step(x, tau, rate_prev=0.0)
        res = g.step(x, tau, rate_prev=0.0, rate_min=1.0)
        plan = res.plan
        assert plan is not None
        assert plan.success, res.diag.status
        assert free.plan is not None
        assert plan.rate0 >= 0.95  # the rate flown: at most a few % below the floor (one cold RTI step)
        assert np.all(plan.rate <= 1.0 + 1e-9)
        assert free.plan.rate0 < 0.5  # without it the reference starts at rest
        s0 = plan.rate0
        xr0, acc0 = ref.at_rate(tau, s0)
        xr1, acc1 = ref.at_rate(tau + dt * s0, s0)
        np.testing.assert_allclose(plan.xr0, xr0, atol=1e-9)
        np.testing.assert_allclose(plan.xr1, xr1, atol=1e-9)

        def step(xx: np.ndarray, u: np.ndarray) -> np.ndarray:
            return step_np(xx, u, cfg.model, dt, c.integrator)

        bound, _, _ = bs.certificate_bound(x, xr0, acc0, xr1, acc1, cfg.model, c.alpha1, c.alpha2, step,
                                           c.u_max, c.certificate_beta, c.certificate_kappa, 0.0,
                                           c.certificate_v_min)
        assert bs.lyapunov(step(x, res.command), xr1, acc1, c.alpha1, c.alpha2) <= bound + 1e-9 * (1 + bound)
        assert res.diag.certificate_holds
        # the fallback flies sat h(x) against the same reference at the rate it is given
        fb = g.fallback(x, tau, rate=s0)
        h = bs.saturate(bs.h(x, xr0, acc0, cfg.model, c.alpha1, c.alpha2), c.u_max)
        np.testing.assert_allclose(fb.command, h)


def test_with_the_floor_on_v_decreases_every_tick_when_nothing_holds_the_vehicle_back() -> None:
    """The floor at the path's speed from the first tick (s_max = 1: the rate then sits at its
    bound), the nominal plant, a start 0.3 m off the circle: consecutive ticks measure V against
    one reference, advancing at 1, and V decreases at every tick."""
    cfg = _circle()
    g = Guidance(cfg)
    veh = TruthVehicle(cfg.model, (0.8, 0.0, 1.0, 1.4, 0.0, 0.0, 0.0, 0.0), substeps=1)
    dt = cfg.controller.dt_s
    tau, plan, rate = 0.0, None, 0.0
    vs, rates = [], []
    for _ in range(120):
        x = veh.measure()
        res = g.step(x, tau, plan, rate_prev=rate, rate_min=1.0)
        assert not res.diag.fallback, res.diag.status
        plan, rate = res.plan, res.rate
        vs.append(res.diag.lyapunov)
        rates.append(rate)
        veh.step(res.command, dt)
        tau += dt * rate
    rates_a, v = np.asarray(rates), np.asarray(vs)
    assert np.all(rates_a >= 0.95)
    at_max = np.flatnonzero(rates_a >= 1.0 - 1e-6)
    assert at_max.size > 100
    k0 = at_max[0]
    assert np.all(rates_a[k0:] >= 1.0 - 1e-6)
    dv = np.diff(v[k0:])[v[k0:-1] > 1e-4]
    assert dv.size > 10
    assert np.all(dv <= 1e-9)
    assert math.isfinite(v[-1])
