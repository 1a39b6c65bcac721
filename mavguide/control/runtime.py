"""Run-time parameters of the NMPC problem: what may change between ticks without a rebuild.

The weights Q, R, R_Δ of (8), the obstacle penalty's λ_j and k_j of (6) and the timing law of
the reference (4) enter the built problem (the CasADi NLP's parameter vector ``p``, the compiled
``fastrti`` step's input) as values, not constants, so a ground station can tune them in flight
(:mod:`mavguide.link.params`) and the next tick's solve uses them, with no solver built or
compiled on the hot path.

The timing law is θ(t) = v_t·t + φ.  At the configured values φ = 0 (the paper's θ = v_t·t);
:meth:`RuntimeParams.with_speed` changes v_t at a reference time t_c and moves φ so that θ, and
with it the reference *position*, is continuous at t_c (only the reference velocity steps).

Pure: a frozen value; no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from mavguide.config import Config, ControllerConfig, ObstacleConfig

__all__ = ["RuntimeParams", "rate_weights"]


def rate_weights(ctrl: ControllerConfig, path_speed_m_s: float | None) -> tuple[float, ...]:
    """R_Δ (4) for a path of mean speed ``path_speed_m_s`` (m/s): ``controller.r_rate_diag`` with
    its x, y weights times f = clip((rate_speed_m_s / v)^rate_speed_exponent, 1,
    rate_speed_max_factor): a positive exponent makes slow paths heavier, a negative one fast
    paths (with the link's latency the faster path's commands carry more of the prediction's
    error); as configured with ``rate_speed_m_s`` unset, or without a finite positive speed."""
    r = tuple(map(float, ctrl.r_rate_diag))
    v_s = ctrl.rate_speed_m_s
    if v_s is None or path_speed_m_s is None or not (math.isfinite(path_speed_m_s) and path_speed_m_s > 0.0):
        return r
    f = min(max((v_s / path_speed_m_s) ** ctrl.rate_speed_exponent, 1.0), ctrl.rate_speed_max_factor)
    return (r[0] * f, r[1] * f, r[2], r[3])


@dataclass(frozen=True, slots=True, kw_only=True)
class RuntimeParams:
    """The values of the problem's run-time parameters.

    Attributes
    ----------
    q_diag, r_diag, r_rate_diag
        Diagonals of Q (8), R (4) and R_Δ (4) of (8) (``controller.*``), ENU/FLU state order.
    obstacle_weight, obstacle_sharpness
        λ_j and k_j (1/m²) of (6), one per obstacle in the order of the obstacle sequence the
        problem was built with (``cfg.obstacles`` for :class:`~mavguide.control.guidance.Guidance`).
    speed
        v_t = dθ/dt of the timing law (θ units per s; ``reference.speed``).
    phase
        φ of θ(t) = v_t·t + φ (θ units); 0 at the configured timing law.
    """

    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]
    r_rate_diag: tuple[float, ...]
    obstacle_weight: tuple[float, ...] = ()
    obstacle_sharpness: tuple[float, ...] = ()
    speed: float
    phase: float = 0.0

    @classmethod
    def of(cls, ctrl: ControllerConfig, obstacles: Sequence[ObstacleConfig], speed: float, *,
           path_speed_m_s: float | None = None) -> RuntimeParams:
        """The configured values: ``ctrl``'s weights (R_Δ scheduled on ``path_speed_m_s``, the
        path's mean speed in m/s, by :func:`rate_weights`), the obstacles' λ and k, v_t = ``speed``,
        φ = 0."""
        return cls(q_diag=tuple(map(float, ctrl.q_diag)), r_diag=tuple(map(float, ctrl.r_diag)),
                   r_rate_diag=rate_weights(ctrl, path_speed_m_s),
                   obstacle_weight=tuple(float(ob.weight) for ob in obstacles),
                   obstacle_sharpness=tuple(float(ob.sharpness) for ob in obstacles),
                   speed=float(speed))

    @classmethod
    def from_config(cls, cfg: Config) -> RuntimeParams:
        """The configured values of a whole configuration (obstacles: ``cfg.obstacles``; R_Δ
        scheduled on the configured path's mean speed when ``controller.rate_speed_m_s`` is set)."""
        v = None
        if cfg.controller.rate_speed_m_s is not None:
            from mavguide.control.reference import build_reference, mean_speed_m_s

            v = mean_speed_m_s(build_reference(cfg.reference))
        return cls.of(cfg.controller, cfg.obstacles, cfg.reference.speed, path_speed_m_s=v)

    def theta(self, t_s: float) -> float:
        """θ(t) = v_t·t + φ at reference time ``t_s`` (s)."""
        return self.speed * t_s + self.phase

    def with_speed(self, speed: float, t_s: float) -> RuntimeParams:
        """v_t = ``speed`` from reference time ``t_s`` (s) on, θ continuous there: φ' = θ(t_s) − v'·t_s.

        ``t_s`` not finite (not engaged yet: no reference time runs) keeps φ."""
        if not math.isfinite(t_s):
            return replace(self, speed=float(speed))
        return replace(self, speed=float(speed), phase=self.theta(t_s) - float(speed) * t_s)

    def timing(self) -> tuple[float, float]:
        """(v_t, φ), the reference's timing arguments."""
        return self.speed, self.phase

    def select(self, kept: Sequence[int]) -> RuntimeParams:
        """The same with only the obstacles at indices ``kept`` (the ones a problem contains)."""
        return replace(self, obstacle_weight=tuple(self.obstacle_weight[j] for j in kept),
                       obstacle_sharpness=tuple(self.obstacle_sharpness[j] for j in kept))

    def vector(self) -> NDArray[np.float64]:
        """[Q (8), R (4), R_Δ (4), λ (m), k (m), v_t, φ]: the tail of the problem's parameter vector."""
        return np.array([*self.q_diag, *self.r_diag, *self.r_rate_diag, *self.obstacle_weight,
                         *self.obstacle_sharpness, self.speed, self.phase], dtype=float)
