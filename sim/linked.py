"""A link-delayed plant for the runner: :class:`TruthVehicle` behind a simulated telemetry/command link.

What the daemon lives with, in-process (``mavguide evaluate``): telemetry samples are taken at
``telemetry_hz`` (true state plus seeded Gaussian noise), reach the controller ``rtt/2`` after
they were taken and carry their vehicle timestamps (a TIMESYNC-aligned clock); a command leaves
``solve_s`` after the controller's tick and acts on the vehicle ``rtt/2`` plus the vehicle's own
actuation delay later.  The physics runs in sub-steps of at most :data:`PHYS_STEP_S`, the command
in effect switching at the sub-step where it arrives.

As a :class:`mavguide_sim.runner.Plant`: ``measure()`` returns the samples that reached the
controller by the current sample instant, one row ``[t_taken_s, x, y, z, ψ, u, v, w, r]`` each
(ENU/FLU, s, m, rad, m/s, rad/s; shape (n, 9), possibly n = 0), the same rows until the next
``step``; ``step(u, dt_s)`` sends ``u`` at this sample + ``solve_s`` and advances to the next
sample.  The sample instants are k·δ with k counted here, exactly the runner's.  The controller
in front of it is :class:`mavguide_sim.runner.CompensatedLoop` built with the same
:class:`LinkSpec`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import NoiseSpec
from mavguide_sim.vehicle import TruthVehicle

__all__ = ["PHYS_STEP_S", "LinkSpec", "LinkedPlant"]

PHYS_STEP_S = 0.005  # the physics sub-step (s)
_EPS_S = 1e-12       # time comparisons (s)


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """The simulated link and vehicle timing (s, Hz)."""

    rtt_s: float = 0.06
    jitter_s: float = 0.0           # extra delay U(0, jitter) per datagram, each way, order kept
    telemetry_hz: float = 50.0
    solve_s: float = 0.005          # wall time from the tick to the command leaving
    actuation_delay_s: float = 0.0  # the vehicle's own delay from setpoint received to response

    @property
    def one_way_s(self) -> float:
        """The one-way latency, ``rtt/2`` (s)."""
        return 0.5 * self.rtt_s

    @property
    def mean_one_way_s(self) -> float:
        """The mean one-way latency, ``rtt/2 + jitter/2`` (s): what half a TIMESYNC round trip
        measures."""
        return 0.5 * self.rtt_s + 0.5 * self.jitter_s


class LinkedPlant:
    """``vehicle`` behind the link ``link``, telemetry noise ``noise`` drawn from ``seed``.

    With ``link.jitter_s`` every datagram (telemetry sample, command) takes ``rtt/2`` plus
    U(0, jitter) from a generator of its own (seeded from ``seed``: the noise draws stay those of
    a link without jitter), and never overtakes the one before it, as a serial line or a MAVLink
    radio delivers (:class:`mavguide_sim.link.LinkModel`, the simulator's link, does the same).
    The vehicle is taken to have sat at its current state for the sample period ``dt_s`` (s)
    before t = 0: the samples of that period are already in flight.
    """

    def __init__(self, vehicle: TruthVehicle, link: LinkSpec, noise: NoiseSpec, *, dt_s: float,
                 seed: int = 0) -> None:
        self.vehicle = vehicle
        self.link = link
        self._rng = np.random.default_rng(seed)
        self._jitter_rng = np.random.default_rng([seed, 3])
        self._last_tel_arrival = -np.inf
        self._last_cmd_acts = -np.inf
        self._sigma = np.array([noise.pos_m] * 3 + [noise.yaw_rad] + [noise.vel_m_s] * 3
                               + [noise.yaw_rate_rad_s])
        self._t_tel = 1.0 / link.telemetry_hz
        self._tel_q: deque[tuple[float, float, NDArray[np.float64]]] = deque()  # (arrival, taken, z)
        self._cmd_q: deque[tuple[float, NDArray[np.float64]]] = deque()        # (acts at, u)
        self._u = np.zeros(4)
        self._arrived: list[tuple[float, NDArray[np.float64]]] = []
        self._k = 0          # sample index
        self._t_tick = 0.0   # this sample's instant k·δ (s)
        self._t = 0.0        # physics time (s)
        self._next_tel = -dt_s
        while self._next_tel < -_EPS_S:
            self._sample()
        self._next_tel = 0.0
        self._samples_due()

    def _sample(self) -> None:
        z = self.vehicle.state + self._rng.normal(0.0, 1.0, 8) * self._sigma
        arrival = max(self._next_tel + self.link.one_way_s + self._jitter(), self._last_tel_arrival)
        self._last_tel_arrival = arrival
        self._tel_q.append((arrival, self._next_tel, z))
        self._next_tel += self._t_tel

    def _jitter(self) -> float:
        j = self.link.jitter_s
        return float(self._jitter_rng.uniform(0.0, j)) if j > 0.0 else 0.0

    def _samples_due(self) -> None:
        while self._next_tel <= self._t + _EPS_S:
            self._sample()

    @property
    def state(self) -> NDArray[np.float64]:
        """True state (8,)."""
        return self.vehicle.state

    def wind(self, t_s: float | None = None) -> NDArray[np.float64]:
        """Wind velocity (3,) (m/s, ENU) now."""
        return self.vehicle.wind(t_s)

    def measure(self) -> NDArray[np.float64]:
        """The samples (n, 9) ``[t_taken_s, state (8,)]`` that reached the controller by this sample."""
        while self._tel_q and self._tel_q[0][0] <= self._t_tick + _EPS_S:
            _, taken, z = self._tel_q.popleft()
            self._arrived.append((taken, z))
        if not self._arrived:
            return np.zeros((0, 9))
        return np.array([np.concatenate([[taken], z]) for taken, z in self._arrived])

    def step(self, u: ArrayLike, dt_s: float) -> None:
        """Send ``u`` (4,) at this sample + ``solve_s``; advance the physics to the next sample k·δ."""
        acts = max(self._t_tick + self.link.solve_s + self.link.one_way_s + self._jitter()
                   + self.link.actuation_delay_s, self._last_cmd_acts)
        self._last_cmd_acts = acts
        self._cmd_q.append((acts, np.asarray(u, dtype=float).reshape(4).copy()))
        self._arrived = []
        self._k += 1
        t_next = self._k * dt_s
        self._t_tick = t_next
        while self._t < t_next - _EPS_S:
            h = min(PHYS_STEP_S, t_next - self._t)
            self._samples_due()
            while self._cmd_q and self._cmd_q[0][0] <= self._t + _EPS_S:
                self._u = self._cmd_q.popleft()[1]
            self.vehicle.step(self._u, h)
            self._t += h
        self._samples_due()  # a sample due exactly at the sample instant
