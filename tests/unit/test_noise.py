"""The measurement noise estimated on line (``compensation.adaptive_noise``,
:mod:`mavguide.control.noise`): recovered from the real simulator's telemetry through the daemon's
own loop, bounded, never NaN, and not driven off by an outlier burst."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavguide.config import CompensationConfig, ModelParams, from_dict
from mavguide.control.estimation import CommandHistory, StateEstimator
from mavguide.control.noise import MeasurementNoise
from mavguide_sim.flight import VirtualFlight
from mavguide_sim.scenarios import flight_config

SIGMA0 = CompensationConfig().measurement_sigma


def _cell(pos_m: float, method: str, law: str = "lbsc") -> dict[str, object]:
    """A quality-grid cell (circle 0.5 m/s, 30 % gain error, 30 ms each way with 5 ms jitter, 50 Hz
    telemetry) with telemetry noise σ_pos ``pos_m`` (σ_vel twice that per second), without the
    simulated EKF's correlated error (the known σ is the white noise alone)."""
    return {
        "reference": {"path": "circle", "center_m": [-0.707107, 0.707107, 1.5], "radius_m": [1.0, 1.0],
                      "phase_rad": -0.785398, "speed": 0.5, "duration_s": 6.0, "origin": "absolute"},
        "controller": {"law": law},
        "compensation": {"adaptive_noise": True, "noise_method": method},
        "truth": {"gain_factor": 1.3, "initial_state": [0.0, 0.0, 1.5, 0.785398, 0.0, 0.0, 0.0, 0.0],
                  "noise": {"pos_m": pos_m, "vel_m_s": 2 * pos_m, "yaw_rad": pos_m,
                            "yaw_rate_rad_s": 2 * pos_m}},
        "sim": {"uplink_delay_s": 0.03, "downlink_delay_s": 0.03, "uplink_jitter_s": 0.005,
                "downlink_jitter_s": 0.005, "local_position_rate_hz": 50.0, "ekf_noise_pos_m": 0.0},
    }


@pytest.mark.parametrize("pos_m", [0.005, 0.01, 0.02])
def test_the_daemon_recovers_the_simulated_telemetry_noise(pos_m: float) -> None:
    """The daemon's filter, fed by the simulator over its link, ends with R's position and velocity
    σ within 10 % of the simulator's white noise (the configured 1 cm / 2 cm/s would be off by 2x
    at 0.5 and 2 cm), and the filter's R is that σ."""
    fl = VirtualFlight(flight_config(from_dict(_cell(pos_m, "difference"))), keep_truth=False,
                       keep_records=False)
    fl.run()
    comp = fl.loop.compensator
    assert comp is not None
    f = comp.filter
    assert f.noise is not None
    assert f.noise.estimates > 5
    assert f.resets == 0
    pos, vel = f.noise.group_sigma()
    assert pos == pytest.approx(pos_m, rel=0.10)
    assert vel == pytest.approx(2 * pos_m, rel=0.10)
    assert np.allclose(np.sqrt(np.diag(f._r)), f.noise.sigma)  # what the update uses
    if f.lib is not None:
        assert np.allclose(np.sqrt(list(f._c_bufs[1])), f.noise.sigma)


def _telemetry(rng: np.random.Generator, n: int, sigma_m: float, dt_s: float = 0.02,
               jitter_s: float = 0.004) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (n,), z (n, 8), truth (n, 8)): a smooth 1 m circle at 0.5 m/s sampled at jittered times,
    σ_pos ``sigma_m``, σ_vel 2 x that per second."""
    t = np.cumsum(dt_s + rng.uniform(-jitter_s, jitter_s, n))
    w = 0.5
    truth = np.zeros((n, 8))
    truth[:, 0], truth[:, 1], truth[:, 2] = np.cos(w * t), np.sin(w * t), 1.5
    truth[:, 3] = w * t + math.pi / 2
    truth[:, 4], truth[:, 7] = 0.5, w
    sig = np.array([sigma_m] * 3 + [0.0] + [2 * sigma_m] * 3 + [0.0])
    return t, truth + rng.normal(0.0, 1.0, (n, 8)) * sig, truth


def test_warm_up_then_the_estimate() -> None:
    est = MeasurementNoise(SIGMA0, window_s=5.0, warmup_s=2.0)
    t, z, _ = _telemetry(np.random.default_rng(1), 500, 0.02)
    for k in range(len(t)):
        est.add(z[k], float(t[k]))
        if t[k] - t[0] < 1.9:
            assert np.array_equal(est.sigma, SIGMA0)
            assert not est.warm
    assert est.warm
    assert est.group_sigma() == pytest.approx([0.02, 0.04], rel=0.1)
    assert est.sigma[3] == SIGMA0[3]
    assert est.sigma[7] == SIGMA0[7]


def test_an_outlier_burst_does_not_drive_the_estimate() -> None:
    """A second of wild samples (1 m errors, 1e6, NaN, inf) inside a 5 s window of 1 cm noise moves
    the estimate by at most what 20 % of samples at infinity do to a median: it reads the clean
    samples' 62.5 % quantile instead of their median, sqrt(0.776 / 0.455) = 1.31 x; a stream of
    nothing but garbage stays within the bounds; the estimate is never NaN."""
    rng = np.random.default_rng(2)
    est = MeasurementNoise(SIGMA0, window_s=5.0, warmup_s=2.0)
    t, z, _ = _telemetry(rng, 750, 0.01)
    burst = (t > t[0] + 8.0) & (t < t[0] + 9.0)
    z[burst, 0:3] += rng.choice([-1.0, 1.0, 1e6], (int(burst.sum()), 3))
    z[burst, 4:7] += rng.normal(0.0, 5.0, (int(burst.sum()), 3))
    z[np.flatnonzero(burst)[::7], 1] = np.nan
    z[np.flatnonzero(burst)[::11], 5] = np.inf
    seen = []
    for k in range(len(t)):
        est.add(z[k], float(t[k]))
        assert np.isfinite(est.sigma).all()
        if t[k] > t[0] + 3.0:
            seen.append(est.group_sigma())
    s = np.array(seen)
    assert s[:, 0].max() < 1.35 * 0.01
    assert s[:, 1].max() < 1.35 * 0.02
    assert est.group_sigma() == pytest.approx([0.01, 0.02], rel=0.1)  # back after the burst
    junk = MeasurementNoise(SIGMA0, window_s=2.0, warmup_s=1.0, bounds=(0.25, 8.0))
    for k in range(300):
        junk.add(rng.normal(0.0, 1e3, 8), 0.02 * k)
    assert junk.warm
    assert np.allclose(junk.sigma[[0, 1, 2, 4, 5, 6]], 8.0 * np.array(SIGMA0)[[0, 1, 2, 4, 5, 6]])
    quiet = MeasurementNoise(SIGMA0, window_s=2.0, warmup_s=1.0, bounds=(0.25, 8.0))
    for k in range(300):
        quiet.add(np.ones(8), 0.02 * k)  # no noise at all: the lower bound, not 0
    assert np.allclose(quiet.sigma[[0, 1, 2]], 0.25 * SIGMA0[0])


def test_the_innovation_method_subtracts_the_prior_variance() -> None:
    """Mehra's estimate: innovations of variance P⁻ + R give R back."""
    rng = np.random.default_rng(0)
    est = MeasurementNoise(SIGMA0, method="innovation", window_s=10.0, warmup_s=1.0)
    prior = np.array([1e-4] * 3 + [0.0] + [4e-4] * 3 + [0.0])
    r = np.array([0.015**2] * 3 + [0.0] + [0.03**2] * 3 + [0.0])
    for k in range(500):
        est.add(np.zeros(8), 0.02 * k, rng.normal(0.0, 1.0, 8) * np.sqrt(prior + r), prior)
    assert est.group_sigma() == pytest.approx([0.015, 0.03], rel=0.1)


def test_a_filter_reset_is_not_noise() -> None:
    """A 25 m jump (the vehicle's estimator reset; the filter restarts at the sample) does not
    enter the estimate: its neighbours' pseudo-residuals are forgotten."""
    cfg = CompensationConfig(adaptive_noise=True, noise_window_s=3.0, noise_warmup_s=1.0,
                             noise_max_factor=1e3)
    f = StateEstimator(ModelParams(), cfg)
    rng = np.random.default_rng(4)
    t, z, _ = _telemetry(rng, 400, 0.01, jitter_s=0.0)
    z[200:, 0:3] += 25.0
    hist = CommandHistory()
    hist.add(0.0, [0.5, 0.0, 0.0, 0.5])
    worst = 0.0
    for k in range(len(t)):
        f.update(z[k], float(t[k]), hist)
        assert f.noise is not None
        worst = max(worst, f.noise.group_sigma()[0])
    assert f.resets == 1
    assert worst < 0.015


def test_the_innovation_method_flies_the_same_filter_in_c_and_in_numpy() -> None:
    """With the innovation method the numpy form updates from the ν, C and H P Hᵀ it already formed
    for the noise estimate, the compiled form forms its own: 600 samples (wind states on, a heading
    that turns, the estimate's R moving) give the same state, covariance and σ in both to 1e-9."""
    cfg = CompensationConfig(adaptive_noise=True, noise_method="innovation", noise_window_s=3.0,
                             noise_warmup_s=1.0, disturbance=True)
    kc = StateEstimator(ModelParams(), cfg, compiled=True)
    kp = StateEstimator(ModelParams(), cfg, compiled=False)
    if kc.lib is None:
        pytest.skip("no C compiler: the compiled filter is not built here")
    t, z, _ = _telemetry(np.random.default_rng(7), 600, 0.01)
    hist = CommandHistory()
    hist.add(0.0, [0.5, 0.0, 0.0, 0.5])
    for k in range(len(t)):
        xc = kc.update(z[k], float(t[k]), hist)
        xp = kp.update(z[k], float(t[k]), hist)
        np.testing.assert_allclose(xc, xp, rtol=0, atol=1e-9)
    assert kc.noise is not None
    assert kp.noise is not None
    assert kp.noise.warm
    np.testing.assert_allclose(kc.covariance, kp.covariance, rtol=0, atol=1e-9)
    np.testing.assert_allclose(kc.noise.sigma, kp.noise.sigma, rtol=1e-9, atol=0)
    assert not np.array_equal(kp.noise.sigma, SIGMA0)  # R moved: the σ fed back into both updates


def test_the_heading_rotation_is_the_one_to_body_applies() -> None:
    """Rᵀ(ψ) as a matrix (the filter's H) and as the product written out (the prediction and the
    command) are one rotation: equal for ψ around the circle, and Rᵀ(ψ)·east is (cos ψ, −sin ψ)."""
    from mavguide.control.estimation import _heading_rotation, _to_body
    w = np.array([0.3, -0.2, 0.05])
    for psi in np.linspace(-math.pi, math.pi, 13):
        rt = _heading_rotation(math.cos(psi), math.sin(psi))
        np.testing.assert_allclose(rt @ w, _to_body(w, float(psi)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(_to_body(np.array([1.0, 0.0, 0.0]), 0.5), [math.cos(0.5), -math.sin(0.5), 0.0],
                               atol=1e-15)
