"""The guidance step: NMPC with the h(x) fallback; the command is always finite and in the box.

Failing solves are produced for real, never by mocking the solver: a non-finite state, and
ipopt capped at a wall time (1e-7 s) far below one iteration.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.config import Config, from_dict
from mavguide.control import backstepping as bs
from mavguide.control.guidance import Guidance
from mavguide.control.model import dynamics

SETTINGS = settings(max_examples=50, deadline=None)
BASE = {"profile": "paper",  # the paper's weights and 3-D circle
        "reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0}}
CFG: Config = from_dict(BASE)
NMPC = Guidance(CFG)
LBSC = Guidance(CFG, controller="lbsc")
STARVED = Guidance(from_dict({**BASE, "controller": {"solver": "ipopt", "time_limit_s": 1e-7}}))
WITH_OBSTACLE = Guidance(
    from_dict({**BASE, "obstacles": [{"center_m": [0.5, 0.0, 1.0], "safe_radius_m": 0.25}]})
)
A1, A2 = CFG.controller.alpha1, CFG.controller.alpha2
U_MAX = CFG.controller.u_max

coord = st.floats(min_value=-8.0, max_value=8.0)
vel = st.floats(min_value=-4.0, max_value=4.0)
yaw = st.floats(min_value=-10.0, max_value=10.0)
states = st.tuples(coord, coord, coord, yaw, vel, vel, vel, vel).map(np.array)
times = st.floats(min_value=0.0, max_value=40.0)


def _h_sat(x: np.ndarray, t: float) -> np.ndarray:
    xr, acc = NMPC.reference.at(t)
    return np.clip(bs.h(x, xr, acc, CFG.model, A1, A2), -U_MAX, U_MAX)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_gives_zero_command(bad: float) -> None:
    x = np.zeros(8)
    x[5] = bad
    for g in (NMPC, LBSC):
        r = g.step(x, 1.0)
        np.testing.assert_array_equal(r.command, np.zeros(4))
        assert r.diag.status == "invalid_state"
        assert r.diag.fallback
        assert r.plan is None


def test_non_finite_time_gives_zero_command() -> None:
    r = NMPC.step(np.zeros(8), math.nan)
    np.testing.assert_array_equal(r.command, np.zeros(4))
    assert r.diag.status == "invalid_state"


def test_failed_solve_falls_back_to_saturated_h() -> None:
    """ipopt with a 0.1 µs wall-time cap cannot finish: the step flies h(x) saturated to u_max."""
    x = np.array([0.3, -0.2, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0])
    r = STARVED.step(x, 2.0)
    assert r.diag.fallback
    assert r.plan is None
    assert r.diag.status not in ("Solve_Succeeded", "rti")
    assert "fell back to h(x)" in r.diag.reason
    np.testing.assert_allclose(r.command, _h_sat(x, 2.0), atol=0)
    assert np.all(np.abs(r.command) <= U_MAX)
    # the diagnostics describe the command actually returned
    xr, acc = NMPC.reference.at(2.0)
    assert r.diag.lyapunov_rate == pytest.approx(bs.lyapunov_rate(x, r.command, xr, acc, CFG.model, A1, A2))
    assert r.diag.contraction == pytest.approx(bs.contraction(x, r.command, xr, acc, CFG.model, A1, A2))


def test_fallback_h_satisfies_contraction_when_unsaturated() -> None:
    """Near the reference h(x) is inside the box, so the fallback keeps (7e) with equality."""
    xr, _ = NMPC.reference.at(5.0)
    x = xr + np.array([0.02, -0.01, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0])
    r = STARVED.step(x, 5.0)
    assert r.diag.fallback
    assert np.max(np.abs(r.command)) < U_MAX
    assert r.diag.contraction == pytest.approx(0.0, abs=1e-12)


@SETTINGS
@given(states, times)
def test_command_always_finite_and_in_box(x: np.ndarray, t: float) -> None:
    for g in (NMPC, LBSC, STARVED):
        r = g.step(x, t)
        assert r.command.shape == (4,)
        assert np.all(np.isfinite(r.command))
        assert np.max(np.abs(r.command)) <= U_MAX


@SETTINGS
@given(states, times)
def test_nmpc_step_reports_its_plan(x: np.ndarray, t: float) -> None:
    r = NMPC.step(x, t)
    xr, acc = NMPC.reference.at(t)
    if r.diag.fallback:
        np.testing.assert_allclose(r.command, _h_sat(x, t))
    else:
        assert r.plan is not None
        np.testing.assert_allclose(r.command, np.clip(r.plan.u0, -U_MAX, U_MAX))
        assert r.diag.slack == r.plan.slack
        assert r.diag.horizon == CFG.controller.horizon
    # the default discrete certificate for the command actually sent (NMPC or h(x)), recomputed
    # here from the model: V(x + δ f(x, u)) against x_r(t + δ)
    xr1, acc1 = NMPC.reference.at(t + CFG.controller.dt_s)
    v1 = bs.lyapunov(x + CFG.controller.dt_s * dynamics(x, r.command, CFG.model, np), xr1, acc1, A1, A2)
    assert r.diag.certificate_v1 == pytest.approx(v1, rel=1e-9, abs=1e-12)
    assert r.diag.certificate_holds
    assert v1 <= r.diag.certificate_bound * (1.0 + 1e-9) + 1e-12
    assert r.diag.lyapunov == pytest.approx(bs.lyapunov(x, xr, acc, A1, A2))
    assert r.diag.lyapunov_rate == pytest.approx(bs.lyapunov_rate(x, r.command, xr, acc, CFG.model, A1, A2))
    assert r.diag.clearance_m is None


def test_lbsc_is_saturated_h() -> None:
    x = np.array([1.0, 2.0, 0.5, -2.0, 0.3, 0.1, 0.0, 0.2])
    r = LBSC.step(x, 3.0)
    assert r.plan is None
    assert not r.diag.fallback
    assert r.diag.status == "lbsc"
    np.testing.assert_allclose(r.command, _h_sat(x, 3.0), atol=0)


def test_clearance_reported() -> None:
    x = np.array([0.5, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 1 m above the sphere's centre
    r = WITH_OBSTACLE.step(x, 0.0)
    assert r.diag.clearance_m == pytest.approx(0.75)


def test_closed_loop_nmpc_keeps_lyapunov_below_h_rate() -> None:
    """Section 5.2's start (rest at the origin) on the nominal model (the plant is the NMPC's Euler
    model): every NMPC step is used (no fallback), the V measured at the next tick never exceeds
    the bound certified at this one, and the position error shrinks."""
    x, prev, t = np.zeros(8), None, 0.0
    errs = []
    bound = math.inf
    for _ in range(150):
        r = NMPC.step(x, t, prev)
        assert not r.diag.fallback, r.diag.reason
        assert r.diag.lyapunov <= bound * (1.0 + 1e-9) + 1e-12  # V_{k+1} ≤ bound_k, measured
        bound = r.diag.certificate_bound
        xr, _ = NMPC.reference.at(t)
        errs.append(float(np.linalg.norm(x[:3] - xr[:3])))
        x = x + CFG.controller.dt_s * dynamics(x, r.command, CFG.model, np)
        prev, t = r.plan, t + CFG.controller.dt_s
    assert errs[0] == pytest.approx(math.hypot(0.5, 1.0))
    assert errs[-1] < 0.05 * errs[0]


def test_certificate_bound_by_hand() -> None:
    """bound = max(V₁ʰ + (1 − β)·max(V₀ − V₁ʰ, 0) + κσ, V_min), each term recomputed here: V₀ at x,
    V₁ʰ after one Euler step of sat h(x), σ = ρ/λ of the one obstacle at x."""
    x = np.array([0.6, 0.1, 1.3, 0.2, 0.1, 0.0, 0.0, 0.0])
    t, dt = 1.0, CFG.controller.dt_s
    r = WITH_OBSTACLE.step(x, t)
    c = WITH_OBSTACLE.cfg.controller
    xr, acc = WITH_OBSTACLE.reference.at(t)
    xr1, acc1 = WITH_OBSTACLE.reference.at(t + dt)
    v0 = bs.lyapunov(x, xr, acc, A1, A2)
    v1h = bs.lyapunov(x + dt * dynamics(x, _h_sat(x, t), CFG.model, np), xr1, acc1, A1, A2)
    ob = WITH_OBSTACLE.cfg.obstacles[0]
    d2 = float(np.sum((x[:3] - np.asarray(ob.center_m)) ** 2))
    sigma = 1.0 / (1.0 + math.exp(-ob.sharpness * (ob.safe_radius_m**2 - d2)))
    assert sigma > 0.01  # near enough for κσ to matter
    expect = max(v1h + (1.0 - c.certificate_beta) * max(v0 - v1h, 0.0) + c.certificate_kappa * sigma,
                 c.certificate_v_min)
    assert r.diag.certificate_bound == pytest.approx(expect, rel=1e-9)
    assert r.diag.certificate_holds


def test_paper_mode_reports_a_violated_certificate_where_discrete_projects() -> None:
    """The gap scenario's chattering state: (7e) ("paper") picks a û₀ whose one-step V exceeds the
    discrete bound (reported, not hidden); "discrete" flies an admissible command there."""
    cfg = from_dict({
        "profile": "paper",  # the gap scenario's weights
        "reference": {"path": "line", "start_m": [0.0, 0.6, 1.0], "speed": 0.1, "duration_s": 40.0},
        "obstacles": [{"shape": "cylinder", "center_m": [2.0, 1.0, 0.0], "safe_radius_m": 0.5},
                      {"shape": "cylinder", "center_m": [2.0, -1.0, 0.0], "safe_radius_m": 0.5}],
        "controller": {"stability": "paper"},
    })
    paper = Guidance(cfg)
    discrete = Guidance(cfg, stability="discrete")
    x, prev, t = np.array([0.0, 0.6, 1.0, 0, 0, 0, 0, 0]), None, 0.0
    true = cfg.model.scaled_gain(1.3)  # the scenario's 30 % gain error
    violated = 0
    for _ in range(250):  # 25 s: the approach to the gap, where (7e) binds
        r = paper.step(x, t, prev)
        violated += not r.diag.certificate_holds
        d = discrete.step(x, t)
        assert d.diag.certificate_holds
        x = x + cfg.controller.dt_s * dynamics(x, r.command, true, np)
        prev, t = r.plan, t + cfg.controller.dt_s
    assert violated > 5


def test_a_real_qp_failure_flies_h_and_is_not_the_next_warm_start() -> None:
    """The default rti path with inconsistent data reaching hpipm: a warm start whose later
    stages hold 1e12 (finite, so nothing upstream rejects it).  The QP does not solve; the whole-plan
    check (every stage's linearised dynamics and box) catches it, h(x) saturated flies, and no plan
    is handed back as the next warm start.  With NaN in the warm start CasADi raises: also h(x).
    (The rti path pinned: the default fastrti has its own QP-failure tests in test_fastrti.py.)"""
    rti = Guidance(dataclasses.replace(CFG, controller=dataclasses.replace(CFG.controller, solver="rti")))
    x = np.zeros(8)
    good = rti.step(x, 0.0)
    assert good.plan is not None
    assert not good.diag.fallback
    for val in (1e12, math.nan):
        u, xs = good.plan.u.copy(), good.plan.x.copy()
        u[3, :] = val
        xs[4, 3] = val
        bad = dataclasses.replace(good.plan, u=u, x=xs)
        r = rti.step(x, 0.1, bad)
        assert r.diag.fallback, r.diag.status
        if val == 1e12:
            assert r.diag.status == "qp_failed"
        else:
            assert r.diag.status.startswith("error")
        assert r.plan is None
        np.testing.assert_allclose(r.command, _h_sat(x, 0.1), atol=0)
    nxt = rti.step(x, 0.2, None)  # cold start after the failure: solves again
    assert not nxt.diag.fallback


def test_no_path_offset_in_the_control_lane() -> None:
    """Positions reach the law in the path frame (the companion translates the state at engage), so
    nothing between the companion and the NMPC carries a path translation: no ``offset_m`` in the
    loop's Controller contract, Guidance, the NMPC's solve, the worker's job or the tick plan, and
    the NMPC's parameter vector is [t_k, û₋₁ (4), obstacle centres (3 each)] (it was threaded
    through all of them and always 0)."""
    import inspect

    from mavguide.control.excitation import Excitation
    from mavguide.control.nmpc import Nmpc
    from mavguide.link.companion import TickPlan
    from mavguide.link.loop import Controller, SolveJob

    funcs = (Controller.step, Controller.fallback, Guidance.step, Guidance.fallback, Nmpc.solve,
             Nmpc.initial_guess, Excitation.step, Excitation.fallback)
    for fn in funcs:
        params = inspect.signature(fn).parameters
        assert not {"offset_m", "offset"} & set(params), fn.__qualname__
    for cls in (SolveJob, TickPlan):
        assert "offset_m" not in {f.name for f in dataclasses.fields(cls)}, cls.__name__
    assert NMPC.nmpc is not None
    assert WITH_OBSTACLE.nmpc is not None
    # [t_k, û₋₁, 3 per obstacle centre], then the 18 + 2 per obstacle run-time parameters
    assert (NMPC.nmpc.n_params, WITH_OBSTACLE.nmpc.n_params) == (5 + 18, 8 + 20)
