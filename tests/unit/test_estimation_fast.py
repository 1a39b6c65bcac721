"""The daemon's filter and prediction run on plain floats (issue 22: numpy's per-call cost on
8-vectors was most of a 50 Hz tick); these tests pin them to the numpy formulation they replaced:
RK4 of :func:`mavguide.control.model.dynamics` on arrays, and the Kalman update with
``np.linalg.solve`` for the innovation test."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mavguide.config import CompensationConfig, ModelParams
from mavguide.control.estimation import CommandHistory, DelayCompensator, StateEstimator, predict
from mavguide.control.model import NU, NX, dynamics

MODELS = [ModelParams(), ModelParams(gain=(1.3, 0.7, 1.1, 0.9), tau_s=(0.35, 0.8, 0.2, 0.15))]


def _rk4_numpy(x: np.ndarray, u: np.ndarray, params: ModelParams, h: float) -> np.ndarray:
    k1 = dynamics(x, u, params, np)
    k2 = dynamics(x + 0.5 * h * k1, u, params, np)
    k3 = dynamics(x + 0.5 * h * k2, u, params, np)
    k4 = dynamics(x + h * k3, u, params, np)
    return np.asarray(x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), dtype=float)


def _predict_numpy(x: np.ndarray, t0: float, t1: float, commands: CommandHistory,
                   params: ModelParams) -> np.ndarray:
    xx = np.asarray(x, float).copy()
    if not t1 > t0:
        return xx
    edges = [t0, *commands.switches(t0, t1), t1]
    for a, b in itertools.pairwise(edges):
        u = commands.at(a)
        n = max(1, math.ceil((b - a) / 0.01 - 1e-9))
        for _ in range(n):
            xx = _rk4_numpy(xx, u, params, (b - a) / n)
    return xx


def _history(rng: np.random.Generator, t0: float, t1: float) -> CommandHistory:
    hist = CommandHistory(initial=rng.uniform(-1, 1, 4))
    for t in np.sort(rng.uniform(t0 - 0.05, t1, rng.integers(0, 6))):
        hist.add(float(t), rng.uniform(-1, 1, 4))
    return hist


@pytest.mark.parametrize("params", MODELS)
def test_float_prediction_is_the_numpy_rk4(params: ModelParams) -> None:
    """Random states, spans 0-0.4 s and command switches inside them: the same state to 1e-13
    (bitwise equal on this machine; the tolerance leaves numpy's cos/sin against libm's their last bit)."""
    rng = np.random.default_rng(22)
    worst = 0.0
    for _ in range(150):
        x = np.concatenate([rng.uniform(-5, 5, 3), rng.uniform(-4, 4, 1), rng.uniform(-1.5, 1.5, 4)])
        t0 = float(rng.uniform(0, 10))
        t1 = t0 + float(rng.uniform(0, 0.4))
        hist = _history(rng, t0, t1)
        got, want = predict(x, t0, t1, hist, params), _predict_numpy(x, t0, t1, hist, params)
        worst = max(worst, float(np.max(np.abs(got - want) / (1.0 + np.abs(want)))))
    assert worst <= 1e-13


def _measurement(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h(x) (8,), H (8×n)) of a full sample: the state, with the disturbance states (n = 15) the
    velocity over ground in the heading frame, v + Rᵀ(ψ)·w (w ENU), and H its Jacobian written
    out as a matrix (the ψ column of the velocity rows: ∂(Rᵀ(ψ)·w)/∂ψ)."""
    n = len(x)
    hx, h = np.array(x[:NX], dtype=float), np.zeros((NX, n))
    h[:, :NX] = np.eye(NX)
    if n > NX:
        c, s = math.cos(x[3]), math.sin(x[3])
        rt = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        w = np.asarray(x[NX + NU:], dtype=float)
        hx[4:7] += rt @ w
        h[4:7, NX + NU:] = rt
        h[4:7, 3] = np.array([[-s, c, 0.0], [-c, -s, 0.0], [0.0, 0.0, 0.0]]) @ w
    return hx, h


class _JosephFilter(StateEstimator):
    """The filter as it was before its closed forms: Φ = I + δA + δ²/2 A² from the n×n Jacobian
    by array operations, and both updates in the Joseph form with the gain from ``inv``."""

    #: predict with the numpy RK4 (:func:`_predict_numpy`, the 8-state filter before issue 22)
    numpy_prediction = False

    def _propagate(self, t_s: float, commands: CommandHistory) -> None:
        est = self._est
        assert est is not None
        dt = t_s - est.t_s
        if dt <= 0.0:
            return
        n = self._n
        psi, u, v = est.x[3], est.x[4], est.x[5]
        c, s = math.cos(psi), math.sin(psi)
        a = np.zeros((n, n))
        a[0, 3], a[0, 4], a[0, 5] = -s * u - c * v, c, -s
        a[1, 3], a[1, 4], a[1, 5] = c * u - s * v, s, c
        a[2, 6] = a[3, 7] = 1.0
        a[4:8, 4:8] = np.diag(self.params.s_diag)
        if n > NX:
            a[4:8, NX:NX + NU] = np.diag(self.params.f_diag)
            a[0:3, NX + NU:] = np.eye(3)
        phi = np.eye(n) + dt * a + 0.5 * dt * dt * (a @ a)
        if n > NX:
            x8 = predict(est.x[:NX], est.t_s, t_s, commands, self.params,
                         input_disturbance=est.x[NX:NX + NU], drift_m_s=est.x[NX + NU:])
            est.x = np.concatenate([x8, est.x[NX:]])
        elif self.numpy_prediction:
            est.x = _predict_numpy(est.x, est.t_s, t_s, commands, self.params)
        else:
            est.x = predict(est.x, est.t_s, t_s, commands, self.params)
        est.p = phi @ est.p @ phi.T + np.diag(self._q * dt)
        est.t_s = t_s

    def update(self, z: np.ndarray, t_s: float, commands: CommandHistory) -> np.ndarray:  # type: ignore[override]
        zz = np.asarray(z, float).reshape(NX)
        if self._est is None:
            self.reset(zz, t_s)
            return self.x
        if t_s < self._est.t_s:
            return self.x
        self._propagate(t_s, commands)
        est, n = self._est, self._n
        hx, h = _measurement(est.x)
        innov = zz - hx
        innov[3] = math.remainder(float(innov[3]), 2.0 * math.pi)
        s_inv = np.linalg.inv(h @ est.p @ h.T + self._r)
        if float(innov @ (s_inv @ innov)) > self.cfg.reset_innovation**2 * NX:
            self.resets += 1
            self.reset(zz, t_s)
            return self.x
        k = est.p @ h.T @ s_inv
        est.x = est.x + k @ innov
        est.x[3] = math.remainder(float(est.x[3]), 2.0 * math.pi)
        ikh = np.eye(n) - k @ h
        est.p = ikh @ est.p @ ikh.T + k @ self._r @ k.T
        return self.x

    def update_heading(self, psi_rad: float, r_rad_s: float, t_s: float,
                       commands: CommandHistory) -> np.ndarray:
        est = self._est
        if est is None or t_s < est.t_s:
            return self.x
        self._propagate(t_s, commands)
        n, hd = self._n, [3, 7]
        p = est.p
        innov = np.array([math.remainder(psi_rad - float(est.x[3]), 2.0 * math.pi),
                          r_rad_s - float(est.x[7])])
        rr = self._r[np.ix_(hd, hd)]
        pc = p[:, hd]
        s_inv = np.linalg.inv(pc[hd, :] + rr)
        if float(innov @ (s_inv @ innov)) > self.cfg.reset_innovation**2 * 2:
            return self.x
        k = pc @ s_inv
        est.x = est.x + k @ innov
        est.x[3] = math.remainder(float(est.x[3]), 2.0 * math.pi)
        kh = np.zeros((n, n))
        kh[:, hd] = k
        ikh = np.eye(n) - kh
        est.p = ikh @ p @ ikh.T + k @ rr @ k.T
        return self.x


class _NumpyFilter(_JosephFilter):
    """The 8-state update as it was before issue 22: the Joseph form with numpy's RK4 prediction."""

    numpy_prediction = True


#: (reference filter, disturbance states, heading samples): the filter before issue 22 (8 states,
#: position samples only), and the Joseph-form filter before the closed forms, with and without
#: the disturbance states, position and heading samples
REFERENCES = [(_NumpyFilter, False, False), (_JosephFilter, False, True), (_JosephFilter, True, True)]


@pytest.mark.parametrize(("reference", "disturbance", "heading"), REFERENCES,
                         ids=["numpy-rk4", "joseph", "joseph-disturbance"])
@pytest.mark.parametrize("params", MODELS)
def test_the_filter_and_tick_state_are_its_reference_formulation(
        params: ModelParams, reference: type[_JosephFilter], disturbance: bool, heading: bool) -> None:
    """A 10 s flight of 100 Hz position samples, each followed 5 ms later by a heading sample
    (``heading``; noise, a yaw wrap, a 2 m jump that resets the filter, a heading outlier the gate
    ignores), 50 Hz commands: the filtered state, d and w, the covariance and every tick's state
    as the reference filter gives them, to 1e-9 relative (the same posterior in exact arithmetic)."""
    cfg = CompensationConfig(filter=True, predict=True, disturbance=disturbance)
    rng = np.random.default_rng(7)
    new, old = DelayCompensator(params, cfg), DelayCompensator(params, cfg)
    ref = reference(params, cfg)
    old.filter = ref
    x = np.array([0.0, 0.0, 1.5, 3.0, 0.3, 0.0, 0.1, 0.4])
    worst = worst_p = 0.0
    for k in range(1000):
        t = 0.01 * k
        x = x + 0.01 * dynamics(x, np.array([0.4, 0.1, 0.0, 0.5]), params, np)
        x[3] = math.remainder(float(x[3]), 2 * math.pi)
        z = x + rng.normal(0, [0.01] * 4 + [0.02] * 4)
        if k == 600:
            z[0] += 2.0
        zh = z + rng.normal(0, [0.0] * 3 + [0.01] + [0.0] * 3 + [0.02])
        if k == 300:
            zh[3] += 1.5  # beyond the heading gate: ignored by both
        for c in (new, old):
            c.observe(z, t)
            if heading:
                c.observe_heading(zh, t + 0.005)
        if k % 2 == 0:
            u = rng.uniform(-1, 1, 4)
            for c in (new, old):
                c.command_sent(u, t + 0.002, 0.015)
            (xa, la), (xb, lb) = (c.state_for_tick(t + 0.008, solve_s=0.001, link_latency_s=0.015)
                                  for c in (new, old))
            assert la == lb
            worst = max(worst, float(np.max(np.abs(xa - xb) / (1.0 + np.abs(xb)))))
        fa, fb = new.filter, old.filter
        pairs = ((fa.x, fb.x), (fa.input_disturbance, fb.input_disturbance), (fa.drift_m_s, fb.drift_m_s))
        for a, b in pairs:
            worst = max(worst, float(np.max(np.abs(a - b) / (1.0 + np.abs(b)))))
        pb = fb.covariance
        worst_p = max(worst_p, float(np.max(np.abs(fa.covariance - pb)) / np.max(np.abs(pb))))
    assert new.filter.resets == ref.resets >= 1
    assert worst <= 1e-9
    assert worst_p <= 1e-9


@pytest.mark.parametrize("disturbance", [False, True])
def test_heading_update_is_the_kalman_update_with_the_heading_rows(disturbance: bool) -> None:
    """update_heading = the textbook update with H = the rows of ψ and r (ψ wrapped), with and
    without the disturbance states (then H is 2×15 and the gain reaches d and w too)."""
    params, cfg = MODELS[1], CompensationConfig(filter=True, predict=True, disturbance=disturbance)
    rng = np.random.default_rng(5)
    f = StateEstimator(params, cfg)
    hist = CommandHistory()
    f.update(np.array([1.0, 2.0, 1.5, 3.1, 0.2, 0.1, 0.0, 0.3]), 0.0, hist)
    for k in range(1, 40):  # a covariance with cross terms
        f.update(f.x + rng.normal(0, 0.01, 8), 0.01 * k, hist)
    x0, p0, t0 = f.x, f.covariance, f.t_s
    n = p0.shape[0]
    assert n == (15 if disturbance else NX)
    if disturbance:
        x0 = np.concatenate([x0, f.input_disturbance, f.drift_m_s])
    psi, r = -3.1, 0.35  # across the ±π wrap from ψ ≈ 3.1
    got = f.update_heading(psi, r, t0, hist)
    if disturbance:
        got = np.concatenate([got, f.input_disturbance, f.drift_m_s])
    h = np.zeros((2, n))
    h[0, 3] = h[1, 7] = 1.0
    rr = np.diag(np.square(np.asarray(cfg.measurement_sigma, float)))[np.ix_([3, 7], [3, 7])]
    gain = p0 @ h.T @ np.linalg.inv(h @ p0 @ h.T + rr)
    innov = np.array([math.remainder(psi - x0[3], 2 * math.pi), r - x0[7]])
    want = x0 + gain @ innov
    want[3] = math.remainder(want[3], 2 * math.pi)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    ikh = np.eye(n) - gain @ h
    np.testing.assert_allclose(f.covariance, ikh @ p0 @ ikh.T + gain @ rr @ gain.T, rtol=0, atol=1e-15)
    assert f.update_heading(psi, r, t0 - 0.001, hist) is not None  # older than the estimate: ignored
    np.testing.assert_array_equal(f.x, got[:NX])


def test_the_full_update_is_the_kalman_update_with_the_velocity_over_ground() -> None:
    """With the disturbance states, update() = the textbook EKF update at h(x): the velocity rows
    measure v + Rᵀ(ψ)·w (the telemetry's velocity is over ground); H (written out in
    :func:`_measurement`) is h's Jacobian (central differences), at a ψ, w and covariance with
    cross terms far from zero; the compiled and the Python filter both."""
    params, cfg = MODELS[1], CompensationConfig(filter=True, predict=True, disturbance=True)
    rng = np.random.default_rng(9)
    for compiled in (True, False):
        f = StateEstimator(params, cfg, compiled=compiled)
        hist = CommandHistory()
        f.update(np.array([1.0, 2.0, 1.5, 2.2, 0.2, 0.1, 0.0, 0.3]), 0.0, hist)
        assert f._est is not None
        f._est.x[8:15] = [0.05, -0.03, 0.02, 0.01, 0.4, -0.3, 0.1]  # d, w (in place: the C's buffer)
        for k in range(1, 40):  # a covariance with cross terms
            hx, _ = _measurement(np.concatenate([f.x, f.input_disturbance, f.drift_m_s]))
            f.update(hx + rng.normal(0, 0.01, 8), 0.01 * k, hist)
        x0, p0, t0 = np.concatenate([f.x, f.input_disturbance, f.drift_m_s]), f.covariance, f.t_s
        assert abs(x0[3]) > 0.5
        assert np.linalg.norm(x0[12:14]) > 0.3
        hx, h = _measurement(x0)
        num = np.zeros_like(h)
        for j in range(len(x0)):
            e = np.zeros(len(x0))
            e[j] = 1e-6
            num[:, j] = (_measurement(x0 + e)[0] - _measurement(x0 - e)[0]) / 2e-6
        np.testing.assert_allclose(h, num, rtol=0, atol=1e-8)
        z = hx + np.array([0.01, -0.02, 0.005, 0.01, 0.03, -0.02, 0.01, 0.02])
        got = f.update(z, t0, hist)
        got = np.concatenate([got, f.input_disturbance, f.drift_m_s])
        rr = np.diag(np.square(np.asarray(cfg.measurement_sigma, float)))
        gain = p0 @ h.T @ np.linalg.inv(h @ p0 @ h.T + rr)
        want = x0 + gain @ (z - hx)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        ikh = np.eye(len(x0)) - gain @ h
        np.testing.assert_allclose(f.covariance, ikh @ p0 @ ikh.T + gain @ rr @ gain.T, rtol=0, atol=1e-14)
        # the velocity rows of the gain reach w: a velocity innovation alone moves the wind estimate
        assert np.linalg.norm(gain[12:15, 4:7]) > 0


class _LinearHistory:
    """The history as it was (a linear scan), without its 64-command limit."""

    def __init__(self, initial: np.ndarray) -> None:
        self.initial, self.items = initial, []  # type: ignore[var-annotated]

    def add(self, t: float, u: np.ndarray) -> None:
        while self.items and self.items[-1][0] > t:
            self.items.pop()
        self.items.append((t, u))

    def at(self, t: float) -> np.ndarray:
        u = self.initial
        for te, uu in self.items:
            if te > t:
                break
            u = uu
        return u


def test_command_history_bisects_as_the_scan_did_and_keeps_a_time_window() -> None:
    rng = np.random.default_rng(11)
    init = rng.uniform(-1, 1, 4)
    new, old = CommandHistory(initial=init), _LinearHistory(init)
    t = 0.0
    for _ in range(3000):  # 100 Hz for 30 s, with repeated and out-of-order effect times
        t += float(rng.choice([0.0, 0.01, 0.01, 0.013, -0.004]))
        u = rng.uniform(-1, 1, 4)
        new.add(t, u)
        old.add(t, u)
        for q in (t - 9.9, t - 1.0, t - 0.31, t - 0.01, t, t + 0.5):
            np.testing.assert_array_equal(new.at(q), old.at(q))
        a, b = t - 0.7, t + 0.1
        assert new.switches(a, b) == [te for te, _ in old.items if a < te < b]
    # a time window, not a count: the one in effect 9.9 s back still known (above), older ones gone
    assert len(new) < len(old.items)
    assert new.switches(t - 30.0, t - 10.5) == []


def test_the_filters_inverse_and_the_commands_as_floats_are_numpys() -> None:
    """The innovation covariance's inverse (LAPACK's gufunc without np.linalg.inv's wrapper) is
    np.linalg.inv's, bit for bit; the command history's float tuples are its arrays' values."""
    from mavguide.control.estimation import CommandHistory, _inv

    rng = np.random.default_rng(7)
    for _ in range(200):
        a = rng.normal(size=(8, 8)) * 10.0 ** rng.integers(-4, 3)
        s = a @ a.T + np.diag(rng.uniform(1e-6, 1.0, 8))
        np.testing.assert_array_equal(_inv(s), np.linalg.inv(s))
    h = CommandHistory(initial=(0.1, -0.2, 0.3, -0.4), keep_s=0.5)
    for k in range(300):
        h.add(float(rng.uniform(0.0, 0.02)) + 0.01 * k - (0.05 if k % 17 == 0 else 0.0), rng.normal(size=4))
        for t in rng.uniform(-0.1, 0.01 * k + 0.1, 5):
            assert h.at_floats(float(t)) == tuple(h.at(float(t)).tolist())
    h.clear(initial=(1.0, 2.0, 3.0, 4.0))
    assert h.at_floats(0.0) == (1.0, 2.0, 3.0, 4.0)
