"""Progress along the path as a decision (``reference.timing = "progress"``, issue 20).

The reference time τ (θ = v_t·τ) is a state of the NMPC with dτ/dt = ŝ ∈ [0, s_max] an input;
the guarantees are stated against the reference at the current τ advancing at the step's rate.
These tests check the pieces against their definitions (the rate-scaled augmentation is the
augmentation of the time-scaled path; the contouring/lag split; the plan's τ dynamics and box;
the certificate and h(x) against the reference at τ) and the closed loop: V still decreases when
nothing holds the vehicle back, the reference starts at rest and waits while the vehicle cannot
follow, the run ends at the path's end.
"""

from __future__ import annotations

import dataclasses
import doctest
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.config import Config, ConfigError, RunConfig, from_dict
from mavguide.control import backstepping as bs
from mavguide.control import progress as progress_mod
from mavguide.control.guidance import Guidance
from mavguide.control.model import step_np
from mavguide.control.nmpc import Nmpc
from mavguide.control.progress import ProgressClock
from mavguide.control.reference import Reference, at_rate, build_reference, contour_lag, tangent
from mavguide_sim import scenarios

SETTINGS = settings(max_examples=25, deadline=None)
CIRCLE = {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0}


def _cfg(reference: dict[str, object] | None = None, **controller: object) -> Config:
    ref = {**CIRCLE, "timing": "progress", **(reference or {})}
    # the paper's NMPC (no rate weights, no compensation) on its circle, as these tests were written
    return from_dict({"profile": "paper", "reference": ref, "controller": {"solver": "rti", **controller}})


CFG = _cfg()
REF: Reference = build_reference(CFG.reference)
NMPC = Nmpc(CFG.model, CFG.controller, REF)
FAST = _cfg({"max_speed": 2.0 * math.pi / 20.0})  # s_max = 2
NMPC2 = Nmpc(FAST.model, FAST.controller, build_reference(FAST.reference))


# ----------------------------------------------------------------------------- the progress clock


def test_progress_clock_examples() -> None:
    res = doctest.testmod(progress_mod)
    assert res.attempted >= 5
    assert res.failed == 0


def test_progress_clock_is_piecewise_linear_remembers_past_rates_and_stops_at_the_end() -> None:
    c = ProgressClock("progress", end_s=3.0)
    assert c.rate == 0.0
    assert c.tau(5.0) == 0.0
    c.set_rate(1.0, 1.0)
    c.set_rate(2.0, 0.5)
    c.set_rate(3.0, 0.0)  # waiting
    assert c.tau(1.5) == pytest.approx(0.5)   # a past instant: the rate in force then
    assert c.tau(2.5) == pytest.approx(1.25)
    assert c.tau(9.0) == pytest.approx(1.5)   # waits
    c.set_rate(2.5, 2.0)  # a tick time before the last change: the later change is dropped
    assert c.tau(3.0) == pytest.approx(2.25)
    c.set_rate(3.0, float("nan"))
    assert c.rate == 0.0
    c.set_rate(4.0, 5.0)
    assert c.tau(100.0) == 3.0
    assert c.done(100.0)
    assert not c.done(3.5)
    clock = ProgressClock("clock", end_s=3.0)
    clock.set_rate(1.0, 0.0)  # ignored: τ = e
    assert clock.tau(7.0) == 7.0
    assert clock.rate == 1.0
    assert math.isnan(clock.tau(math.nan))


# ----------------------------------------------------------------------------- the reference at a rate


@pytest.mark.parametrize("rate", [0.3, 1.0, 1.7])
@pytest.mark.parametrize("tau", [0.0, 3.3, 17.0])
def test_reference_at_a_rate_is_the_augmentation_of_the_time_scaled_path(rate: float, tau: float) -> None:
    """x_r, η̈_r at τ advancing at dτ/dt = s are (4) of S(v_t(τ + s·t)) at t = 0, i.e. the clock
    reference of the same path at speed v_t·s, at time τ/s."""
    scaled = build_reference(dataclasses.replace(CFG.reference, speed=CFG.reference.speed * rate))
    xr, acc = REF.at_rate(tau, rate)
    xs, accs = scaled.at(tau / rate)
    np.testing.assert_allclose(xr, xs, atol=1e-9)
    np.testing.assert_allclose(acc, accs, atol=1e-9)


def test_reference_at_rest_keeps_the_tangent_heading_and_has_no_motion() -> None:
    xr1, _ = REF.at(5.0)
    xr0, acc0 = REF.at_rate(5.0, 0.0)
    np.testing.assert_allclose(xr0[0:4], xr1[0:4])
    assert np.all(xr0[4:8] == 0.0)
    assert np.all(acc0 == 0.0)
    x, a = at_rate(xr1, np.ones(4), 2.0)
    np.testing.assert_allclose(x[4:8], 2.0 * xr1[4:8])
    np.testing.assert_allclose(a, 4.0 * np.ones(4))


@SETTINGS
@given(st.floats(0.0, 40.0), st.tuples(*[st.floats(-2.0, 2.0)] * 3))
def test_contouring_and_lag_split_the_position_error(tau: float, d: tuple[float, float, float]) -> None:
    xr, _ = REF.at(tau)
    p = xr[0:3] + np.asarray(d)
    ec, el = contour_lag(p, xr)
    t = tangent(xr)
    assert np.linalg.norm(t) == pytest.approx(1.0)
    assert float(ec @ t) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(ec + el * t, p - xr[0:3], atol=1e-12)
    # the tangent is the direction of the path's velocity
    ahead = REF.position(tau + 1e-4) - REF.position(tau)
    np.testing.assert_allclose(t, ahead / np.linalg.norm(ahead), atol=1e-3)


# ----------------------------------------------------------------------------- one solve


states = st.tuples(st.floats(0.0, 40.0), st.tuples(*[st.floats(-1.0, 1.0)] * 3), st.floats(-2.0, 2.0),
                   st.tuples(*[st.floats(-0.5, 0.5)] * 4), st.floats(0.0, 2.0))


def _start(tau: float, dp: tuple[float, ...], dpsi: float, dv: tuple[float, ...]) -> np.ndarray:
    xr, _ = REF.at(tau)
    return xr + np.array([*dp, dpsi, *dv])


@SETTINGS
@given(states)
def test_progress_plan_carries_tau_keeps_the_rate_in_its_box_and_is_certified(s: tuple) -> None:  # type: ignore[type-arg]
    tau, dp, dpsi, dv, rate_prev = s
    for nm, rate_cap in ((NMPC, 1.0), (NMPC2, 2.0)):
        x0 = _start(tau, dp, dpsi, dv)
        plan = nm.solve(x0, tau, horizon=7, rate_prev=min(rate_prev, rate_cap))
        assert plan.success, plan.status
        assert plan.progress_s.shape == (8,)
        assert plan.rate.shape == (7,)
        assert plan.progress_s[0] == tau  # τ̂₀ pinned like x̂₀
        # stage 0 meets its dynamics, the τ row included (linear in ŝ₀)
        assert plan.progress_s[1] == pytest.approx(tau + C_DT * plan.rate[0], abs=1e-9)
        assert np.all(plan.rate >= 0.0)
        assert np.all(plan.rate <= rate_cap + 1e-9)
        assert np.all(np.abs(plan.u) <= 1.0 + 1e-9)
        # the certificate against the reference at τ advancing at the plan's first rate
        s0 = plan.rate0
        xr0, acc0 = REF.at_rate(tau, s0)
        xr1, acc1 = REF.at_rate(tau + C_DT * s0, s0)
        np.testing.assert_allclose(plan.xr0, xr0, atol=1e-9)
        np.testing.assert_allclose(plan.xr1, xr1, atol=1e-9)
        c = nm.ctrl

        def step(x: np.ndarray, u: np.ndarray, nm: Nmpc = nm) -> np.ndarray:
            return step_np(x, u, nm.model, nm.ctrl.dt_s, nm.ctrl.integrator)

        bound, _, _ = bs.certificate_bound(x0, xr0, acc0, xr1, acc1, nm.model, c.alpha1, c.alpha2, step,
                                           c.u_max, c.certificate_beta, c.certificate_kappa, 0.0,
                                           c.certificate_v_min)
        v1 = bs.lyapunov(step(x0, plan.u0), xr1, acc1, c.alpha1, c.alpha2)
        assert v1 <= bound + 1e-9 * (1.0 + bound)
        assert plan.certificate is not None
        assert plan.certificate.holds


C_DT = CFG.controller.dt_s


def test_fallback_is_h_against_the_reference_at_the_given_rate_and_v_decays_by_16() -> None:
    g = Guidance(CFG, controller="lbsc")
    x = _start(4.0, (0.05, -0.04, 0.03), 0.1, (0.02, 0.0, -0.01, 0.0))
    for rate in (0.0, 0.5, 1.0):
        res = g.fallback(x, 4.0, rate=rate)
        xr, acc = REF.at_rate(4.0, rate)
        hx = bs.h(x, xr, acc, CFG.model, CFG.controller.alpha1, CFG.controller.alpha2)
        assert np.max(np.abs(hx)) < 1.0  # unsaturated here, so (16) holds exactly
        np.testing.assert_allclose(res.command, hx)
        assert res.rate == rate
        z1, z2, _ = bs.errors(x, xr, acc, CFG.controller.alpha1, CFG.controller.alpha2)
        want = -CFG.controller.alpha1 * (z1 @ z1) - CFG.controller.alpha2 * (z2 @ z2)
        assert res.diag.lyapunov_rate == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert g.fallback(x, 4.0, rate=7.0).rate == 1.0  # clamped to s_max
    # the LBSC law has no rate to decide: it flies the reference advancing at s_max
    assert g.step(x, 4.0).rate == 1.0
    assert Guidance(dataclasses.replace(CFG, reference=dataclasses.replace(CFG.reference, timing="clock")),
                    controller="lbsc").fallback(x, 4.0, rate=0.0).rate == 1.0  # the clock ignores it


def test_paper_constraint_is_refused_with_progress() -> None:
    with pytest.raises(ConfigError, match=r"controller\.stability"):
        _cfg(stability="paper")
    with pytest.raises(ConfigError, match="paper"):
        Nmpc(CFG.model, CFG.controller, REF, stability="paper")
    cfg = _cfg({"max_speed": 0.3, "speed": 0.1, "duration_s": 10.0})
    assert cfg.reference.rate_max == pytest.approx(3.0)
    assert cfg.reference.progress_time_limit_s == 30.0
    assert _cfg().reference.rate_max == 1.0


# ----------------------------------------------------------------------------- closed loop


def _line(**kw: object) -> Config:
    data: dict[str, object] = {
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.2,
                      "duration_s": 12.0, "timing": "progress", **kw.pop("reference", {})},  # type: ignore[dict-item]
        "controller": {"solver": "rti"},
        "horizon": {"adaptive": False},
        "truth": {"gain_factor": 1.0, "initial_state": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    }
    data.update(kw)
    return from_dict(data)


def test_not_held_back_the_rate_reaches_its_bound_and_v_decreases_every_tick() -> None:
    """Nominal plant (truth = model), a start 0.3 m off the circle: once the rate sits at s_max (the
    vehicle not held back) consecutive ticks measure V against one reference and it decreases at
    every tick, as under the clock; every tick's certificate holds."""
    cfg = dataclasses.replace(CFG, truth=dataclasses.replace(
        CFG.truth, gain_factor=1.0, initial_state=(0.8, 0.0, 1.0, 1.4, 0.0, 0.0, 0.0, 0.0)))
    tr = scenarios.run_config(cfg, RunConfig(label="p"), 20.0)
    assert tr.timing == "progress"
    assert tr.rate[0] < 0.5  # the reference starts at rest and ramps up
    at_max = np.flatnonzero(tr.rate >= 1.0 - 1e-6)
    assert at_max.size
    assert at_max[0] < 40
    k0 = at_max[0]
    assert np.all(tr.rate[k0:] >= 1.0 - 1e-6)
    v = tr.lyapunov[k0:]
    small = 1e-4  # below this (½‖z‖²) the integrator mismatch (RK4 truth, Euler model) dominates
    dv = np.diff(v)[v[:-1] > small]
    assert dv.size > 10
    assert np.all(dv <= 1e-9)
    assert np.all(tr.cert_v1 <= tr.cert_bound + 1e-9 * (1.0 + np.abs(tr.cert_bound)))
    assert not np.any(tr.fallback)


def test_run_ends_at_the_path_end_and_tau_never_goes_back() -> None:
    cfg = _line()
    tr = scenarios.run_config(cfg, RunConfig(label="p"))
    # the flight ends at the tick whose τ reached the end; the last guided tick is within a tick of it
    assert 12.0 - CFG.controller.dt_s - 1e-9 <= tr.progress_s[-1] <= 12.0
    assert np.all(np.diff(tr.progress_s) >= 0.0)
    assert np.all(tr.progress_s <= 12.0 + 1e-12)
    assert 12.0 < tr.t_s[-1] < 14.0  # the ramp at engage costs a little time, then it keeps up
    # the logged reference is the daemon's: the path at the reference time the logged state
    # describes (its t_x_s), not at the tick's τ
    assert tr.flight is not None
    rec = [r for r in tr.flight.records if r.action == "guide"][5]
    xr, _ = build_reference(cfg.reference).at(rec.t_x_s)
    np.testing.assert_allclose(tr.ref[5][0:4], xr[0:4], atol=1e-9)


def test_reference_waits_while_the_vehicle_cannot_follow() -> None:
    """A vehicle whose forward response is four times too weak (truth gain 0.25 on x) cannot fly the
    path at v_t = 0.6 m/s with u_max = 0.5: the clock's reference runs away (its lag grows by metres)
    while the progress reference slows to what the vehicle does and the lag stays near the
    deadband (``controller.lag_deadband_m``).  (With the
    model's gain four times too high the NMPC also asks too little of the vehicle: the progress run
    covers less path than the clock's saturated chase does in the same time; measured, not asserted.)"""
    lags = {}
    for timing in ("clock", "progress"):
        cfg = _line(reference={"speed": 0.6, "duration_s": 10.0, "time_limit_s": 10.0, "timing": timing},
                    truth={"gain": [0.25, 1.0, 1.0, 1.0],
                           "initial_state": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]})
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, u_max=0.5))
        tr = scenarios.run_config(cfg, RunConfig(label=timing))
        assert tr.t_s[-1] == pytest.approx(10.0)  # the same 10 s: progress stopped by its time limit
        ref = build_reference(cfg.reference)
        lag = [contour_lag(tr.state[k, 0:3], ref.at(float(tr.progress_s[k]))[0])[1]
               for k in range(len(tr.t_s))]
        lags[timing] = float(np.max(np.abs(lag)))
        if timing == "progress":
            assert np.median(tr.rate[50:]) < 0.5  # the vehicle makes ≤ 0.125 m/s of the 0.6 asked
    assert lags["clock"] > 2.0
    # the reference runs ahead of a held-back vehicle by the deadband plus what the reward
    # stretches the lag barrier by: 0.1 + q_v/(2 q_l) = 0.15 m
    assert lags["progress"] < 0.2


def test_check_reports_the_progress_problem(tmp_path: object) -> None:
    from pathlib import Path

    from mavguide.app.check import check_report

    p = Path(str(tmp_path)) / "p.toml"
    p.write_text('[reference]\ntiming = "progress"\nspeed = 0.2\nmax_speed = 0.4\nduration_s = 10.0\n')
    text = check_report(p)
    assert "9 states + 5 inputs per stage" in text
    assert "timing: progress" in text
    assert "dθ/dt = v_θ ∈ [0, 0.4]" in text
    assert "ends at θ = 2 (τ = 10 s) or 30 s after engage" in text
    assert "η̄₁ = 0.4" in text  # the circle's yaw rate 0.2 rad/s at s_max = 2
    clock = Path(str(tmp_path)) / "c.toml"
    clock.write_text("[reference]\nspeed = 0.2\n")
    assert "timing: clock" in check_report(clock)
    assert "8 states + 4 inputs per stage" in check_report(clock)


@pytest.mark.parametrize("extra", [
    {}, {"obstacles": [{"shape": "sphere", "center_m": [0.5, 0.1, 1.2]}]},
    {"reference": {**CIRCLE, "timing": "progress", "max_speed": math.pi / 10}},
], ids=["free", "obstacle", "s_max=2"])
def test_fastrti_compiles_the_progress_problem_and_plans_as_rti(extra: dict[str, object]) -> None:
    """The compiled step (9 states, 5 inputs, the rate's box [0, s_max], the linear progress
    reward in every stage's gradient) gives rti's plan, warm-started tick after tick."""
    from mavguide.control import fastrti

    if fastrti.compiler() is None:
        pytest.skip("no C compiler: fastrti flies as rti")
    data: dict[str, object] = {"profile": "paper",  # the paper's NMPC, as the other tests here
                               "reference": {**CIRCLE, "timing": "progress"}, "controller": {"solver": "rti"},
                               **extra}
    cfg = from_dict(data)
    ref = build_reference(cfg.reference)
    a = Nmpc(cfg.model, cfg.controller, ref, cfg.obstacles)
    b = Nmpc(cfg.model, dataclasses.replace(cfg.controller, solver="fastrti"), ref, cfg.obstacles)
    assert type(b.built(7).fast).__name__ == "FastRtiStep"
    rng = np.random.default_rng(1)
    pa = pb = None
    for k in range(30):
        tau = 0.08 * k
        x0 = REF.at(tau)[0] + rng.normal(0.0, 0.1, 8)
        pa = a.solve(x0, tau, horizon=7, previous=pa, rate_prev=0.5)
        pb = b.solve(x0, tau, horizon=7, previous=pb, rate_prev=0.5)
        assert pa.success, pa.status
        assert pb.success, pb.status
        np.testing.assert_allclose(pb.u, pa.u, atol=1e-5)
        np.testing.assert_allclose(pb.rate, pa.rate, atol=1e-5)
        np.testing.assert_allclose(pb.progress_s, pa.progress_s, atol=1e-6)
        np.testing.assert_allclose(pb.xr1, pa.xr1, atol=1e-6)
        assert pb.certificate is not None
        assert pb.certificate.holds
        assert np.all(pb.rate >= 0.0)
        assert np.all(pb.rate <= b.rate_max + 1e-9)
