"""The telemetry's measurement noise estimated on line, for the filter's R. Pure.

:class:`MeasurementNoise` estimates the σ of the measured position and velocity over a sliding
window, by one of two methods:

- ``"innovation"``: the windowed innovation covariance of an adaptive filter (Mehra 1972; Myers
  and Tapley 1976): the innovation ν = z − H x⁻ of a filter whose prior covariance P⁻ is right
  has covariance S = H P⁻ Hᵀ + R, so over a window R ≈ cov(ν) − mean(H P⁻ Hᵀ).  It trusts the
  filter's P⁻: with a process noise Q larger than the model's real error (the daemon's default
  Q covers a 30 % gain error and gusts) P⁻ is too large and R comes out too small;
- ``"difference"``: the difference-based estimate of Gasser, Sroka and Jennen-Steinmetz (1986),
  from the telemetry alone: each sample's pseudo-residual against the straight line through its two
  neighbours, ε = z₁ − (w₀ z₀ + w₂ z₂) (weights from the three sample times), has variance
  σ² (1 + w₀² + w₂²) plus the curvature of the true motion over two sample periods (at 50 Hz and
  1 m/s² about 0.1 mm: negligible), whatever the filter's Q.

Both take a robust scale instead of the sample variance: per group of rows that share one σ (the
position x, y, z; the velocity u, v, w), the variance of a zero-mean Gaussian is median(e²) /
0.45494 (the median of a χ²₁ variable), so an outlier burst shorter than half the window moves the
estimate by at most the spread of the clean samples, never by the size of the outliers.  Bounds,
warm-up and NaN: σ stays within [``lo``, ``hi``] times the configured σ, the configured σ is used
until the window spans ``warmup_s`` and holds :data:`MIN_SAMPLES` samples, and a non-finite sample,
innovation or prior variance is ignored (the estimate is never NaN).

ψ and r keep the configured σ (their innovations come mostly from ATTITUDE samples, between the
position samples).  Times in s, σ in the measurement's units (m, m/s), frames as the filter's
(ENU/FLU).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["GROUPS", "MEDIAN_CHI2_1", "METHODS", "MIN_SAMPLES", "MeasurementNoise"]

#: the median of a χ² variable with one degree of freedom: median(ν²) = 0.45494 var(ν) for Gaussian ν
MEDIAN_CHI2_1 = 0.454936423119572
#: the rows of the state x = [x, y, z, ψ, u, v, w, r] whose σ is estimated, one σ per group
GROUPS: tuple[tuple[int, ...], ...] = ((0, 1, 2), (4, 5, 6))
#: the fewest samples (per group, each holding all its rows) before the estimate is used
MIN_SAMPLES = 20
METHODS = ("difference", "innovation")
_ROWS = [i for rows in GROUPS for i in rows]


class MeasurementNoise:
    """A bounded, robust, windowed estimate of the measurement σ (8,) of the filter's R.

    Feed every full-state sample the filter accepted (not reset on) with :meth:`add`: the
    measurement z (8,), its time, and for ``method = "innovation"`` the innovation z − x⁻ (8,) and
    the prior variances diag P⁻ (8,).  :attr:`sigma` is the σ (8,) to use for R: ``sigma0`` until
    the warm-up is over and in the rows not estimated, else per group the robust estimate (module
    doc) clipped to [lo·σ₀, hi·σ₀].  Recomputed every ``every_s`` (a median of the window per
    sample would cost more than the filter).

    Parameters
    ----------
    sigma0 : array_like, shape (8,)
        The configured σ (``compensation.measurement_sigma``): the start, and the bounds' scale.
    method : str
        ``"difference"`` or ``"innovation"`` (module doc).
    window_s : float
        The span of samples the estimate uses (s).
    warmup_s : float
        The estimate is used once its samples span this long (s; at most ``window_s``).
    bounds : (float, float)
        (lo, hi): σ stays within lo·σ₀ … hi·σ₀ (0 < lo ≤ 1 ≤ hi).
    every_s : float
        How often the estimate is recomputed (s).
    """

    def __init__(self, sigma0: ArrayLike, *, method: str = "difference", window_s: float = 5.0,
                 warmup_s: float = 2.0, bounds: tuple[float, float] = (0.25, 8.0),
                 every_s: float = 0.5) -> None:
        s0 = np.asarray(sigma0, float).reshape(8)
        if not (np.isfinite(s0).all() and (s0 > 0).all()):
            raise ValueError(f"sigma0 must be finite and > 0, got {s0!r}")
        lo, hi = float(bounds[0]), float(bounds[1])
        if not 0.0 < lo <= 1.0 <= hi < math.inf:
            raise ValueError(f"bounds must satisfy 0 < lo <= 1 <= hi, got {bounds!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.sigma0 = s0
        self.method = method
        self.window_s = float(window_s)
        self.warmup_s = min(float(warmup_s), self.window_s)
        self.lo, self.hi = lo, hi
        self.every_s = float(every_s)
        self._sigma = s0.copy()
        # per group: (t, e² of each row (the squared innovation or the normalised pseudo-residual),
        # the prior variance to subtract (0 for the difference method))
        self._samples: list[deque[tuple[float, tuple[float, ...], float]]] = [deque() for _ in GROUPS]
        self._last: list[tuple[float, NDArray[np.float64]]] = []  # the two samples before (difference)
        self._next_s = -math.inf
        #: how many estimates have been made (0: still the configured σ)
        self.estimates = 0

    @property
    def sigma(self) -> NDArray[np.float64]:
        """The σ (8,) of [x, y, z, ψ, u, v, w, r] to use for R now (m, rad, m/s, rad/s)."""
        return self._sigma.copy()

    @property
    def warm(self) -> bool:
        """Whether the estimate has replaced the configured σ."""
        return self.estimates > 0

    def restart(self) -> None:
        """Forget the samples before (a filter reset: the neighbours of a jump are not noise); the
        σ estimated so far stays."""
        self._last.clear()

    def add(self, z: ArrayLike, t_s: float, innovation: ArrayLike | None = None,
            prior_var: ArrayLike | None = None) -> bool:
        """One accepted full-state sample z (8,) at ``t_s`` (s); for the innovation method also its
        innovation z − x⁻ (8,) and the prior variances diag P⁻ (8,).  A group whose values are not
        all finite is skipped for this sample.  Returns whether :attr:`sigma` changed."""
        if not math.isfinite(t_s):
            return False
        if self.method == "innovation":
            if innovation is None or prior_var is None:
                return False
            nu = np.asarray(innovation, float).reshape(8)
            pv = np.asarray(prior_var, float).reshape(8)
            for g, rows in enumerate(GROUPS):
                self._push(g, t_s, tuple(float(nu[i]) ** 2 for i in rows), float(np.mean(pv[list(rows)])))
        else:
            zz = np.asarray(z, float).reshape(8)
            if not np.isfinite(zz[_ROWS]).all():
                return False
            if self._last and not t_s > self._last[-1][0]:
                return False
            self._last.append((float(t_s), zz.copy()))
            if len(self._last) > 3:
                del self._last[0]
            if len(self._last) == 3:
                (t0, z0), (t1, z1), (t2, z2) = self._last
                a = (t2 - t1) / (t2 - t0)  # z1 against the chord z0 -> z2 at t1: a z0 + (1 - a) z2
                b = 1.0 - a
                c2 = 1.0 + a * a + b * b  # var(ε) / σ²
                eps = z1 - (a * z0 + b * z2)
                for g, rows in enumerate(GROUPS):
                    self._push(g, t1, tuple(float(eps[i]) ** 2 / c2 for i in rows), 0.0)
        if t_s < self._next_s:
            return False
        self._next_s = t_s + self.every_s
        return self._estimate()

    def _push(self, g: int, t_s: float, e2: tuple[float, ...], prior: float) -> None:
        if all(map(math.isfinite, e2)) and math.isfinite(prior) and prior >= 0.0:
            q = self._samples[g]
            q.append((t_s, e2, prior))
            while q and q[0][0] < t_s - self.window_s:
                q.popleft()

    def _estimate(self) -> bool:
        new = self._sigma.copy()
        changed = False
        for g, rows in enumerate(GROUPS):
            q = self._samples[g]
            if len(q) < MIN_SAMPLES or q[-1][0] - q[0][0] < self.warmup_s:
                continue
            e2 = np.fromiter((v for _, vals, _ in q for v in vals), float, len(q) * len(rows))
            var = float(np.median(e2)) / MEDIAN_CHI2_1 - float(np.mean([pm for _, _, pm in q]))
            sig = math.sqrt(var) if var > 0.0 else 0.0
            for i in rows:
                s0 = float(self.sigma0[i])
                new[i] = min(max(sig, self.lo * s0), self.hi * s0)
            changed = True
        if changed and np.isfinite(new).all():
            self._sigma = new
            self.estimates += 1
            return True
        return False

    def group_sigma(self) -> list[float]:
        """The σ of each group (position m, velocity m/s), in :data:`GROUPS` order."""
        return [float(self._sigma[rows[0]]) for rows in GROUPS]
