"""Reference augmentation (4) along every path family, checked against finite differences.

The module differentiates with CasADi AD; here, inside the tests only, the derivatives are
recomputed independently by 4th-order central differences of the position S(v_t·t) and of
the unwrapped ψ_r, so a wrong formula in (4) (or a wrong AD wiring) cannot pass.
"""

from __future__ import annotations

import math
import pickle

import casadi as ca
import numpy as np
import pytest

from mavguide.config import ReferenceConfig, from_dict
from mavguide.control.reference import (
    MIN_HORIZONTAL_SPEED_M_S,
    PathError,
    Reference,
    build_reference,
    derivative_bounds,
    polyline_pieces,
)
from mavguide.errors import MavguideError

SPLINE_WAYPOINTS = ((0.0, 0.0, 1.0), (2.0, 1.0, 1.5), (4.0, 0.0, 2.0), (6.0, -1.5, 1.5), (7.0, 0.5, 1.0))
# a line with 90-degree turns, left and right, and one climbing leg
POLYLINE_WAYPOINTS = ((0.0, 0.0, 1.0), (2.0, 0.0, 1.0), (2.0, 2.0, 1.0), (4.0, 2.0, 1.5), (4.0, 4.0, 1.5))

FAMILIES: dict[str, ReferenceConfig] = {
    # the paper's section 5.2 circle: x = ½cos θ, y = ½sin θ, z = 3 − 2cos θ, θ = πt/20
    "paper-3d-circle": ReferenceConfig(
        path="circle", center_m=(0.0, 0.0, 3.0), radius_m=(0.5, 0.5), z_cos_m=-2.0, speed=math.pi / 20
    ),
    "circle-phase": ReferenceConfig(path="circle", center_m=(1.0, -2.0, 1.0), radius_m=(1.5, 1.5),
                                    phase_rad=0.7, speed=0.4),
    "ellipse": ReferenceConfig(path="ellipse", center_m=(0.0, 1.0, 2.0), radius_m=(2.0, 0.7),
                               z_cos_m=0.5, phase_rad=-1.2, speed=0.35),
    # the paper's section 5.2 sinusoid: x = θ, y = sin θ, θ = 0.2t
    "paper-sinusoid": ReferenceConfig(path="sinusoid", start_m=(0.0, 0.0, 1.0), speed=0.2),
    "sinusoid-fast": ReferenceConfig(path="sinusoid", start_m=(1.0, 2.0, 1.5), amplitude_m=0.6,
                                     wavenumber=2.0, speed=0.5),
    # the paper's section 5.3 line: x = θ, y = −1
    "paper-line": ReferenceConfig(path="line", start_m=(0.0, -1.0, 1.0), direction=(1.0, 0.0, 0.0),
                                  speed=0.2),
    "line-oblique": ReferenceConfig(path="line", start_m=(1.0, 1.0, 1.0), direction=(-0.6, 0.8, 0.1),
                                    speed=0.5),
    "figure8": ReferenceConfig(path="figure8", center_m=(0.0, 0.0, 2.0), radius_m=(2.0, 1.5), speed=0.3),
    "helix": ReferenceConfig(path="helix", center_m=(0.0, 0.0, 1.0), radius_m=(1.0, 0.8), climb_m=0.2,
                             speed=0.5),
    "spline": ReferenceConfig(path="spline", waypoints_m=SPLINE_WAYPOINTS, speed=0.5),
    "polyline": ReferenceConfig(path="polyline", waypoints_m=POLYLINE_WAYPOINTS, corner_radius_m=0.4,
                                speed=0.5),
}

H = 1e-3  # finite-difference step in t (s)
STENCIL = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])


def _d1(f: np.ndarray) -> np.ndarray:
    """4th-order central first derivative from values at t + (−2..2)h, axis 1."""
    return (f[:, 0] - 8 * f[:, 1] + 8 * f[:, 3] - f[:, 4]) / (12 * H)


def _d2(f: np.ndarray) -> np.ndarray:
    """4th-order central second derivative, axis 1."""
    return (-f[:, 0] + 16 * f[:, 1] - 30 * f[:, 2] + 16 * f[:, 3] - f[:, 4]) / (12 * H * H)


def _knot_times(cfg: ReferenceConfig) -> np.ndarray:
    if cfg.path == "polyline":  # the joins of legs and arcs, where the curvature steps
        pieces = polyline_pieces(cfg.waypoints_m, cfg.corner_radius_m)
        return np.array([p[0] for p in pieces] + [pieces[-1][1]]) / cfg.speed
    if cfg.path != "spline":
        return np.zeros(0)
    pts = np.asarray(cfg.waypoints_m)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return s / cfg.speed


def _test_times(cfg: ReferenceConfig, n: int = 40) -> np.ndarray:
    """Times over two path periods (or past the spline's end), away from spline knots, where
    the third derivative jumps and a difference stencil straddling it would be inaccurate."""
    t_end = (2.0 * 2.0 * math.pi / cfg.speed if cfg.path not in ("spline", "polyline")
             else 1.3 * _knot_times(cfg)[-1])
    ts = np.linspace(0.123, t_end, n)
    knots = _knot_times(cfg)
    if knots.size:
        ts = ts[np.min(np.abs(ts[:, None] - knots[None, :]), axis=1) > 10 * H]
    return ts


def _stencil_sample(ref: Reference, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_r and η̈_r on every stencil point, shaped (len(ts), 5, ·); ψ unwrapped along time."""
    grid = (ts[:, None] + H * STENCIL[None, :]).ravel()  # strictly increasing
    x, acc = ref.sample(grid)
    return x.reshape(len(ts), 5, 8), acc.reshape(len(ts), 5, 4)


def _scale(*arrays: np.ndarray) -> float:
    return 1.0 + max(float(np.max(np.abs(a))) for a in arrays)


@pytest.fixture(scope="module", params=sorted(FAMILIES))
def family(request: pytest.FixtureRequest) -> tuple[str, ReferenceConfig, Reference]:
    name = request.param
    cfg = FAMILIES[name]
    return name, cfg, build_reference(cfg)


def test_every_family_is_covered() -> None:
    kinds = {cfg.path for cfg in FAMILIES.values()}
    assert kinds == {"circle", "ellipse", "sinusoid", "line", "figure8", "helix", "spline", "polyline"}


def test_kinematic_property_eta_dot_equals_r_vbr(family: tuple[str, ReferenceConfig, Reference]) -> None:
    """η̇_r = R(ψ_r)·v_br, with η̇_r = d/dt [S(v_t t), unwrap(ψ_r)] by central differences."""
    _, cfg, ref = family
    ts = _test_times(cfg)
    x, _ = _stencil_sample(ref, ts)
    mid = x[:, 2, :]
    psi, u_r, v_r, w_r, r_r = mid[:, 3], mid[:, 4], mid[:, 5], mid[:, 6], mid[:, 7]
    c, s = np.cos(psi), np.sin(psi)
    rv = np.stack([c * u_r - s * v_r, s * u_r + c * v_r, w_r, r_r], axis=1)
    eta_dot_fd = np.stack([_d1(x[:, :, k]) for k in range(4)], axis=1)
    tol = 1e-7 * _scale(eta_dot_fd)
    np.testing.assert_allclose(rv, eta_dot_fd, atol=tol, rtol=0)


def test_psi_u_w_from_independent_velocity(family: tuple[str, ReferenceConfig, Reference]) -> None:
    """ψ_r = atan2(ẏ_r, ẋ_r), u_r = ‖(ẋ_r, ẏ_r)‖, v_r = 0, w_r = ż_r (4) from differenced positions."""
    _, cfg, ref = family
    ts = _test_times(cfg)
    x, _ = _stencil_sample(ref, ts)
    vel = np.stack([_d1(x[:, :, k]) for k in range(3)], axis=1)
    mid = x[:, 2, :]
    tol = 1e-7 * _scale(vel)
    psi_fd = np.arctan2(vel[:, 1], vel[:, 0])
    np.testing.assert_allclose(np.remainder(mid[:, 3] - psi_fd + math.pi, 2 * math.pi) - math.pi, 0.0,
                               atol=1e-7 / float(np.min(np.hypot(vel[:, 0], vel[:, 1]))))
    np.testing.assert_allclose(mid[:, 4], np.hypot(vel[:, 0], vel[:, 1]), atol=tol, rtol=0)
    assert np.all(mid[:, 5] == 0.0)
    np.testing.assert_allclose(mid[:, 6], vel[:, 2], atol=tol, rtol=0)


def test_eta_ddot_is_derivative_of_eta_dot(family: tuple[str, ReferenceConfig, Reference]) -> None:
    """η̈_r = d/dt η̇_r = d/dt R(ψ_r)v_br, and its position part is the second derivative of S."""
    _, cfg, ref = family
    ts = _test_times(cfg)
    x, acc = _stencil_sample(ref, ts)
    psi, u_r, w_r, r_r = x[:, :, 3], x[:, :, 4], x[:, :, 6], x[:, :, 7]
    eta_dot = [np.cos(psi) * u_r, np.sin(psi) * u_r, w_r, r_r]  # v_r = 0
    dd = np.stack([_d1(e) for e in eta_dot], axis=1)
    pos_dd = np.stack([_d2(x[:, :, k]) for k in range(3)], axis=1)
    mid = acc[:, 2, :]
    np.testing.assert_allclose(mid, dd, atol=1e-6 * _scale(dd), rtol=0)
    np.testing.assert_allclose(mid[:, :3], pos_dd, atol=1e-5 * _scale(pos_dd), rtol=0)


def test_paper_circle_closed_form() -> None:
    """x_r = ½cos θ, y_r = ½sin θ, z_r = 3 − 2cos θ, θ = πt/20 -> (4) by hand."""
    ref = build_reference(FAMILIES["paper-3d-circle"])
    v = math.pi / 20
    for t in (0.0, 3.7, 12.0, 31.0):
        th = v * t
        xr, acc = ref.at(t)
        expected = [0.5 * math.cos(th), 0.5 * math.sin(th), 3 - 2 * math.cos(th), 0.0, 0.5 * v, 0.0,
                    2 * v * math.sin(th), v]
        np.testing.assert_allclose(np.delete(xr, 3), np.delete(expected, 3), atol=1e-12)
        assert math.remainder(xr[3] - (th + math.pi / 2), 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(
            acc, [-0.5 * v * v * math.cos(th), -0.5 * v * v * math.sin(th), 2 * v * v * math.cos(th), 0.0],
            atol=1e-12,
        )


def test_paper_sinusoid_closed_form() -> None:
    """x = θ, y = sin θ, θ = 0.2t: ψ_r = atan(cos θ), r_r = −v sin θ / (1 + cos²θ)."""
    ref = build_reference(FAMILIES["paper-sinusoid"])
    v = 0.2
    for t in (0.0, 4.0, 9.5, 20.0):
        th = v * t
        xr, _ = ref.at(t)
        assert xr[3] == pytest.approx(math.atan(math.cos(th)), abs=1e-12)
        assert xr[4] == pytest.approx(v * math.sqrt(1 + math.cos(th) ** 2), abs=1e-12)
        assert xr[7] == pytest.approx(-v * math.sin(th) / (1 + math.cos(th) ** 2), abs=1e-12)


def test_offset_translates_position_only() -> None:
    ref = build_reference(FAMILIES["helix"])
    off = np.array([1.5, -2.0, 0.25])
    x0, a0 = ref.at(3.3)
    x1, a1 = ref.at(3.3, off)
    np.testing.assert_allclose(x1[:3], x0[:3] + off, atol=1e-12)
    np.testing.assert_allclose(x1[3:], x0[3:], atol=1e-12)
    np.testing.assert_allclose(a1, a0, atol=1e-12)
    np.testing.assert_allclose(ref.position(3.3), x0[:3], atol=1e-12)


def test_at_and_sample_agree(family: tuple[str, ReferenceConfig, Reference]) -> None:
    _, cfg, ref = family
    ts = _test_times(cfg, 7)
    xs, accs = ref.sample(ts)
    for k, t in enumerate(ts):
        xr, acc = ref.at(float(t))
        assert -math.pi <= xr[3] <= math.pi
        np.testing.assert_allclose(np.delete(xs[k], 3), np.delete(xr, 3), atol=1e-12)
        assert math.remainder(xs[k, 3] - xr[3], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(accs[k], acc, atol=1e-12)


def test_at_is_the_reference_function_bit_for_bit(family: tuple[str, ReferenceConfig, Reference]) -> None:
    """:meth:`Reference.at` (CasADi's buffered evaluation, outputs scattered from their nonzeros)
    gives exactly the numbers of the Function's own call, with offsets and timing laws, also on
    paths whose v_r / w_r are structural zeros, and fresh arrays each time."""
    _, _, ref = family
    rng = np.random.default_rng(5)
    first, _ = ref.at(1.0)
    for _ in range(50):
        t, speed, phase = rng.uniform(-5.0, 60.0), rng.uniform(0.1, 3.0), rng.uniform(-2.0, 2.0)
        off = rng.normal(size=3)
        xr, acc = ref.at(t, off, timing=(speed, phase))
        want_xr, want_acc = ref.function.call([t, ca.DM(off), speed, phase])
        assert np.array_equal(xr, np.array(want_xr.elements()))
        assert np.array_equal(acc, np.array(want_acc.elements()))
    at_1 = ref.function.call([1.0, ca.DM.zeros(3), *ref.timing])[0]
    assert np.array_equal(first, np.array(at_1.elements()))  # not overwritten by the later calls
    assert np.array_equal(pickle.loads(pickle.dumps(ref)).at(1.0)[0], first)  # it pickles, as before


def test_positions_are_the_mapped_function_bit_for_bit(
        family: tuple[str, ReferenceConfig, Reference]) -> None:
    """:meth:`Reference.positions` (the mapped Function's buffered evaluation, outputs scattered
    from their nonzeros) gives exactly the numbers of calling the mapped Function, under timing
    laws, for the look ahead's 41 points and other counts, in fresh arrays; it pickles."""
    _, _, ref = family
    pos_fn = ref._pos_timed  # (t, speed, phase) -> S(speed·t + phase)
    rng = np.random.default_rng(9)
    first = ref.positions(np.linspace(0.0, 3.0, 41))
    for n in (41, 41, 7, 1):
        ts, speed, phase = rng.uniform(-5.0, 60.0, n), rng.uniform(0.1, 3.0), rng.uniform(-2.0, 2.0)
        want = np.asarray(pos_fn.map(n)(ts.reshape(1, n), np.full((1, n), speed), np.full((1, n), phase)),
                          dtype=float).T
        assert np.array_equal(ref.positions(ts, timing=(speed, phase)), want)
    assert np.array_equal(first, np.asarray(pos_fn.map(41)(np.linspace(0.0, 3.0, 41).reshape(1, 41),
                                                          np.full((1, 41), ref.timing[0]),
                                                          np.zeros((1, 41))), dtype=float).T)
    assert np.array_equal(ref.positions(np.linspace(0.0, 3.0, 41)), first)  # not overwritten
    assert np.array_equal(pickle.loads(pickle.dumps(ref)).positions(np.linspace(0.0, 3.0, 41)), first)


def test_sample_psi_is_unwrapped_over_several_turns() -> None:
    """On a circle ψ_r = θ + φ + π/2, so sample() must return ψ(t) − ψ(0) = v_t·t exactly, over 3 turns."""
    cfg = ReferenceConfig(path="circle", radius_m=(1.0, 1.0), speed=1.0, phase_rad=0.3)
    ref = build_reference(cfg)
    ts = np.linspace(0.0, 6 * math.pi, 2001)
    x, _ = ref.sample(ts)
    np.testing.assert_allclose(x[:, 3] - x[0, 3], ts, atol=1e-9)
    assert np.max(np.abs(np.diff(x[:, 3]))) < 0.02
    # the single-point form stays wrapped
    psis = [ref.at(float(t))[0][3] for t in ts[::50]]
    assert all(-math.pi <= p <= math.pi for p in psis)


def test_sample_psi_matches_integrated_yaw_rate() -> None:
    """The figure-eight turns both ways (r_r changes sign): the unwrapped ψ_r must stay continuous
    and equal ψ_r(0) + ∫ r_r dt (trapezoid rule, 10 ms) over 60 s."""
    ref = build_reference(FAMILIES["figure8"])
    ts = np.linspace(0.0, 60.0, 6001)
    x, _ = ref.sample(ts)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (x[1:, 7] + x[:-1, 7]) * np.diff(ts))])
    np.testing.assert_allclose(x[:, 3] - x[0, 3], integral, atol=1e-4)
    assert np.max(np.abs(np.diff(x[:, 3]))) < 0.05


def test_spline_passes_through_waypoints_and_is_c2() -> None:
    cfg = FAMILIES["spline"]
    ref = build_reference(cfg)
    knots = _knot_times(cfg)
    for t, wp in zip(knots, SPLINE_WAYPOINTS, strict=True):
        np.testing.assert_allclose(ref.position(float(t)), wp, atol=1e-12)
    for t in knots:  # velocity and acceleration continuous across the knots (and the ends)
        xl, al = ref.at(float(t) - 1e-7)
        xr, ar = ref.at(float(t) + 1e-7)
        np.testing.assert_allclose(xl[[0, 1, 2, 4, 6]], xr[[0, 1, 2, 4, 6]], atol=1e-6)
        np.testing.assert_allclose(al[:3], ar[:3], atol=1e-5)


def test_spline_natural_end_conditions() -> None:
    """Natural spline: zero second derivative at both ends, straight continuation outside."""
    cfg = FAMILIES["spline"]
    ref = build_reference(cfg)
    knots = _knot_times(cfg)
    for t in (knots[0] + 1e-9, knots[-1] - 1e-9, knots[-1] + 5.0, -3.0):
        _, acc = ref.at(float(t))
        np.testing.assert_allclose(acc[:3], 0.0, atol=1e-6)


def test_validate_accepts_every_family(family: tuple[str, ReferenceConfig, Reference]) -> None:
    _, _, ref = family
    ref.validate(60.0)


def test_validate_rejects_vertical_line() -> None:
    cfg = ReferenceConfig(path="line", direction=(0.0, 0.0, 1.0), speed=0.5)
    with pytest.raises(PathError, match="horizontal speed") as exc:
        build_reference(cfg).validate(10.0)
    assert exc.value.key == "direction"
    assert f"{MIN_HORIZONTAL_SPEED_M_S:g}" in str(exc.value)


def test_validate_rejects_nearly_vertical_line() -> None:
    cfg = ReferenceConfig(path="line", direction=(1e-4, 0.0, 1.0), speed=1.0)
    with pytest.raises(PathError) as exc:
        build_reference(cfg).validate(10.0)
    assert exc.value.key == "direction"


def test_validate_rejects_vanishing_helix() -> None:
    cfg = ReferenceConfig(path="helix", radius_m=(1e-5, 1e-5), climb_m=0.3, speed=0.5)
    with pytest.raises(PathError) as exc:
        build_reference(cfg).validate(10.0)
    assert exc.value.key == "radius_m"


def test_validate_rejects_unbounded_path() -> None:
    cfg = ReferenceConfig(path="line", direction=(1e5, 0.0, 0.0), speed=50.0)
    with pytest.raises(PathError, match="unbounded") as exc:
        build_reference(cfg).validate(10.0)
    assert exc.value.key == "direction"


def test_spline_rejects_repeated_waypoint() -> None:
    cfg = ReferenceConfig(path="spline", waypoints_m=((0, 0, 1), (0, 0, 1), (1, 0, 1)))
    with pytest.raises(PathError) as exc:
        build_reference(cfg)
    assert exc.value.key == "waypoints_m"


def test_derivative_bounds_paper_circle() -> None:
    """η̄₁ = max‖η̇_r‖∞ and η̄₂ = max‖η̈_r‖∞ for the paper's circle, by hand: ż_r = 2v sin θ is the
    largest rate (2v > v = r_r > ½v); the largest acceleration is |z̈_r| = 2v²."""
    ref = build_reference(FAMILIES["paper-3d-circle"])
    v = math.pi / 20
    e1, e2 = derivative_bounds(ref, 40.0)
    assert e1 == pytest.approx(2 * v, rel=1e-6)
    assert e2 == pytest.approx(2 * v * v, rel=1e-6)


def test_path_error_is_a_mavguide_error() -> None:
    assert issubclass(PathError, MavguideError)
    assert issubclass(PathError, ValueError)


def test_polyline_rounds_each_corner_with_a_tangent_arc() -> None:
    """Unit path speed (θ = arc length), heading continuous across every join, the yaw rate
    ±v/R on the arcs and 0 on the legs, and each corner passed at R·(1/cos(β/2) − 1) from it."""
    cfg = FAMILIES["polyline"]
    ref = build_reference(cfg)
    r, v = cfg.corner_radius_m, cfg.speed
    pieces = polyline_pieces(cfg.waypoints_m, r)
    assert [p[4].size > 0 for p in pieces] == [False, True, False, True, False, True, False]
    for s0, s1, a, b, c in pieces:
        mid, _ = ref.at(0.5 * (s0 + s1) / v)
        assert math.hypot(mid[4], mid[6]) == pytest.approx(v, rel=1e-9)  # |Ṡ| = v_t (u_r, w_r)
        if c.size == 0:
            assert mid[7] == pytest.approx(0.0, abs=1e-9)
        elif a[2] == 0.0 and b[2] == 0.0:  # the level turns: r_r = ±v/R
            assert abs(mid[7]) == pytest.approx(v / r, rel=1e-6)
        for s in (s0, s1):
            before, _ = ref.at((s - 1e-7) / v)
            after, _ = ref.at((s + 1e-7) / v)
            assert np.linalg.norm(after[0:3] - before[0:3]) < 1e-6
            assert abs(math.remainder(after[3] - before[3], 2 * math.pi)) < 1e-5
    ts = np.linspace(0.0, pieces[-1][1] / v, 20001)
    pos = ref.sample(ts)[0][:, 0:3]
    for corner in np.asarray(cfg.waypoints_m)[1:-1]:  # each turn is 90 degrees here (β = π/2)
        d = float(np.min(np.linalg.norm(pos - corner, axis=1)))
        assert d == pytest.approx(r * (1.0 / math.cos(math.pi / 4) - 1.0), abs=1e-3)


def test_polyline_refuses_arcs_that_do_not_fit() -> None:
    with pytest.raises(PathError, match=r"need 2\.4 m of leg 1") as exc:
        polyline_pieces(POLYLINE_WAYPOINTS, 1.2)  # 2 x 1.2 m of a 2 m leg
    assert exc.value.key == "corner_radius_m"


def test_positions_are_the_sampled_reference_positions() -> None:
    """Reference.positions: S(θ) of :meth:`Reference.sample` without its derivatives, under the
    configured and another timing law."""
    ref = build_reference(from_dict({"reference": {"path": "figure8", "center_m": [0.5, -0.2, 1.5],
                                                    "radius_m": [1.5, 1.0], "speed": 0.2}}).reference)
    ts = np.linspace(0.0, 30.0, 41)
    for timing in (None, (0.35, 0.7)):
        np.testing.assert_allclose(ref.positions(ts, timing=timing), ref.sample(ts, timing=timing)[0][:, 0:3],
                                   rtol=0.0, atol=1e-12)
