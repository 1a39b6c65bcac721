"""Truth model of the simulated vehicle: the paper's model (3) with its own *true* parameters.

Differences from the controller's model, all deliberate and seeded:
- its own K, τ (e.g. the paper's 30 % gain error: ``ModelParams.scaled_gain(1.3)``);
- RK4 integration with ``substeps`` (≥ 4) sub-steps per call, command held constant;
- the paper's wind gust (30) on any inertial axis, added to η̇ as a wind velocity (m/s);
- optional Gaussian measurement noise on what :meth:`TruthVehicle.measure` returns;
- optional ground plane z ≥ 0 (ENU, z up): on it the vehicle is *landed* and cannot sink;
- optional pure actuation delay (``actuation_delay_s``): a command acts that long after it was
  given (the smallest stand-in for the link and autopilot latency of a real vehicle; until the
  simulator has a link-latency model, ``mavguide identify``'s done-when check uses it).

Pure: time is an argument, never read from a clock.  ENU/FLU frame as in ``mavguide.control.model``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Gust, NoiseSpec
from mavguide.control.model import NX, ModelParams, dynamics

_AXES = {"x": 0, "y": 1, "z": 2}


def gust_velocity(gusts: Sequence[Gust], t_s: float) -> NDArray[np.float64]:
    """Sum of the gusts (30) active at ``t_s``: inertial ENU wind velocity (3,), m/s."""
    w = np.zeros(3)
    for g in gusts:
        if g.start_s < t_s < g.start_s + g.duration_s:
            phase = 2.0 * math.pi * (t_s - g.start_s) / g.duration_s
            w[_AXES[g.axis]] += 0.5 * g.peak_m_s * (1.0 - math.cos(phase))
    return w


def noise_sigma(noise: NoiseSpec) -> NDArray[np.float64]:
    """Per-state standard deviation (8,) for x = [x, y, z, ψ, u, v, w, r]."""
    p, v = noise.pos_m, noise.vel_m_s
    return np.array([p, p, p, noise.yaw_rad, v, v, v, noise.yaw_rate_rad_s])


class TruthVehicle:
    """The simulated vehicle's true state and its integration.

    Parameters
    ----------
    params
        The *true* K and τ.
    x0
        Initial state (8,), ENU/FLU.
    gusts, noise, seed
        Disturbances; the random generator is seeded so runs repeat exactly.
    substeps
        RK4 sub-steps per :meth:`step` call (≥ 4 per control period δ in the scenarios).
    ground
        Enforce z ≥ 0 (landed on it).
    """

    def __init__(
        self,
        params: ModelParams,
        x0: ArrayLike,
        *,
        gusts: Sequence[Gust] = (),
        noise: NoiseSpec | None = None,
        seed: int = 0,
        substeps: int = 4,
        ground: bool = False,
        t0_s: float = 0.0,
        actuation_delay_s: float = 0.0,
    ) -> None:
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        if not actuation_delay_s >= 0.0:
            raise ValueError("actuation_delay_s must be >= 0")
        self.actuation_delay_s = float(actuation_delay_s)
        self._pending: list[tuple[float, NDArray[np.float64]]] = []  # (time given, command)
        self._applied = np.zeros(4)
        x = np.asarray(x0, dtype=float).reshape(NX).copy()
        if not np.all(np.isfinite(x)):
            raise ValueError("initial state must be finite")
        self.params = params
        self.gusts = tuple(gusts)
        self.noise = noise or NoiseSpec()
        self.substeps = substeps
        self.ground = ground
        self._rng = np.random.default_rng(seed)
        self._x = x
        self._t = float(t0_s)
        self._sigma = noise_sigma(self.noise)
        if ground and self._x[2] < 0.0:
            self._x[2] = 0.0

    @property
    def state(self) -> NDArray[np.float64]:
        """True state (8,), a copy."""
        return self._x.copy()

    @property
    def t_s(self) -> float:
        """Simulation time (s)."""
        return self._t

    @property
    def landed(self) -> bool:
        """On the ground plane (only with ``ground=True``)."""
        return self.ground and self._x[2] <= 1e-6 and self._x[6] <= 1e-6

    def wind(self, t_s: float | None = None) -> NDArray[np.float64]:
        """Wind velocity (3,) ENU, m/s, at ``t_s`` (default: now)."""
        return gust_velocity(self.gusts, self._t if t_s is None else t_s)

    def _f(self, x: NDArray[np.float64], u: NDArray[np.float64], t: float) -> NDArray[np.float64]:
        xd = dynamics(x, u, self.params, np)
        if self.gusts:
            xd[0:3] += gust_velocity(self.gusts, t)
        return xd

    def step(self, u: ArrayLike, dt_s: float) -> None:
        """Advance ``dt_s`` seconds with command ``u`` (4,) held constant (RK4, sub-stepped)."""
        uu = np.asarray(u, dtype=float).reshape(4)
        if not np.all(np.isfinite(uu)):
            raise ValueError("command must be finite")
        if dt_s <= 0.0:
            return
        if self.actuation_delay_s > 0.0:
            # the command given now acts from t + delay; until then the older one still acts
            self._pending.append((self._t, uu.copy()))
            due = self._t - self.actuation_delay_s + 1e-9
            while self._pending and self._pending[0][0] <= due:
                self._applied = self._pending.pop(0)[1]
            uu = self._applied
        h = dt_s / self.substeps
        x, t = self._x, self._t
        for _ in range(self.substeps):
            k1 = self._f(x, uu, t)
            k2 = self._f(x + 0.5 * h * k1, uu, t + 0.5 * h)
            k3 = self._f(x + 0.5 * h * k2, uu, t + 0.5 * h)
            k4 = self._f(x + h * k3, uu, t + h)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
            if self.ground and x[2] < 0.0:
                x[2] = 0.0
                x[6] = max(x[6], 0.0)
        # keep yaw bounded without changing the physics
        x[3] = math.remainder(x[3], 2.0 * math.pi)
        self._x, self._t = x, t

    def measure(self) -> NDArray[np.float64]:
        """What the sensors report: the true state plus seeded Gaussian noise (8,)."""
        if not np.any(self._sigma):
            return self._x.copy()
        return self._x + self._rng.normal(0.0, 1.0, NX) * self._sigma
