"""Geofence shapes in the penalty (6): polygonal prisms and inclusion zones (their smooth distance)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from mavguide.config import ConfigError, ObstacleConfig, from_dict
from mavguide.control.obstacles import CORNER_M, clearance, penalty, signed_distance

SQUARE = ObstacleConfig(shape="polygon", center_m=(10.0, 5.0, 0.0), safe_radius_m=0.5, weight=1000.0,
                        sharpness=4.0, vertices_m=((-2.0, -1.0), (2.0, -1.0), (2.0, 1.0), (-2.0, 1.0)))
TRIANGLE = ObstacleConfig(shape="polygon", center_m=(0.0, 0.0, 0.0), safe_radius_m=0.3, weight=1.0,
                          sharpness=2.0, vertices_m=((0.0, 0.0), (0.0, 3.0), (4.0, 0.0)))  # clockwise
RING = ObstacleConfig(shape="cylinder", center_m=(0.0, 0.0, 0.0), safe_radius_m=1.0, weight=500.0,
                      sharpness=3.0, inclusion=True, radius_m=20.0)


def _exact(q: np.ndarray, ob: ObstacleConfig) -> float:
    """The exact signed distance (negative inside) of a convex polygon, by its sides and vertices."""
    v = np.asarray(ob.vertices_m) + np.asarray(ob.center_m[:2])
    inside = True
    best = math.inf
    n = len(v)
    sign = None
    for i in range(n):
        a, b = v[i], v[(i + 1) % n]
        ab, aq = b - a, q - a
        t = min(max(float(aq @ ab) / float(ab @ ab), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(q - (a + t * ab))))
        cross = ab[0] * aq[1] - ab[1] * aq[0]
        if sign is None:
            sign = cross >= 0
        elif (cross >= 0) != sign:
            inside = False
    return -best if inside else best


@pytest.mark.parametrize("ob", [SQUARE, TRIANGLE], ids=["ccw-rectangle", "cw-triangle"])
def test_polygon_distance_is_conservative_and_close(ob: ObstacleConfig) -> None:
    """σ ≤ the exact signed distance everywhere (never farther than the truth: outside near a
    vertex the half-planes underestimate it), within log(m)/β = CORNER_M of it inside, and the
    penalty is 0.5 λ on the safety boundary's straight parts."""
    rng = np.random.default_rng(1)
    c = np.asarray(ob.center_m[:2])
    worst_gap = 0.0
    for _ in range(3000):
        q = c + rng.uniform(-8.0, 8.0, 2)
        s = float(signed_distance(np.array([*q, 3.0]), ob))
        exact = _exact(q, ob)
        assert s <= exact + 1e-9
        if exact <= 0.0:  # inside: the half-plane maximum is the exact distance there
            worst_gap = max(worst_gap, exact - s)
    assert worst_gap <= CORNER_M + 1e-9
    n = len(ob.vertices_m)
    # the middle of the first side, pushed out by r_s + the corner allowance: half the weight
    a, b = (np.asarray(ob.vertices_m[i]) + c for i in (0, 1 % n))
    mid = 0.5 * (a + b)
    inward = np.asarray(ob.center_m[:2]) + np.mean(ob.vertices_m, axis=0) - mid
    out = mid - inward / np.linalg.norm(inward) * (ob.safe_radius_m + CORNER_M)
    assert penalty(np.array([*out, 0.0]), [ob]) == pytest.approx(0.5 * ob.weight, rel=0.02)


def test_polygon_penalty_saturates_inside_vanishes_far_and_is_smooth() -> None:
    inside = penalty(np.array([10.0, 5.0, 1.0]), [SQUARE])
    nearer = penalty(np.array([10.0, 5.2, 1.0]), [SQUARE])
    far = penalty(np.array([30.0, 5.0, 1.0]), [SQUARE])
    assert 0.99 * SQUARE.weight < inside < SQUARE.weight  # σ(k·d), d = r_s² + 1 m² at 1 m inside
    assert nearer < inside  # 0.8 m from a side instead of 1 m: less deep
    assert far < 1e-12 * SQUARE.weight
    # CasADi and numpy agree; the gradient is finite and continuous across a corner's diagonal
    sym = ca.SX.sym("p", 3)
    f = ca.Function("rho", [sym], [penalty(sym, [SQUARE], lib=ca)])
    g = ca.Function("g", [sym], [ca.gradient(penalty(sym, [SQUARE], lib=ca), sym)])
    corner = np.array([12.0, 6.0, 0.0])
    for d in np.linspace(0.1, 1.5, 15):
        q = corner + d * np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
        assert float(f(q)) == pytest.approx(penalty(q, [SQUARE]), rel=1e-10, abs=1e-12)
        for e in (1e-4, -1e-4):
            a = np.asarray(g(q + np.array([e, -e, 0.0]))).ravel()
            b = np.asarray(g(q)).ravel()
            assert np.all(np.isfinite(a))
            assert np.linalg.norm(a - b) <= 1e-2 * (1.0 + np.linalg.norm(b))


def test_inclusion_cylinder_is_a_soft_boundary() -> None:
    centre = np.zeros(3)
    assert penalty(centre, [RING]) < 1e-6  # deep inside: free
    at_margin = np.array([RING.radius_m - RING.safe_radius_m, 0.0, 0.0])
    assert penalty(at_margin, [RING]) == pytest.approx(0.5 * RING.weight, rel=0.01)
    outside = np.array([RING.radius_m + 2.0, 0.0, 0.0])
    assert penalty(outside, [RING]) == pytest.approx(RING.weight, rel=1e-6)
    assert clearance(at_margin, [RING]) == pytest.approx(0.0, abs=1e-3)
    assert clearance(centre, [RING]) == pytest.approx(RING.radius_m - RING.safe_radius_m, abs=0.03)


def test_inclusion_polygon_penalises_leaving() -> None:
    keep_in = ObstacleConfig(shape="polygon", center_m=(0.0, 0.0, 0.0), safe_radius_m=1.0, weight=10.0,
                             sharpness=2.0, inclusion=True,
                             vertices_m=((-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)))
    assert penalty(np.zeros(3), [keep_in]) < 1e-6
    assert penalty(np.array([12.0, 0.0, 0.0]), [keep_in]) == pytest.approx(10.0, rel=1e-3)
    assert clearance(np.array([8.0, 0.0, 0.0]), [keep_in]) == pytest.approx(1.0, abs=0.06)


def test_config_checks_polygons_and_inclusions() -> None:
    ok = from_dict({"obstacles": [{"shape": "polygon", "center_m": [0, 0, 0],
                                   "vertices_m": [[0, 0], [1, 0], [0, 1]]}]})
    assert ok.obstacles[0].shape == "polygon"
    bad = [
        ({"shape": "polygon", "center_m": [0, 0, 0], "vertices_m": [[0, 0], [1, 0]]}, "at least 3"),
        ({"shape": "polygon", "center_m": [0, 0, 0],
          "vertices_m": [[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]]}, "not convex"),
        ({"shape": "sphere", "center_m": [0, 0, 0], "vertices_m": [[0, 0], [1, 0], [0, 1]]},
         "only a polygon"),
        ({"shape": "sphere", "center_m": [0, 0, 0], "inclusion": True}, "sphere cannot"),
        ({"shape": "cylinder", "center_m": [0, 0, 0], "inclusion": True, "radius_m": 0.1}, "radius_m"),
    ]
    for ob, why in bad:
        with pytest.raises(ConfigError, match=why):
            from_dict({"obstacles": [ob]})
