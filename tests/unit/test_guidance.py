"""The guidance step: NMPC with the h(x) fallback; the command is always finite and in the box.

Failing solves are produced for real, never by mocking the solver: a non-finite state, and
ipopt capped at a wall time (1e-7 s) far below one iteration.
"""

from __future__ import annotations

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
BASE = {"reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0}}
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
        # (7e) for the command actually sent, softened by the slack
        assert r.diag.contraction <= r.diag.slack + 1e-7 * (1.0 + abs(r.diag.lyapunov_rate))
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
    """Section 5.2's start (rest at the origin) on the nominal model: every NMPC step is used (no
    fallback), each command satisfies (7e) up to its slack, and the position error shrinks."""
    x, prev, t = np.zeros(8), None, 0.0
    errs = []
    for _ in range(150):
        r = NMPC.step(x, t, prev)
        assert not r.diag.fallback, r.diag.reason
        assert r.diag.contraction <= r.diag.slack + 1e-7
        xr, _ = NMPC.reference.at(t)
        errs.append(float(np.linalg.norm(x[:3] - xr[:3])))
        x = x + CFG.controller.dt_s * dynamics(x, r.command, CFG.model, np)
        prev, t = r.plan, t + CFG.controller.dt_s
    assert errs[0] == pytest.approx(math.hypot(0.5, 1.0))
    assert errs[-1] < 0.05 * errs[0]
