"""The backstepping law of section 4: (16), (19), (7e) and Theorem 4.3, against theory.

V is re-implemented here from (9), (11), (14) and differentiated numerically along the exact
dynamics f(x, u) of (3) and the reference's own time dependence (finite differences are used
in the tests only), so V̇ from the module cannot agree by construction.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mavguide.config import ReferenceConfig
from mavguide.control import backstepping as bs
from mavguide.control.model import ModelParams, dynamics, rotation, step_np
from mavguide.control.reference import Reference, build_reference

SETTINGS = settings(max_examples=50, deadline=None)
A1, A2 = 0.45, 1.0  # section 5.1
MODEL = ModelParams(gain=(1.0, 1.0, 1.227, 1.0), tau_s=(0.5, 0.5, 0.337, 0.2))

REFS: list[Reference] = [
    build_reference(ReferenceConfig(path="circle", center_m=(0.0, 0.0, 3.0), radius_m=(0.5, 0.5),
                                    z_cos_m=-2.0, speed=math.pi / 20)),
    build_reference(ReferenceConfig(path="sinusoid", start_m=(0.0, 0.0, 1.0), speed=0.2)),
    build_reference(ReferenceConfig(path="figure8", center_m=(0.0, 0.0, 2.0), radius_m=(2.0, 1.5),
                                    speed=0.4)),
    build_reference(ReferenceConfig(path="helix", radius_m=(1.0, 0.8), climb_m=0.2, speed=0.6)),
]

small = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)
perturbation = st.lists(small, min_size=8, max_size=8).map(np.array)
yaw_offset = st.floats(min_value=-3.0, max_value=3.0)
times = st.floats(min_value=0.0, max_value=60.0)
ref_index = st.integers(min_value=0, max_value=len(REFS) - 1)
commands = st.lists(st.floats(min_value=-3.0, max_value=3.0), min_size=4, max_size=4).map(np.array)
alphas = st.tuples(st.floats(min_value=0.05, max_value=3.0), st.floats(min_value=0.05, max_value=3.0))


def _wrap(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


def _state(ref: Reference, t: float, dx: np.ndarray, dpsi: float, turns: int = 0) -> np.ndarray:
    xr, _ = ref.at(t)
    x = xr + dx
    x[3] = xr[3] + dpsi + 2.0 * math.pi * turns
    return x


def v_paper(x: np.ndarray, ref: Reference, t: float, a1: float) -> float:
    """V (14) from (9) and (11), written here independently of the module."""
    xr, _ = ref.at(t)
    z1 = xr[:4] - x[:4]
    z1[3] = _wrap(z1[3])
    eta_r_dot = rotation(xr[3], np) @ xr[4:]
    eta_dot = rotation(x[3], np) @ x[4:]
    z2 = eta_r_dot - eta_dot + a1 * z1
    return 0.5 * float(z1 @ z1) + 0.5 * float(z2 @ z2)


def vdot_numeric(x: np.ndarray, u: np.ndarray, ref: Reference, t: float, a1: float) -> float:
    """d/ds V(x + s·f(x, u), t + s) at s = 0 by a 4th-order central difference (h = 1e-3 s)."""
    f = dynamics(x, u, MODEL, np)
    h = 1e-3
    g = [v_paper(x + k * h * f, ref, t + k * h, a1) for k in (-2, -1, 1, 2)]
    return (g[0] - 8 * g[1] + 8 * g[2] - g[3]) / (12 * h)


def _away_from_yaw_cut(x: np.ndarray, ref: Reference, t: float) -> bool:
    """z₁'s yaw is wrapped, so V has a cut at |ψ_r − ψ| = π; differentiate away from it."""
    xr, _ = ref.at(t)
    return abs(_wrap(xr[3] - x[3])) < math.pi - 0.1


# ----------------------------------------------------------------------------- (16), (19), (7e)


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset, alphas)
def test_h_gives_paper_decay_16(
    k: int, t: float, dx: np.ndarray, dpsi: float, a: tuple[float, float]
) -> None:
    """V̇(x, h(x)) = −α₁‖z₁‖² − α₂‖z₂‖², by the module's (19) and by differentiating V."""
    a1, a2 = a
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    assume(_away_from_yaw_cut(x, ref, t))
    xr, acc = ref.at(t)
    z1, z2, _ = bs.errors(x, xr, acc, a1, a2)
    u = bs.h(x, xr, acc, MODEL, a1, a2)
    target = -a1 * float(z1 @ z1) - a2 * float(z2 @ z2)
    scale = 1.0 + abs(target)
    assert bs.lyapunov_rate(x, u, xr, acc, MODEL, a1, a2) == pytest.approx(target, abs=1e-9 * scale)
    assert vdot_numeric(x, u, ref, t, a1) == pytest.approx(target, abs=1e-6 * scale)


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset, commands)
def test_lyapunov_rate_19_is_true_derivative(
    k: int, t: float, dx: np.ndarray, dpsi: float, u: np.ndarray
) -> None:
    """(19) equals the time derivative of V along f(x, u) for an arbitrary input u."""
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    assume(_away_from_yaw_cut(x, ref, t))
    xr, acc = ref.at(t)
    rate = bs.lyapunov_rate(x, u, xr, acc, MODEL, A1, A2)
    num = vdot_numeric(x, u, ref, t, A1)
    assert rate == pytest.approx(num, abs=1e-6 * (1.0 + abs(num)))


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset, alphas)
def test_contraction_zero_at_h(k: int, t: float, dx: np.ndarray, dpsi: float, a: tuple[float, float]) -> None:
    a1, a2 = a
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    xr, acc = ref.at(t)
    u = bs.h(x, xr, acc, MODEL, a1, a2)
    _, z2, mu = bs.errors(x, xr, acc, a1, a2)
    scale = 1.0 + float(np.linalg.norm(z2) * np.linalg.norm(mu))
    assert bs.contraction(x, u, xr, acc, MODEL, a1, a2) == pytest.approx(0.0, abs=1e-12 * scale)


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset, commands, commands)
def test_contraction_is_rate_difference_and_linear(
    k: int, t: float, dx: np.ndarray, dpsi: float, u: np.ndarray, w: np.ndarray
) -> None:
    """(7e) left side = V̇(x, u) − V̇(x, h(x)), affine in u."""
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    xr, acc = ref.at(t)
    hx = bs.h(x, xr, acc, MODEL, A1, A2)

    def c(v: np.ndarray) -> float:
        return float(bs.contraction(x, v, xr, acc, MODEL, A1, A2))

    diff = bs.lyapunov_rate(x, u, xr, acc, MODEL, A1, A2) - bs.lyapunov_rate(x, hx, xr, acc, MODEL, A1, A2)
    scale = 1.0 + abs(c(u)) + abs(c(w))
    assert c(u) == pytest.approx(diff, abs=1e-9 * scale)
    assert c(0.5 * (u + w)) == pytest.approx(0.5 * (c(u) + c(w)), abs=1e-9 * scale)


# ----------------------------------------------------------------------------- formulas


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset)
def test_h_matches_matrix_form_17_18(k: int, t: float, dx: np.ndarray, dpsi: float) -> None:
    """h = −F⁻¹S v_b + F⁻¹Rᵀ(ψ)μ with μ = η̈_r − Ṙ(ψ)v_b + (α₁+α₂)z₂ + (1−α₁²)z₁, by matrices."""
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    xr, acc = ref.at(t)
    psi, vb = x[3], x[4:]
    z1 = xr[:4] - x[:4]
    z1[3] = _wrap(z1[3])
    z2 = rotation(xr[3], np) @ xr[4:] - rotation(psi, np) @ vb + A1 * z1
    r_dot = vb[3] * np.array([[-math.sin(psi), -math.cos(psi), 0, 0], [math.cos(psi), -math.sin(psi), 0, 0],
                              [0, 0, 0, 0], [0, 0, 0, 0]])
    mu = acc - r_dot @ vb + (A1 + A2) * z2 + (1 - A1**2) * z1
    s, f = np.diag(MODEL.s_diag), np.diag(MODEL.f_diag)
    expected = -np.linalg.inv(f) @ s @ vb + np.linalg.inv(f) @ rotation(psi, np).T @ mu
    np.testing.assert_allclose(bs.h(x, xr, acc, MODEL, A1, A2), expected, rtol=1e-10, atol=1e-10)
    bz1, bz2, bmu = bs.errors(x, xr, acc, A1, A2)
    np.testing.assert_allclose(bz1, z1, atol=1e-12)
    np.testing.assert_allclose(bz2, z2, atol=1e-12)
    np.testing.assert_allclose(bmu, mu, atol=1e-10)
    assert bs.lyapunov(x, xr, acc, A1, A2) == pytest.approx(v_paper(x, ref, t, A1), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("turns", [-3, -1, 1, 4])
def test_yaw_error_is_wrapped(turns: int) -> None:
    """A yaw that differs from ψ_r by whole turns gives the same z₁, h and V (no 2π windup)."""
    ref = REFS[0]
    dx = np.array([0.1, -0.2, 0.3, 0.0, 0.1, 0.0, -0.1, 0.05])
    x0 = _state(ref, 5.0, dx, 0.4)
    xk = _state(ref, 5.0, dx, 0.4, turns)
    xr, acc = ref.at(5.0)
    z1, _, _ = bs.errors(xk, xr, acc, A1, A2)
    assert z1[3] == pytest.approx(-0.4, abs=1e-12)
    np.testing.assert_allclose(bs.h(xk, xr, acc, MODEL, A1, A2), bs.h(x0, xr, acc, MODEL, A1, A2), atol=1e-12)
    assert bs.lyapunov(xk, xr, acc, A1, A2) == pytest.approx(bs.lyapunov(x0, xr, acc, A1, A2), abs=1e-12)


def test_on_reference_h_is_feedforward() -> None:
    """On the reference z₁ = z₂ = 0: h(x_r) = F⁻¹(−S v_br + Rᵀ(ψ_r)(η̈_r − Ṙ(ψ_r)v_br)) and V = 0."""
    ref = REFS[1]
    xr, acc = ref.at(7.0)
    assert bs.lyapunov(xr, xr, acc, A1, A2) == pytest.approx(0.0, abs=1e-20)
    hx = bs.h(xr, xr, acc, MODEL, A1, A2)
    # keeping the reference means v̇_b = v̇_br = Rᵀ(η̈_r − Ṙ v_br), i.e. S v_br + F h
    psi, vb = xr[3], xr[4:]
    rdot_vb = vb[3] * np.array([-math.sin(psi) * vb[0] - math.cos(psi) * vb[1],
                                math.cos(psi) * vb[0] - math.sin(psi) * vb[1], 0.0, 0.0])
    vb_dot = rotation(psi, np).T @ (acc - rdot_vb)
    np.testing.assert_allclose(MODEL.s_diag * vb + MODEL.f_diag * hx, vb_dot, atol=1e-12)


def test_closed_loop_h_decays_exponentially() -> None:
    """Under h(x) on the exact model V(t) ≤ V(0)·exp(−2·min(α₁, α₂)·t) (from (16), V̇ ≤ −2 min α V),
    integrated with RK4 at 1 ms (the input is re-evaluated every step)."""
    ref = REFS[0]
    x = _state(ref, 0.0, np.array([0.8, -0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.6)
    dt, n = 1e-3, 5000
    ts = dt * np.arange(n + 1)
    xrs, accs = ref.sample(ts)
    vs = [bs.lyapunov(x, xrs[0], accs[0], A1, A2)]
    for i in range(n):
        x = step_np(x, bs.h(x, xrs[i], accs[i], MODEL, A1, A2), MODEL, dt, "rk4")
        vs.append(bs.lyapunov(x, xrs[i + 1], accs[i + 1], A1, A2))
    v0, t = vs[0], ts[-1]
    decay = 2.0 * min(A1, A2)
    assert np.all(np.diff(vs) < 0.0)
    assert vs[-1] <= v0 * math.exp(-decay * t) * (1.0 + 1e-3)


# ----------------------------------------------------------------------------- Theorem 4.3


def test_feasibility_bound_hand_value() -> None:
    """K = 1, τ = 0.5 (f̄ = τ/K = 0.5, s̄ = 1/τ = 2), α = (0.5, 1), reference x_r moving east at 1 m/s,
    vehicle at rest on it: z₁ = 0, z₂ = (1, 0, 0, 0), η̄₁ = 1, η̄₂ = 0 -> r₀ = 1,
    l = η̄₁ + (1 + α₁)r₀ = 2.5, m = (α₁ + α₂ + |1 − α₁²|)r₀ = 0.5 + 1 + 0.75 = 2.25,
    bound = √2·0.5·(2·2.5 + 0 + 2√2·6.25 + 2.25) = 7.25/√2 + 12.5 ≈ 17.6265;
    the paper's l = 1 + 1 + 0 = 2, m = 1.5 would give √2·0.5·(4 + 2√2·4 + 1.5) = 8 + 2.75√2 ≈ 11.889;
    h(x₀) = F⁻¹Rᵀμ with μ = 1.5·z₂ -> (0.75, 0, 0, 0)."""
    params = ModelParams(gain=(1.0, 1.0, 1.0, 1.0), tau_s=(0.5, 0.5, 0.5, 0.5))
    xr = np.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    rep = bs.feasibility_bound(x0, xr, np.zeros(4), params, 0.5, 1.0, 1.0, 1.0, 0.0)
    assert rep.r0 == pytest.approx(1.0)
    assert rep.l == pytest.approx(2.5)
    assert rep.m == pytest.approx(2.25)
    assert rep.bound == pytest.approx(7.25 / math.sqrt(2.0) + 12.5, rel=1e-12)
    assert rep.bound == pytest.approx(17.6265242, rel=1e-8)
    assert rep.paper_bound == pytest.approx(8.0 + 2.75 * math.sqrt(2.0), rel=1e-12)
    assert rep.h0_inf == pytest.approx(0.75)
    assert rep.z1_norm == 0.0
    assert rep.z2_norm == pytest.approx(1.0)
    assert not rep.satisfied
    assert "does NOT hold" in rep.text()


@SETTINGS
@given(ref_index, times, perturbation, yaw_offset, alphas)
def test_feasibility_bound_is_upper_bound(
    k: int, t: float, dx: np.ndarray, dpsi: float, a: tuple[float, float]
) -> None:
    """(28): ‖h(x₀)‖∞ ≤ √2·f̄(s̄·l + η̄₂ + 2√2·l² + m) at random starts, with the tightest valid
    η̄₁ = ‖η̇_r(t₀)‖∞, η̄₂ = ‖η̈_r(t₀)‖∞ (the bound at t₀ only needs them at t₀)."""
    a1, a2 = a
    ref = REFS[k]
    x = _state(ref, t, dx, dpsi)
    xr, acc = ref.at(t)
    e1 = float(np.max(np.abs(rotation(xr[3], np) @ xr[4:])))
    e2 = float(np.max(np.abs(acc)))
    rep = bs.feasibility_bound(x, xr, acc, MODEL, a1, a2, 1.0, e1, e2)
    h_inf = float(np.max(np.abs(bs.h(x, xr, acc, MODEL, a1, a2))))
    assert rep.h0_inf == pytest.approx(h_inf, rel=1e-12)
    assert h_inf <= rep.bound * (1.0 + 1e-12)
    assert rep.satisfied == (rep.bound <= 1.0)


def test_corrected_lemma_along_an_lbsc_flight() -> None:
    """Lemma 4.2 as the paper states it is false, the corrected one holds: start on a moving
    reference at rest (z₁(t₀) = 0, z₂(t₀) ≠ 0) and fly unsaturated h(x) on the exact model (RK4,
    1 ms).  ‖z₁(t)‖ grows above ‖z₁(t₀)‖ = 0 (the paper's claim), yet ‖z₁‖, ‖z₂‖ ≤ r₀ and
    ‖h(x(t))‖∞ ≤ the corrected bound at every step; the paper's bound is exceeded."""
    params = ModelParams(gain=(1.0, 1.0, 1.0, 1.0), tau_s=(0.5, 0.5, 0.5, 0.5))
    a1, a2 = 0.5, 1.0
    ref = build_reference(ReferenceConfig(path="line", start_m=(0.0, 0.0, 1.0), speed=1.0))
    xr, acc = ref.at(0.0)
    x = xr.copy()
    x[4:] = 0.0  # at rest on the reference
    rep = bs.feasibility_bound(x, xr, acc, params, a1, a2, 1.0, 1.0, 0.0)  # η̄₁ = 1, η̄₂ = 0 on a line
    assert rep.z1_norm == 0.0
    dt, z1_max, h_max = 1e-3, 0.0, 0.0
    for k in range(4000):
        xr, acc = ref.at(k * dt)
        z1, z2, _ = bs.errors(x, xr, acc, a1, a2)
        assert math.hypot(float(np.linalg.norm(z1)), float(np.linalg.norm(z2))) <= rep.r0 * (1 + 1e-6)
        u = bs.h(x, xr, acc, params, a1, a2)
        z1_max = max(z1_max, float(np.linalg.norm(z1)))
        h_max = max(h_max, float(np.max(np.abs(u))))
        x = step_np(x, u, params, dt, "rk4")
    assert z1_max > 0.3  # the paper's ‖z₁(t)‖ ≤ ‖z₁(t₀)‖ = 0 fails by far
    assert h_max <= rep.bound
    assert rep.paper_bound < rep.bound


def test_feasibility_bound_is_tight_enough_to_pass_near_rest() -> None:
    """A slow line, on the reference, with small gains: the bound holds (23), so it is not
    vacuous; and it grows with the initial error."""
    params = ModelParams(gain=(1.0, 1.0, 1.0, 1.0), tau_s=(0.5, 0.5, 0.5, 0.5))
    xr = np.array([0.0, 0.0, 1.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    near = bs.feasibility_bound(xr, xr, np.zeros(4), params, 0.1, 0.1, 1.0, 0.05, 0.0)
    assert near.satisfied
    far = bs.feasibility_bound(xr + np.array([1.0, 0, 0, 0, 0, 0, 0, 0]), xr, np.zeros(4), params, 0.1, 0.1,
                               1.0, 0.05, 0.0)
    assert far.bound > near.bound


def test_saturate_box() -> None:
    np.testing.assert_array_equal(bs.saturate(np.array([2.0, -3.0, 0.5, -1.0]), 1.0), [1.0, -1.0, 0.5, -1.0])


def test_lyapunov_summary_equals_the_separate_functions() -> None:
    """The one-pass diagnostics equal V (14), V̇ (19) and the (7e) contraction computed apart."""
    from mavguide.control.backstepping import contraction, lyapunov, lyapunov_rate, lyapunov_summary
    from mavguide.control.model import ModelParams

    rng = np.random.default_rng(7)
    params = ModelParams()
    for _ in range(20):
        x, xr = rng.normal(size=8), rng.normal(size=8)
        acc, u = rng.normal(size=4), rng.normal(size=4)
        v, vdot, con = lyapunov_summary(x, u, xr, acc, params, 0.45, 1.0)
        assert v == pytest.approx(lyapunov(x, xr, acc, 0.45, 1.0), rel=1e-12, abs=1e-12)
        assert vdot == pytest.approx(lyapunov_rate(x, u, xr, acc, params, 0.45, 1.0), rel=1e-12, abs=1e-12)
        assert con == pytest.approx(contraction(x, u, xr, acc, params, 0.45, 1.0), rel=1e-12, abs=1e-12)


def test_check_reports_the_corrected_bound_for_the_gap_start() -> None:
    """``mavguide check`` on the shipped gap config, by hand: at rest on the line (v_t = 0.1 m/s),
    z₁ = 0, z₂ = (0.1, 0, 0, 0) -> r₀ = 0.1; η̄₁ = 0.1, η̄₂ = 0; α = (0.45, 1);
    l = 0.1 + 1.45·0.1 = 0.245, m = (1.45 + 0.7975)·0.1 = 0.22475; f̄ = max τ/K = 0.5, s̄ = 1/0.2 = 5:
    √2·0.5·(5·0.245 + 2√2·0.245² + 0.22475) = 1.14518 > u_max = 1 (the paper's l, m: 0.8896, "holds")."""
    from mavguide.app.check import check_report
    from mavguide.configs import __file__ as configs_init

    hand = math.sqrt(2.0) * 0.5 * (5 * 0.245 + 2 * math.sqrt(2.0) * 0.245**2 + 0.22475)
    assert hand == pytest.approx(1.14518, abs=1e-5)
    out = check_report(Path(configs_init).parent / "gap.toml")
    assert f"= {hand:.4g} vs u_max = 1: does NOT hold" in out
