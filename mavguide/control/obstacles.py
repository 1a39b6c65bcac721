"""Obstacle penalty (6): ρ = λ / (1 + exp(−k·d)), summed over obstacles.  Positions ENU, metres.

Shapes (``ObstacleConfig.shape``) and their d (m²; d = 0 on the safety boundary, d > 0 inside it):

- ``sphere`` (the paper's): d = r_s² − ‖p − c‖²;
- ``cylinder`` (a pole, a side of a gap's frame, a circular geofence exclusion): the same with
  the horizontal distance only;
- ``polygon`` (a vertical prism over a convex polygon: a polygonal geofence exclusion):
  d = r_s² − σ·√(σ² + ε²), σ the smooth signed distance of the horizontal position to the
  polygon (negative inside): with the outward unit normals n_i and offsets b_i of the m sides,
  h_i = n_iᵀ(p − c) − b_i is the distance beyond side i and

      σ = (1/β)·log Σ_i exp(β·h_i) − log(m)/β,

  a log-sum-exp (smooth) maximum of the h_i.  max_i h_i is the exact signed distance inside a
  convex polygon and at most the Euclidean distance outside it (less near a vertex); the
  log-sum-exp lies within log(m)/β above that maximum, so after the shift σ ≤ max_i h_i: never
  farther than the true distance (conservative), by at most log(m)/β (:data:`CORNER_M` sets β).
  σ·√(σ² + ε²) is σ|σ| smoothed (ε = :data:`EPS_M`), so d has the sphere's form r_s² − dist²
  outside, grows inside (the penalty saturates at λ), and is C^∞ everywhere.
- ``inclusion = true`` (cylinder of radius R = ``radius_m``, or polygon: the fence's inclusion
  zone, a soft boundary): σ is the signed distance from inside to the boundary
  (R − √(‖p − c‖²_h + ε²), or −σ_polygon), and d as for the polygon, so the penalty rises within
  r_s of the edge and saturates outside.

Near the boundary d changes by about 2·r_s per metre of σ for every shape, so k·2·r_s is the
penalty's steepness per metre.  ``lib`` selects numpy or casadi, so the NMPC cost and the
numeric diagnostics share the formula.  Pure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import ObstacleConfig

__all__ = ["CORNER_M", "EPS_M", "activation", "clearance", "distance_sq", "edges", "penalty",
           "signed_distance"]

CORNER_M = 0.05  # log(m)/β of a polygon with m = 4 sides: β = log(m)/CORNER_M (1/m)
EPS_M = 0.02     # ε of σ·√(σ² + ε²) and of the inclusion circle's √(dist² + ε²) (m)


def distance_sq(p: Any, obstacle: ObstacleConfig, center: Any | None = None) -> Any:
    """‖p − p_o‖² (sphere) or the horizontal part only (cylinder, polygon), m²."""
    c = obstacle.center_m if center is None else center
    dx, dy = p[0] - c[0], p[1] - c[1]
    if obstacle.shape != "sphere":
        return dx * dx + dy * dy
    dz = p[2] - c[2]
    return dx * dx + dy * dy + dz * dz


def edges(obstacle: ObstacleConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(outward unit normals (m, 2), offsets (m,)) of a polygon's sides, vertices relative to its
    centre: side i is {q : n_iᵀq = b_i}, the inside n_iᵀq < b_i (either vertex order)."""
    v = np.asarray(obstacle.vertices_m, dtype=float).reshape(-1, 2)
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if area2 < 0:
        v = v[::-1]  # counter-clockwise: the outward normal of edge a -> b is (dy, −dx)
    d = np.roll(v, -1, axis=0) - v
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, np.sum(n * v, axis=1)


def _lse_max(h: list[Any], beta: float, lib: Any) -> Any:
    """(1/β) log Σ exp(β h_i), evaluated about the largest h_i so it never overflows."""
    if lib is np:
        hv = np.asarray(h, float)
        top = float(np.max(hv))
        return top + float(np.log(np.sum(np.exp(beta * (hv - top))))) / beta
    top = h[0]
    for x in h[1:]:
        top = ca.fmax(top, x)
    acc: Any = 0.0
    for x in h:
        acc = acc + ca.exp(beta * (x - top))
    return top + ca.log(acc) / beta


def signed_distance(p: Any, obstacle: ObstacleConfig, center: Any | None = None, lib: Any = np) -> Any:
    """σ (m) of a polygon or an inclusion: the smooth signed horizontal distance, positive where
    the vehicle may be (outside a polygon exclusion, inside an inclusion); see the module docstring."""
    c = obstacle.center_m if center is None else center
    if obstacle.shape == "polygon":
        n, b = edges(obstacle)
        beta = math.log(max(len(b), 2)) / CORNER_M
        h = [float(n[i, 0]) * (p[0] - c[0]) + float(n[i, 1]) * (p[1] - c[1]) - float(b[i])
             for i in range(len(b))]
        s = _lse_max(h, beta, lib) - math.log(len(b)) / beta
        return -s if obstacle.inclusion else s
    # an inclusion cylinder: R − ‖p − c‖ (R = radius_m), the distance smoothed at the centre
    sqrt = np.sqrt if lib is np else ca.sqrt
    return obstacle.radius_m - sqrt(distance_sq(p, obstacle, c) + EPS_M**2)


def _d(p: Any, ob: ObstacleConfig, c: Any | None, lib: Any) -> Any:
    """d (m²) of obstacle ``ob`` at position ``p`` (module docstring)."""
    if ob.shape == "polygon" or ob.inclusion:
        sig = signed_distance(p, ob, c, lib)
        sqrt = np.sqrt if lib is np else ca.sqrt
        return ob.safe_radius_m**2 - sig * sqrt(sig * sig + EPS_M**2)
    return ob.safe_radius_m**2 - distance_sq(p, ob, c)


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
        total = total + lam * _sigmoid(k * _d(p, ob, c, lib), lib)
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
        s = _sigmoid(k * _d(p, ob, c, lib), lib)
        if lib is np:
            total = total + (s if float(lam) > 0.0 else 0.0)
        else:
            total = total + ca.if_else(lam > 0.0, s, 0.0)
    return total


def clearance(p: ArrayLike, obstacles: Sequence[ObstacleConfig]) -> float | None:
    """min_j over the obstacles of the distance to its safety boundary in metres (negative:
    inside the safety region): ‖p − c‖ − r_s (sphere, cylinder), σ − r_s (polygon, inclusion);
    None if there is no obstacle."""
    if not obstacles:
        return None
    q = np.asarray(p, dtype=float)
    out = []
    for ob in obstacles:
        if ob.shape == "polygon" or ob.inclusion:
            out.append(float(signed_distance(q, ob)) - ob.safe_radius_m)
        else:
            out.append(float(np.sqrt(distance_sq(q, ob))) - ob.safe_radius_m)
    return min(out)
