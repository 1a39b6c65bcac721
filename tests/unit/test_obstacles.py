"""Obstacle penalty (6) for spheres and vertical cylinders, and the clearance diagnostic."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.config import ObstacleConfig
from mavguide.control.obstacles import clearance, distance_sq, penalty

SETTINGS = settings(max_examples=50, deadline=None)
coord = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)
point = st.tuples(coord, coord, coord).map(np.array)

SPHERE = ObstacleConfig(shape="sphere", center_m=(1.0, -1.0, 2.0), safe_radius_m=0.25, weight=2000.0,
                        sharpness=5.0)  # the paper's section 5.3 values
POLE = ObstacleConfig(shape="cylinder", center_m=(-0.5, 0.5, 0.0), safe_radius_m=0.4, weight=300.0,
                      sharpness=2.0)


def paper_rho(p: np.ndarray, ob: ObstacleConfig) -> float:
    """λ / (1 + exp(−k·d)), d = r_s² − ‖p − p_o‖² (horizontal only for a cylinder), as printed in (6)."""
    c = np.asarray(ob.center_m)
    diff = p - c
    if ob.shape == "cylinder":
        diff = diff[:2]
    d = ob.safe_radius_m**2 - float(diff @ diff)
    return ob.weight / (1.0 + math.exp(-ob.sharpness * d))


@SETTINGS
@given(point)
def test_sphere_penalty_is_eq6(p: np.ndarray) -> None:
    assert penalty(p, [SPHERE]) == pytest.approx(paper_rho(p, SPHERE), rel=1e-12, abs=1e-12)


@SETTINGS
@given(point)
def test_cylinder_penalty_is_eq6_with_horizontal_distance(p: np.ndarray) -> None:
    assert penalty(p, [POLE]) == pytest.approx(paper_rho(p, POLE), rel=1e-12, abs=1e-12)
    lifted = p + np.array([0.0, 0.0, 17.0])  # a cylinder has no top
    assert penalty(lifted, [POLE]) == pytest.approx(penalty(p, [POLE]), rel=1e-14)


@SETTINGS
@given(point)
def test_penalties_sum_over_obstacles(p: np.ndarray) -> None:
    total = penalty(p, [SPHERE, POLE])
    assert total == pytest.approx(paper_rho(p, SPHERE) + paper_rho(p, POLE), rel=1e-12, abs=1e-12)


@SETTINGS
@given(point)
def test_casadi_penalty_equals_numpy(p: np.ndarray) -> None:
    sym = ca.SX.sym("p", 3)
    f = ca.Function("rho", [sym], [penalty(sym, [SPHERE, POLE], lib=ca)])
    assert float(f(p)) == pytest.approx(penalty(p, [SPHERE, POLE]), rel=1e-12, abs=1e-12)


def test_values_at_centre_boundary_and_far() -> None:
    centre = np.asarray(SPHERE.center_m)
    # at the centre d = r_s²: λ / (1 + e^{−k r_s²})
    assert penalty(centre, [SPHERE]) == pytest.approx(2000.0 / (1.0 + math.exp(-5.0 * 0.0625)))
    # on the safety sphere d = 0: exactly λ/2
    assert penalty(centre + np.array([0.0, 0.25, 0.0]), [SPHERE]) == pytest.approx(1000.0, rel=1e-12)
    # 2 m away: λ·e^{−k(4 − r_s²)} ≈ 5.4e-6, negligible against the tracking cost
    far = penalty(centre + np.array([2.0, 0.0, 0.0]), [SPHERE])
    assert far == pytest.approx(2000.0 / (1.0 + math.exp(5.0 * (4.0 - 0.0625))), rel=1e-6)
    assert far < 1e-5
    # very far: 0 and no overflow warning (exp(+5e6) would overflow in the printed form)
    with np.errstate(all="raise"):
        assert penalty(centre + np.array([1e3, 0.0, 0.0]), [SPHERE]) == pytest.approx(0.0, abs=1e-300)
    assert penalty(centre, []) == 0.0


def test_penalty_decreases_with_distance() -> None:
    centre = np.asarray(SPHERE.center_m)
    rs = [penalty(centre + np.array([r, 0.0, 0.0]), [SPHERE]) for r in np.linspace(0.0, 4.0, 81)]
    assert np.all(np.diff(rs[:41]) < 0.0)  # strictly, while representable (to 2 m)
    assert np.all(np.diff(rs) <= 0.0)
    assert rs[-1] < 1e-15 * SPHERE.weight


def test_moved_centre_overrides_config() -> None:
    moved = np.array([0.0, 0.0, 0.0])
    assert penalty(moved, [SPHERE], [moved]) == pytest.approx(paper_rho(np.asarray(SPHERE.center_m), SPHERE))


def test_distance_sq() -> None:
    p = np.array([2.0, 1.0, 5.0])
    assert distance_sq(p, SPHERE) == pytest.approx(1.0 + 4.0 + 9.0)
    assert distance_sq(p, POLE) == pytest.approx(2.5**2 + 0.5**2)


def test_clearance() -> None:
    p = np.array([1.0, -1.0, 3.0])  # 1 m above the sphere's centre, horizontally 2.1213 m from the pole
    assert clearance(p, [SPHERE]) == pytest.approx(1.0 - 0.25)
    assert clearance(p, [POLE]) == pytest.approx(math.hypot(1.5, 1.5) - 0.4)
    assert clearance(p, [SPHERE, POLE]) == pytest.approx(0.75)
    inside = np.asarray(SPHERE.center_m) + np.array([0.1, 0.0, 0.0])
    assert clearance(inside, [SPHERE]) == pytest.approx(0.1 - 0.25)  # negative inside r_s
    assert clearance(p, []) is None
