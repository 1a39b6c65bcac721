"""The Kalman filter's C (``mavguide/control/ekf.c``) against its pure-Python form, the fallback
without a C compiler: the same samples and commands through both, the same estimate.

The state prediction is the Python floats' operation for operation (contraction off), so the
prediction alone is compared bit for bit; the covariance sums run in another order than numpy's
BLAS, so the filter is compared to 1e-12 (relative to 1 + |value|)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mavguide.config import CompensationConfig, ModelParams
from mavguide.control import estimation
from mavguide.control.estimation import CommandHistory, StateEstimator, compiled_filter, predict

MODELS = [ModelParams(), ModelParams(gain=(1.3, 0.7, 1.1, 0.9), tau_s=(0.35, 0.8, 0.2, 0.15))]
CFGS = [CompensationConfig(), CompensationConfig(disturbance=False),
        # R estimated on line: both forms change it at the same samples (the C reads it from its buffer)
        CompensationConfig(adaptive_noise=True, noise_window_s=1.0, noise_warmup_s=0.3),
        CompensationConfig(adaptive_noise=True, noise_method="innovation", noise_window_s=1.0,
                           noise_warmup_s=0.3)]


@pytest.fixture(scope="module")
def lib() -> object:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: the filter runs its Python form")
    lib = compiled_filter(build=True)  # (a daemon shell built in this process may have deferred it)
    assert lib is not None, "a C compiler is on PATH but the filter's C did not build (see the WARNING)"
    return lib


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


WIND = np.array([0.3, -0.2, 0.05])  # ENU m/s: in the position's rate and in the measured velocity


def _fly(est: StateEstimator, rng: np.random.Generator, steps: int,
         switch_at: int = -1) -> list[tuple[np.ndarray, np.ndarray]]:
    """100 Hz position samples with an ATTITUDE between each two, 50 Hz commands, a wind (the
    measured velocity over ground, v + Rᵀ(ψ)·w, as an autopilot reports it; the filter's w started
    near it, so the velocity rows' Rᵀ(ψ)·w and ψ terms are far from zero), a jump (a reset, which
    keeps w) and an out-of-order sample on the way; the estimate (with d and w) and covariance
    after every sample."""
    hist = CommandHistory()
    truth = np.array([1.0, -2.0, 3.0, 3.0, 0.4, -0.2, 0.1, 0.3])
    out = []
    t = 0.0
    for k in range(steps):
        if k == switch_at:
            est._wants_c = True  # the library appeared (the daemon's solver thread built it)
        if k % 4 == 0:
            hist.add(t + 0.03, rng.uniform(-1, 1, 4))
        t += 0.005
        truth = truth + 0.005 * np.concatenate([truth[4:8], rng.normal(0, 0.5, 4)])
        truth[0:3] += 0.005 * WIND
        if k == steps // 2:
            truth[0:3] += 25.0  # the vehicle's estimator reset: the filter restarts at the sample
        z = truth + rng.normal(0, [0.02, 0.02, 0.02, 0.01, 0.05, 0.05, 0.05, 0.02])
        c, s = np.cos(truth[3]), np.sin(truth[3])
        z[4:7] += (c * WIND[0] + s * WIND[1], -s * WIND[0] + c * WIND[1], WIND[2])  # Rᵀ(ψ)·w
        z[3] = (z[3] + np.pi) % (2 * np.pi) - np.pi  # wrapped as the link delivers it
        if k % 2:
            est.update_heading(float(z[3]), float(z[7]), t, hist)
        else:
            est.update(z, t, hist)
        if k == 0 and est.augmented:
            assert est._est is not None
            est._est.x[12:15] = 0.8 * WIND  # in place: the C's buffer too
        if k == 7:
            est.update(z, t - 0.02, hist)  # older than the estimate: ignored by both
        extra = np.concatenate([est.input_disturbance, est.drift_m_s])
        out.append((np.concatenate([est.x, extra]), est.covariance))
    return out


@pytest.mark.parametrize("params", MODELS)
@pytest.mark.parametrize("cfg", CFGS)
def test_the_c_filter_is_the_python_filter(lib: object, params: ModelParams, cfg: CompensationConfig) -> None:
    c, py = StateEstimator(params, cfg), StateEstimator(params, cfg, compiled=False)
    assert c.lib is not None
    assert py.lib is None
    got, want = _fly(c, np.random.default_rng(7), 400), _fly(py, np.random.default_rng(7), 400)
    worst = max(max(_rel(gx, wx), _rel(gp, wp)) for (gx, gp), (wx, wp) in zip(got, want, strict=True))
    assert worst <= 1e-12
    assert c.resets == py.resets == 1
    if cfg.disturbance:  # the velocity rows' w terms were in play throughout
        assert min(float(np.linalg.norm(gx[12:15])) for gx, _ in got) > 0.15
    assert np.array_equal(c.covariance, c.covariance.T)  # the C keeps P exactly symmetric
    if cfg.adaptive_noise:
        assert c.noise is not None
        assert py.noise is not None
        assert c.noise.estimates == py.noise.estimates > 0
        assert np.allclose(c.noise.sigma, py.noise.sigma, rtol=1e-9)
        assert not np.allclose(c.noise.sigma, cfg.measurement_sigma)  # R did change on the way


def test_a_covariance_the_c_cannot_invert_goes_to_numpy(lib: object) -> None:
    """S not positive definite (here a corrupted P): the C refuses (its Cholesky), the numpy form
    updates; both estimators end in the same state."""
    hist = CommandHistory()
    ests = [StateEstimator(MODELS[0], CFGS[0]), StateEstimator(MODELS[0], CFGS[0], compiled=False)]
    z = np.array([0.0, 0.0, 1.0, 0.5, 0.1, 0.0, 0.0, 0.0])
    for e in ests:
        e.update(z, 0.0, hist)
        assert e._est is not None
        e._est.p[:8, :8] -= 5.0 * np.eye(8)  # in place: the C's buffer
        e.update(z + 0.01, 0.005, hist)
    assert _rel(ests[0].x, ests[1].x) <= 1e-12
    assert _rel(ests[0].covariance, ests[1].covariance) <= 1e-12


@pytest.mark.parametrize("params", MODELS)
def test_the_c_prediction_is_the_python_floats(lib: object, params: ModelParams) -> None:
    """predict() through the C against the Python floats it replaced, bit for bit, with and
    without the disturbance and the drift, over spans with up to 40 command switches (beyond the
    span buffer's first size)."""
    rng = np.random.default_rng(3)
    sd, fd = estimation._rates(params)
    for trial in range(200):
        x = rng.uniform(-3, 3, 8)
        t0 = float(rng.uniform(0, 5))
        t1 = t0 + float(rng.uniform(0, 0.5))
        hist = CommandHistory(initial=rng.uniform(-1, 1, 4))
        n = 40 if trial == 0 else int(rng.integers(0, 6))
        for t in np.sort(rng.uniform(t0 - 0.05, t1, n)):
            hist.add(float(t), rng.uniform(-1, 1, 4))
        d = rng.uniform(-0.1, 0.1, 4) if trial % 2 else None
        w = rng.uniform(-0.1, 0.1, 3) if trial % 2 else None
        got = predict(x, t0, t1, hist, params, input_disturbance=d, drift_m_s=w)
        want = estimation._predict_floats(x.tolist(), t0, t1, hist, sd, fd, None if d is None else d.tolist(),
                                          None if w is None else w.tolist())
        assert np.array_equal(got, np.array(want)), trial


def test_a_filter_started_before_the_library_switches_to_it_at_its_next_sample(lib: object) -> None:
    """The daemon builds the C on its solver thread after the solvers (``defer_compile``): a filter
    made before runs its Python form, then the C from its next sample on, with its estimate."""
    late = StateEstimator(MODELS[1], CFGS[0], compiled=False)  # as made before the library was there
    py = StateEstimator(MODELS[1], CFGS[0], compiled=False)
    got = _fly(late, np.random.default_rng(11), 120, switch_at=60)
    assert late.lib is not None  # adopted at its first sample after the switch
    want = _fly(py, np.random.default_rng(11), 120)
    worst = max(max(_rel(gx, wx), _rel(gp, wp)) for (gx, gp), (wx, wp) in zip(got, want, strict=True))
    assert worst <= 1e-12
    assert py.lib is None
