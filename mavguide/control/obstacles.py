"""Obstacle penalty (6): ρ = λ / (1 + exp(−k·d)), d = r_s² − ‖p − p_o‖², summed over obstacles.

Shapes: the paper's ``sphere`` (3-D distance) and a vertical ``cylinder`` (horizontal
distance only; a pole, or a side of a gap's frame).  Positions ENU, metres.  Pure.

``lib`` selects numpy or casadi, so the NMPC cost and the numeric diagnostics share the formula.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from mavguide.config import ObstacleConfig

__all__ = ["activation", "clearance", "distance_sq", "penalty"]


def distance_sq(p: Any, obstacle: ObstacleConfig, center: Any | None = None) -> Any:
    """‖p − p_o‖² (sphere) or the horizontal part only (cylinder), m²."""
    c = obstacle.center_m if center is None else center
    dx, dy = p[0] - c[0], p[1] - c[1]
    if obstacle.shape == "cylinder":
        return dx * dx + dy * dy
    dz = p[2] - c[2]
    return dx * dx + dy * dy + dz * dz


def _sigmoid(a: Any, lib: Any) -> Any:
    # 1/(1+exp(-a)) written so that neither branch overflows for large |a|
    if lib is np:
        return float(0.5 * (1.0 + np.tanh(0.5 * a)))
    return 0.5 * (1.0 + ca.tanh(0.5 * a))


def penalty(p: Any, obstacles: Sequence[ObstacleConfig], centers: Sequence[Any] | None = None,
            lib: Any = np, *, weights: Sequence[Any] | None = None,
            sharpness: Sequence[Any] | None = None) -> Any:
    """Σ λ_j / (1 + exp(−k_j d_j)) at position ``p`` (3,).

    ``centers``, ``weights`` (λ_j) and ``sharpness`` (k_j, 1/m²) optionally replace each
    obstacle's configured value (the NMPC passes them as parameters of its problem, so obstacles
    move and are tuned without rebuilding the solver).
    1/(1 + e^{−a}) = ½(1 + tanh(a/2)) exactly; the tanh form never overflows.
    """
    total: Any = 0.0
    for j, ob in enumerate(obstacles):
        c = None if centers is None else centers[j]
        lam = ob.weight if weights is None else weights[j]
        k = ob.sharpness if sharpness is None else sharpness[j]
        d = ob.safe_radius_m**2 - distance_sq(p, ob, c)
        total = total + lam * _sigmoid(k * d, lib)
    return total


def activation(p: Any, obstacles: Sequence[ObstacleConfig], centers: Sequence[Any] | None = None,
               lib: Any = np, *, weights: Sequence[Any] | None = None,
               sharpness: Sequence[Any] | None = None) -> Any:
    """σ = Σ_j ρ_j/λ_j = Σ_j 1/(1 + exp(−k_j d_j)) over the obstacles with λ_j > 0, in [0, #obstacles]:
    the penalty normalised by its weights (the certificate's proximity measure); an obstacle
    tuned to λ_j = 0 counts 0.  Arguments as :func:`penalty`."""
    total: Any = 0.0
    for j, ob in enumerate(obstacles):
        c = None if centers is None else centers[j]
        lam = ob.weight if weights is None else weights[j]
        k = ob.sharpness if sharpness is None else sharpness[j]
        s = _sigmoid(k * (ob.safe_radius_m**2 - distance_sq(p, ob, c)), lib)
        if lib is np:
            total = total + (s if float(lam) > 0.0 else 0.0)
        else:
            total = total + ca.if_else(lam > 0.0, s, 0.0)
    return total


def clearance(p: ArrayLike, obstacles: Sequence[ObstacleConfig]) -> float | None:
    """min_j (distance_j − r_s,j) in metres (negative: inside a safety region); None if no obstacle."""
    if not obstacles:
        return None
    q = np.asarray(p, dtype=float)
    return min(float(np.sqrt(distance_sq(q, ob))) - ob.safe_radius_m for ob in obstacles)
