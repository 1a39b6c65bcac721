"""The NMPC (8): contraction constraint (7e) on û₀, input box (7d), dynamics (8b), solver agreement.

Solvers: the default ``rti`` does ONE Gauss–Newton SQP iteration per call, so its plan only
satisfies the *linearised* dynamics; the exact-dynamics check (8b) therefore uses
``solver = "sqp"`` (iterated to convergence, tol_pr = 1e-6), and a separate test shows that
RTI's defects vanish after warm-started ticks in closed loop.  (7e) and the box are checked for
RTI directly: both are linear in û₀ for the pinned x̂₀, so a single QP step satisfies them.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from flights_cache import fly
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide import config
from mavguide.config import Config, ObstacleConfig, StabilityMode, from_dict
from mavguide.control import backstepping as bs
from mavguide.control.model import dynamics, step_np
from mavguide.control.nmpc import Nmpc, Plan
from mavguide.control.obstacles import penalty
from mavguide.control.reference import Reference, build_reference
from mavguide_sim import scenarios

SETTINGS = settings(max_examples=50, deadline=None)
CFG: Config = from_dict({"profile": "paper",  # section 5.1/5.2: paper weights and circle
                         "reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5],
                                       "z_cos_m": -2.0}})
REF: Reference = build_reference(CFG.reference)
C = CFG.controller
A1, A2 = C.alpha1, C.alpha2


def _nmpc(
    obstacles: tuple[ObstacleConfig, ...] = (), *, stability: StabilityMode = "paper", **ctrl: object
) -> Nmpc:
    return Nmpc(CFG.model, dataclasses.replace(C, **ctrl), REF, obstacles, stability=stability)


RTI = _nmpc()
RTI_OFF = _nmpc(stability="off")
SQP = _nmpc(solver="sqp", max_iter=100)
SQP_OFF = _nmpc(solver="sqp", max_iter=100, stability="off")
IPOPT = _nmpc(solver="ipopt", max_iter=500, time_limit_s=10.0)
IPOPT_OFF = _nmpc(solver="ipopt", max_iter=500, time_limit_s=10.0, stability="off")

pos_err = st.floats(min_value=-1.5, max_value=1.5)
vel_err = st.floats(min_value=-1.0, max_value=1.0)
perturbations = st.tuples(
    st.tuples(pos_err, pos_err, pos_err), st.floats(min_value=-3.0, max_value=3.0),
    st.tuples(vel_err, vel_err, vel_err, vel_err),
).map(lambda t: np.array([*t[0], t[1], *t[2]]))
times = st.floats(min_value=0.0, max_value=40.0)


def _start(t: float, dx: np.ndarray) -> np.ndarray:
    xr, _ = REF.at(t)
    return xr + dx


def _euler_defect(plan: Plan) -> float:
    """max_i ‖x̂_{i+1} − x̂_i − δ f(x̂_i, û_i)‖∞ of the plan, with the numpy twin of (3)."""
    x, u = plan.x, plan.u
    return max(
        float(np.max(np.abs(x[i + 1] - x[i] - C.dt_s * dynamics(x[i], u[i], CFG.model, np))))
        for i in range(plan.horizon)
    )


def _check_contraction(plan: Plan, x0: np.ndarray, t: float) -> None:
    """(7e): V̇(x₀, û₀) ≤ V̇(x₀, h(x₀)), softened by the reported slack s₀ ≥ 0."""
    xr, acc = REF.at(t)
    hx = bs.h(x0, xr, acc, CFG.model, A1, A2)
    rate_u = bs.lyapunov_rate(x0, plan.u0, xr, acc, CFG.model, A1, A2)
    rate_h = bs.lyapunov_rate(x0, hx, xr, acc, CFG.model, A1, A2)
    tol = 1e-7 * (1.0 + abs(rate_h))
    assert plan.slack >= 0.0
    assert rate_u - rate_h <= plan.slack + tol
    assert plan.contraction == pytest.approx(rate_u - rate_h, abs=tol)
    if np.max(np.abs(hx)) <= C.u_max:
        # h(x₀) itself is feasible with s₀ = 0, and the slack costs 1e5 per unit: none is used
        assert plan.slack <= 1e-9
        assert rate_u <= rate_h + tol


# ----------------------------------------------------------------------------- (7e) and (7d)


@SETTINGS
@given(times, perturbations)
def test_rti_first_input_satisfies_contraction(t: float, dx: np.ndarray) -> None:
    x0 = _start(t, dx)
    plan = RTI.solve(x0, t, horizon=7)
    assert plan.success, plan.status
    _check_contraction(plan, x0, t)


@SETTINGS
@given(times, perturbations)
def test_sqp_first_input_satisfies_contraction(t: float, dx: np.ndarray) -> None:
    x0 = _start(t, dx)
    plan = SQP.solve(x0, t, horizon=5)
    assert plan.success, plan.status
    _check_contraction(plan, x0, t)


def test_contraction_with_unreachable_h_reports_slack() -> None:
    """Far from the reference ‖h(x₀)‖∞ ≫ u_max; wherever the box makes (7e) unreachable the
    solver must report a positive slack that covers the violation (and it is found here)."""
    slacks = []
    rng = np.random.default_rng(3)
    for _ in range(40):
        t = float(rng.uniform(0.0, 40.0))
        x0 = _start(t, np.concatenate([rng.uniform(-6, 6, 3), [rng.uniform(-3, 3)], rng.uniform(-3, 3, 4)]))
        xr, acc = REF.at(t)
        # the most (7e) can be improved inside the box: û₀ = −u_max·sign(∂c/∂u) (c is affine in u)
        grad = np.array([bs.contraction(x0, e, xr, acc, CFG.model, A1, A2) for e in np.eye(4)])
        grad -= bs.contraction(x0, np.zeros(4), xr, acc, CFG.model, A1, A2)
        best = bs.contraction(x0, -C.u_max * np.sign(grad), xr, acc, CFG.model, A1, A2)
        plan = RTI.solve(x0, t)
        assert plan.success, plan.status
        _check_contraction(plan, x0, t)
        if best > 1e-6:  # infeasible with s₀ = 0
            assert plan.slack >= best - 1e-6 * (1 + best)
            slacks.append(plan.slack)
    assert slacks, "no start with an unreachable (7e) was generated; the test would be vacuous"


def test_constraint_matters() -> None:
    """Without (7e) the NMPC's first input sometimes increases V faster than h(x) would; with it,
    never.  (Shows the constrained tests above are not vacuous.)"""
    rng = np.random.default_rng(0)
    violations = 0
    for _ in range(120):
        t = float(rng.uniform(0.0, 40.0))
        dx = np.concatenate([rng.uniform(-1.5, 1.5, 3), [rng.uniform(-3, 3)], rng.uniform(-1, 1, 4)])
        x0 = _start(t, dx)
        off = RTI_OFF.solve(x0, t, horizon=2)
        assert off.success, off.status
        assert off.slack == 0.0
        if off.contraction > 1e-6:
            violations += 1
            on = RTI.solve(x0, t, horizon=2)
            _check_contraction(on, x0, t)
    assert violations > 0


@SETTINGS
@given(times, perturbations)
def test_all_inputs_in_box(t: float, dx: np.ndarray) -> None:
    x0 = _start(t, dx * 3.0)  # large errors: the box is active
    for nm in (RTI, RTI_OFF):
        plan = nm.solve(x0, t, horizon=7)
        assert plan.success, plan.status
        assert plan.u.shape == (7, 4)
        assert np.all(np.isfinite(plan.u))
        assert np.max(np.abs(plan.u)) <= C.u_max * (1.0 + 1e-9) + 1e-9


# ----------------------------------------------------------------------------- (8b), (8c)


@SETTINGS
@given(times, perturbations)
def test_sqp_plan_obeys_euler_dynamics(t: float, dx: np.ndarray) -> None:
    """Iterated SQP (not RTI, which takes one step): x̂_{i+1} = x̂_i + δ f(x̂_i, û_i) to tol_pr = 1e-6,
    and x̂₀ = x(t_k) exactly (8c)."""
    x0 = _start(t, dx)
    plan = SQP.solve(x0, t, horizon=7)
    assert plan.status == "Solve_Succeeded"
    assert plan.x.shape == (8, 8)
    # pinned by lbx = ubx; hpipm is an interior-point QP solver, so exact only to its accuracy
    np.testing.assert_allclose(plan.x[0], x0, rtol=0, atol=1e-8)
    assert _euler_defect(plan) <= 1e-6


def test_rti_plan_pins_initial_state() -> None:
    x0 = _start(3.0, np.array([0.3, -0.2, 0.1, 1.0, 0.2, 0.0, 0.0, 0.0]))
    plan = RTI.solve(x0, 3.0)
    # pinned by lbx = ubx; hpipm is an interior-point QP solver, so exact only to its accuracy
    np.testing.assert_allclose(plan.x[0], x0, rtol=0, atol=1e-8)
    assert plan.t_s == 3.0
    assert plan.horizon == C.horizon
    np.testing.assert_allclose(plan.xr0, REF.at(3.0)[0], atol=1e-12)
    np.testing.assert_allclose(plan.acc0, REF.at(3.0)[1], atol=1e-12)


def test_rti_warm_started_ticks_converge_to_dynamics() -> None:
    """Default RTI in closed loop with the nominal Euler model as the plant, from rest at the origin
    (section 5.2's start): each tick is one SQP step from the shifted previous plan, whose dynamics
    defect is second order in the step; once the loop settles the plan obeys (8b) to QP accuracy."""
    x, prev, t = np.zeros(8), None, 0.0
    first = None
    for _ in range(40):
        plan = RTI.solve(x, t, previous=prev)
        assert plan.success, plan.status
        first = _euler_defect(plan) if first is None else first
        x = x + C.dt_s * dynamics(x, plan.u0, CFG.model, np)
        prev, t = plan, t + C.dt_s
    assert first > 1e-4  # from a cold start one RTI step does not satisfy (8b): why sqp is used above
    assert _euler_defect(plan) <= 1e-6


def test_rk4_integrator_option() -> None:
    from mavguide.control.model import step_np

    nm = _nmpc(solver="sqp", max_iter=100, integrator="rk4")
    x0 = _start(2.0, np.array([0.4, 0.2, -0.3, 0.5, 0.0, 0.1, 0.0, 0.0]))
    plan = nm.solve(x0, 2.0, horizon=6)
    assert plan.status == "Solve_Succeeded"
    x, u = plan.x, plan.u
    defect = max(float(np.max(np.abs(x[i + 1] - step_np(x[i], u[i], CFG.model, C.dt_s, "rk4"))))
                 for i in range(6))
    assert defect <= 1e-6


# ----------------------------------------------------------------------------- variants


@SETTINGS
@given(times, perturbations)
def test_without_constraint_runs(t: float, dx: np.ndarray) -> None:
    x0 = _start(t, dx)
    plan = RTI_OFF.solve(x0, t, horizon=7)
    assert plan.success, plan.status
    assert plan.slack == 0.0
    assert np.all(np.isfinite(plan.u))
    assert math.isfinite(plan.contraction)


# states near the circle (box and (7e) inactive): the optimum is regular, every solver must find it
WELL_POSED = [
    (t, _start(t, np.random.default_rng(k).uniform(-0.1, 0.1, 8)))
    for k, t in enumerate((4.0, 17.0, 29.0))
]


@pytest.mark.parametrize(("t", "x0"), WELL_POSED)
def test_ipopt_and_sqp_agree_without_constraint(t: float, x0: np.ndarray) -> None:
    """Same NLP, two solvers: first inputs agree within what sqp's dual tolerance (1e-4, Hessian
    2Rδ = 0.2 on û) allows."""
    a, b = SQP_OFF.solve(x0, t), IPOPT_OFF.solve(x0, t)
    assert a.status == "Solve_Succeeded"
    assert b.status == "Solve_Succeeded"
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-4)
    assert a.cost == pytest.approx(b.cost, rel=1e-6)


@pytest.mark.parametrize(("t", "x0"), WELL_POSED)
def test_ipopt_and_sqp_agree_with_constraint(t: float, x0: np.ndarray) -> None:
    a, b = SQP.solve(x0, t), IPOPT.solve(x0, t)
    assert a.status == "Solve_Succeeded"
    assert b.status == "Solve_Succeeded"
    assert a.contraction < -1e-3  # (7e) inactive: the same optimum as without it
    assert b.contraction < -1e-3
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-4)


@pytest.mark.parametrize(("t", "x0"), WELL_POSED)
def test_ipopt_cost_not_below_optimum_with_constraint(t: float, x0: np.ndarray) -> None:
    """No feasible point can cost less than the optimum (sqp's, accurate to ~1e-6 in û here).
    Regression: ipopt's default bound_relax_factor let s₀ ≈ −1e-8, and 1e5·s₀ put its reported
    cost 1e-3 *below* the optimum (fixed by bound_relax_factor = 0)."""
    a, b = SQP.solve(x0, t), IPOPT.solve(x0, t)
    assert a.status == "Solve_Succeeded"
    assert b.status == "Solve_Succeeded"
    assert b.cost >= a.cost - 1e-9 * (1.0 + abs(a.cost))


def _states_rng1() -> list[tuple[float, np.ndarray]]:
    rng = np.random.default_rng(1)
    out = []
    for _ in range(3):
        t = float(rng.uniform(0.0, 40.0))
        out.append((t, _start(t, rng.uniform(-0.1, 0.1, 8))))
    return out


def test_ipopt_accurate_with_constraint_near_box() -> None:
    """Regression: ipopt (the reference, tol 1e-8) agrees with converged sqp on û₀ near the box."""
    worst = 0.0
    for t, x0 in _states_rng1():
        a, b = SQP.solve(x0, t), IPOPT.solve(x0, t)
        assert a.status == "Solve_Succeeded"
        assert b.status == "Solve_Succeeded"
        assert a.contraction < -1e-3
        worst = max(worst, float(np.max(np.abs(a.u0 - b.u0))))
    assert worst <= 1e-4


def test_constraint_inactive_gives_unconstrained_optimum() -> None:
    """Where (7e) is slack at the optimum, adding it changes nothing (sqp, converged)."""
    for t, x0 in WELL_POSED:
        a, b = SQP.solve(x0, t), SQP_OFF.solve(x0, t)
        assert a.contraction < 0.0
        np.testing.assert_allclose(a.u0, b.u0, atol=1e-4)


def test_horizon_change_with_previous_plan() -> None:
    x0 = _start(1.0, np.array([0.5, 0.0, -0.5, 0.3, 0.0, 0.0, 0.0, 0.0]))
    p3 = RTI.solve(x0, 1.0, horizon=3)
    p9 = RTI.solve(x0, 1.1, horizon=9, previous=p3)
    p2 = RTI.solve(x0, 1.2, horizon=2, previous=p9)
    for p, n in ((p3, 3), (p9, 9), (p2, 2)):
        assert p.success, p.status
        assert p.u.shape == (n, 4)
        assert p.x.shape == (n + 1, 8)
        assert p.horizon == n


def test_yaw_multiple_turns_is_same_problem() -> None:
    """The yaw error is wrapped in the cost and in (7e): ψ and ψ + 2πk give the same û₀."""
    x0 = _start(6.0, np.array([0.2, 0.1, -0.3, 2.5, 0.0, 0.2, 0.0, 0.1]))
    xk = x0.copy()
    xk[3] += 4.0 * math.pi
    a, b = SQP.solve(x0, 6.0), SQP.solve(xk, 6.0)
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-7)


def test_translated_path_and_state_are_the_same_problem() -> None:
    """Translation invariance, which the daemon's path frame relies on (it translates the state,
    never the path): (x₀ + o, the path centred at c + o) is the problem (x₀, the path at c)."""
    off = np.array([3.0, -2.0, 1.5])
    x0 = _start(8.0, np.array([0.3, -0.4, 0.2, 0.5, 0.1, 0.0, 0.0, 0.0]))
    xo = x0.copy()
    xo[:3] += off
    moved = dataclasses.replace(CFG.reference, center_m=tuple(np.asarray(CFG.reference.center_m) + off))
    sqp_moved = Nmpc(CFG.model, dataclasses.replace(C, solver="sqp", max_iter=100), build_reference(moved),
                     (), stability="paper")
    a = SQP.solve(x0, 8.0)
    b = sqp_moved.solve(xo, 8.0)
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-7)
    np.testing.assert_allclose(b.x[:, :3] - off, a.x[:, :3], atol=1e-6)


# ----------------------------------------------------------------------------- obstacles


OBSTACLE = ObstacleConfig(shape="sphere", center_m=(0.45, 0.25, 1.2), safe_radius_m=0.25, weight=2000.0,
                          sharpness=5.0)


def _plan_penalty(plan: Plan) -> float:
    return float(sum(penalty(xi[:3], [OBSTACLE]) for xi in plan.x))


def test_penalty_lowers_predicted_obstacle_cost() -> None:
    """Optimality: with J = T + P minimised by w₁ and T alone by w₀, T(w₁) + P(w₁) ≤ T(w₀) + P(w₀) and
    T(w₀) ≤ T(w₁), hence P(w₁) ≤ P(w₀): the penalised plan predicts no more obstacle cost."""
    with_obs = _nmpc((OBSTACLE,), solver="sqp", max_iter=200, stability="off")
    x0 = np.array([0.2, 0.0, 1.2, math.pi / 2, 0.0, 0.0, 0.0, 0.0])  # heading for the circle past the sphere
    p1 = with_obs.solve(x0, 0.0, horizon=10)
    p0 = SQP_OFF.solve(x0, 0.0, horizon=10)
    assert p1.status == "Solve_Succeeded"
    assert p0.status == "Solve_Succeeded"
    assert _plan_penalty(p0) > 1.0  # the unpenalised plan goes near the obstacle
    # optimality gives only P(w₁) ≤ P(w₀); the penalty must actually move the plan away:
    # a much lower predicted cost (measured 5.1e3 vs 1.0e4) and a larger closest approach
    assert _plan_penalty(p1) < 0.75 * _plan_penalty(p0)
    centre = np.asarray(OBSTACLE.center_m)
    closest = [float(np.min(np.linalg.norm(p.x[:, :3] - centre, axis=1))) for p in (p1, p0)]
    assert closest[0] > closest[1]


def test_obstacle_centres_as_parameters() -> None:
    """Moving the obstacle by parameter equals building with the moved obstacle (no rebuild)."""
    moved = dataclasses.replace(OBSTACLE, center_m=(0.0, 0.5, 2.0))
    a = _nmpc((OBSTACLE,), solver="sqp", max_iter=200)
    b = _nmpc((moved,), solver="sqp", max_iter=200)
    x0 = _start(2.0, np.array([0.2, 0.1, -0.5, 0.3, 0.0, 0.0, 0.0, 0.0]))
    pa = a.solve(x0, 2.0, obstacle_centers_m=np.array(moved.center_m))
    pb = b.solve(x0, 2.0)
    np.testing.assert_allclose(pa.u0, pb.u0, atol=1e-9)


def test_zero_weight_obstacle_is_dropped() -> None:
    nm = _nmpc((dataclasses.replace(OBSTACLE, weight=0.0),))
    assert nm.obstacles == ()
    assert nm.n_params == RTI.n_params


def test_rti_plan_meets_first_stage_dynamics_and_a_broken_one_is_detected() -> None:
    """The rti path has no solver status: a solved QP meets (8b) at stage 0 to round-off (the
    Euler step is linear in û₀ for the pinned x̂₀); a plan that does not is what solve() rejects."""
    from mavguide.config import from_dict
    from mavguide.control.reference import build_reference as _build

    cfg = from_dict({"profile": "paper",
                     "reference": {"path": "circle", "z_cos_m": -2.0, "center_m": [0.0, 0.0, 3.0]}})
    mpc = Nmpc(cfg.model, cfg.controller, _build(cfg.reference))
    plan = mpc.solve(np.zeros(8), 0.0, horizon=7)
    assert plan.success
    assert mpc.first_stage_defect(plan.x, plan.u) < 1e-9
    broken = plan.x.copy()
    broken[1, 0] += 0.01
    assert mpc.first_stage_defect(broken, plan.u) == pytest.approx(0.01, rel=1e-6)
    broken = plan.x.copy()
    broken[1, 3] += 2.0 * np.pi  # a whole turn in yaw is no defect
    assert mpc.first_stage_defect(broken, plan.u) < 1e-9


RTI_DISCRETE = _nmpc(stability="discrete")
RK4_DISCRETE = _nmpc(stability="discrete", integrator="rk4")


@SETTINGS
@given(times, perturbations)
def test_discrete_certificate_holds_for_the_returned_first_input(t: float, dx: np.ndarray) -> None:
    """Default mode: the returned û₀ meets V(F_δ(x₀, û₀)) ≤ bound (recomputed here), stays in the box,
    and is the QP's û₀ moved toward sat h(x₀) (scale s ∈ [0, 1]); Euler and RK4."""
    x0 = _start(t, dx)
    xr1, acc1 = REF.at(t + C.dt_s)
    for nm, method in ((RTI_DISCRETE, "euler"), (RK4_DISCRETE, "rk4")):
        plan = nm.solve(x0, t)
        assert plan.success, plan.status
        cert = plan.certificate
        assert cert is not None
        assert 0.0 <= cert.scale <= 1.0
        v1 = bs.lyapunov(step_np(x0, plan.u0, CFG.model, C.dt_s, method), xr1, acc1, A1, A2)
        assert v1 == pytest.approx(cert.v1, rel=1e-9, abs=1e-12)
        assert v1 <= cert.bound * (1.0 + 1e-9) + 1e-12
        assert np.max(np.abs(plan.u0)) <= C.u_max + 1e-9
        if method == "euler" or cert.scale < 1.0:
            # the plan stays consistent for the warm start: x̂₁ is the step under the flown û₀
            # (RK4's unprojected x̂₁ carries the QP's linearisation error)
            np.testing.assert_allclose(plan.x[1], step_np(x0, plan.u0, CFG.model, C.dt_s, method), atol=1e-9)


# ----------------------------------------------------------------------------- N = 1, discrete

SINUSOID: Config = config.load(Path(__file__).resolve().parents[2] / "configs" / "sinusoid-wind.toml")
SIN_REF: Reference = build_reference(SINUSOID.reference)


def _sinusoid_n1(solver: str) -> Nmpc:
    c = dataclasses.replace(SINUSOID.controller, solver=solver, horizon=1, max_iter=200)
    return Nmpc(SINUSOID.model, c, SIN_REF, (), stability="discrete")


@pytest.mark.parametrize("solver", ["rti", "fastrti"])
def test_repeated_rti_ticks_at_one_state_reach_the_exact_certified_optimum(solver: str) -> None:
    """The certificate row is curved (a convex quadratic in û₀); the RTI QP takes its tangent at
    the warm start and, in its Hessian, its curvature weighted by the previous multiplier.  Ticks
    repeated at ONE state (t, x fixed, each warm-started from the last) are then SQP iterations and
    reach ipopt's optimum of the same NLP; with the tangent alone they alternate around it with
    growing amplitude (the period-2 cycle of the sinusoid N = 1 run, issue 11)."""
    t = 2.4
    xr, _ = SIN_REF.at(t)
    x0 = xr + np.array([0.066, -0.136, 0.0, -0.447, -0.014, 0.107, 0.0, 0.123])  # the N = 1 run at t = 2.4 s
    exact = _sinusoid_n1("ipopt").solve(x0, t, horizon=1)
    assert exact.success, exact.status
    cert = exact.certificate
    assert cert is not None
    assert cert.v1 == pytest.approx(cert.bound, rel=1e-6)
    nm = _sinusoid_n1(solver)
    plan = None
    for _ in range(8):
        plan = nm.solve(x0, t, horizon=1, previous=plan)
        assert plan.success, plan.status
    assert plan is not None
    np.testing.assert_allclose(plan.u0, exact.u0, rtol=0, atol=1e-6)
    assert exact.multiplier > 0.0
    assert plan.multiplier == pytest.approx(exact.multiplier, rel=1e-4)


def test_sinusoid_n1_is_smooth_and_certified_with_every_solver() -> None:
    """The shipped sinusoid-with-gusts N = 1 run in the default mode (this project's degenerate
    horizon: the cost sees û₀ only through x̂₁'s velocity): input total variation ≤ 10 (issue 11),
    no command above its certificate, N stays 1, and the three solvers fly the same loop — rti and
    fastrti the same commands, both the TV and RMSE of ipopt (the exact NLP optimum every tick)."""
    run = next(r for r in SINUSOID.scenario.runs if r.label == "NMPC (N = 1)")
    assert run.stability is None
    assert SINUSOID.controller.stability == "discrete"
    out = {}
    for solver in ("rti", "fastrti", "ipopt"):
        c = dataclasses.replace(SINUSOID, controller=dataclasses.replace(SINUSOID.controller, solver=solver))
        tr = fly(c, run)  # fastrti's is test_scenarios' N = 1 run (the shipped solver)
        s = scenarios.summarize(tr)
        assert set(tr.horizon.tolist()) == {1}
        assert s["fallback_steps"] == 0
        assert s["certificate_model_violations"] == 0
        assert s["u_total_variation"] <= 10.0, solver
        out[solver] = (tr, s)
    (ta, sa), (tb, sb), (_, se) = out["rti"], out["fastrti"], out["ipopt"]
    np.testing.assert_allclose(tb.command, ta.command, rtol=0, atol=1e-5)
    for s in (sa, sb):
        # through the one loop (telemetry at 30 Hz, a sampled state up to 33 ms old) rti's TV is
        # 2.75 against ipopt's 2.91 (5.5 %; 5 % held in the old ideal loop), the RMSE within 0.2 %
        assert s["u_total_variation"] == pytest.approx(se["u_total_variation"], rel=0.08)
        assert s["rmse_pos_m"] == pytest.approx(se["rmse_pos_m"], rel=0.01)
