"""Truth model of the simulated vehicle: the paper's model (3) with its own *true* parameters.

Differences from the controller's model, all deliberate and seeded:
- its own K, τ (e.g. the paper's 30 % gain error: ``ModelParams.scaled_gain(1.3)``);
- RK4 integration with ``substeps`` (≥ 4) sub-steps per call, command held constant;
- the paper's wind gust (30) on any inertial axis, added to η̇ as a wind velocity (m/s);
- optional Gaussian measurement noise on what :meth:`TruthVehicle.measure` returns;
- optional ground plane z ≥ 0 (ENU, z up): on it the vehicle is *landed* and cannot sink;
- optional pure actuation delay (``actuation_delay_s``): a command acts exactly that long after
  it was given, a FIFO by time (a step is split where a queued command falls due, so the delay
  is not rounded to the step); the vehicle's own setpoint-to-response latency, used by
  ``mavguide-sim``, the in-process runs (:mod:`mavguide_sim.flight`) and ``identify``.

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
_DUE_EPS_S = 1e-9  # a queued command due within this of a step boundary acts from that boundary


def gust_velocity(gusts: Sequence[Gust], t_s: float) -> NDArray[np.float64]:
    """Sum of the gusts (30) active at ``t_s``: inertial ENU wind velocity (3,), m/s."""
    return np.array(_gust_floats(gusts, t_s), dtype=float)


def _gust_floats(gusts: Sequence[Gust], t_s: float) -> list[float]:
    """:func:`gust_velocity` as a list of 3 floats (the integration's hot path)."""
    w = [0.0, 0.0, 0.0]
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
        self._pending: list[tuple[float, NDArray[np.float64]]] = []  # (time it acts from, command)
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
        self._rates_of: ModelParams | None = None
        self._rates_f: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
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
        """Advance ``dt_s`` seconds with command ``u`` (4,) given now (RK4, sub-stepped).

        Without an actuation delay ``u`` acts over the whole step.  With one, ``u`` joins the
        queue and acts from now + ``actuation_delay_s``; until then the older commands act, each
        from its own time, the step split where one falls due (a split segment gets its share of
        the ``substeps``, at least one).
        """
        uu = np.asarray(u, dtype=float).reshape(4)
        if not np.all(np.isfinite(uu)):
            raise ValueError("command must be finite")
        if dt_s <= 0.0:
            return
        if self.actuation_delay_s <= 0.0:
            self._integrate(uu, dt_s, self.substeps)
            return
        self._pending.append((self._t + self.actuation_delay_s, uu.copy()))
        t_end = self._t + dt_s
        split = False
        while True:
            while self._pending and self._pending[0][0] <= self._t + _DUE_EPS_S:
                self._applied = self._pending.pop(0)[1]
            nxt = self._pending[0][0] if self._pending else math.inf
            if nxt >= t_end - _DUE_EPS_S:  # nothing falls due inside the rest of the step
                if not split:
                    self._integrate(self._applied, dt_s, self.substeps)
                    return
                self._integrate(self._applied, t_end - self._t, self._share(t_end - self._t, dt_s))
                self._t = t_end
                return
            seg = nxt - self._t
            self._integrate(self._applied, seg, self._share(seg, dt_s))
            split = True

    def _share(self, seg_s: float, dt_s: float) -> int:
        """RK4 sub-steps of a segment ``seg_s`` of a step ``dt_s`` (s): its share, at least one."""
        return max(1, math.ceil(self.substeps * seg_s / dt_s - 1e-9))

    def _integrate(self, u: NDArray[np.float64], dt_s: float, substeps: int) -> None:
        """RK4 over ``dt_s`` (s) in ``substeps`` equal sub-steps, ``u`` held; ground; yaw wrapped.

        On plain floats, operation for operation what :meth:`_integrate_array` (the numpy form
        through :func:`~mavguide.control.model.dynamics`) computes, at a fraction of its cost (the
        vehicle's integration was a quarter of an in-process flight's CPU);
        ``tests/unit/test_vehicle.py`` pins the two to the same bits."""
        h = dt_s / substeps
        hh, h6 = 0.5 * h, h / 6.0
        if self._rates_of is not self.params:  # S, F diagonals, as ModelParams computes them
            p = self.params
            self._rates_f = (tuple(float(v) for v in p.s_diag), tuple(float(v) for v in p.f_diag))
            self._rates_of = p
        sd, fd = self._rates_f
        s0, s1, s2, s3 = sd
        f0, f1, f2, f3 = fd
        u0, u1, u2, u3 = (float(v) for v in u)
        b0, b1, b2, b3 = f0 * u0, f1 * u1, f2 * u2, f3 * u3
        gusts = self.gusts
        cos, sin = math.cos, math.sin

        def f(x: list[float], t: float) -> list[float]:
            c, s = cos(x[3]), sin(x[3])
            xu, xv = x[4], x[5]
            d = [c * xu - s * xv, s * xu + c * xv, x[6], x[7],
                 s0 * xu + b0, s1 * xv + b1, s2 * x[6] + b2, s3 * x[7] + b3]
            if gusts:
                w0, w1, w2 = _gust_floats(gusts, t)
                d[0] += w0
                d[1] += w1
                d[2] += w2
            return d

        x, t = self._x.tolist(), self._t
        for _ in range(substeps):
            k1 = f(x, t)
            k2 = f([a + hh * k for a, k in zip(x, k1, strict=True)], t + 0.5 * h)
            k3 = f([a + hh * k for a, k in zip(x, k2, strict=True)], t + 0.5 * h)
            k4 = f([a + h * k for a, k in zip(x, k3, strict=True)], t + h)
            x = [a + h6 * (((p + 2.0 * q) + 2.0 * r) + z)
                 for a, p, q, r, z in zip(x, k1, k2, k3, k4, strict=True)]
            t += h
            if self.ground and x[2] < 0.0:
                x[2] = 0.0
                x[6] = max(x[6], 0.0)
        # keep yaw bounded without changing the physics
        x[3] = math.remainder(x[3], 2.0 * math.pi)
        self._x, self._t = np.array(x, dtype=float), t

    def _integrate_array(self, u: NDArray[np.float64], dt_s: float, substeps: int) -> None:
        """:meth:`_integrate` in numpy through :func:`~mavguide.control.model.dynamics` (the
        reference the float form is tested against)."""
        h = dt_s / substeps
        x, t = self._x, self._t
        for _ in range(substeps):
            k1 = self._f(x, u, t)
            k2 = self._f(x + 0.5 * h * k1, u, t + 0.5 * h)
            k3 = self._f(x + 0.5 * h * k2, u, t + 0.5 * h)
            k4 = self._f(x + h * k3, u, t + h)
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
