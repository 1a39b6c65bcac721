"""The one summary of a closed-loop run: the ``summary.json`` numbers of scenarios, flights and sweeps.

:func:`summarize` takes the arrays of a run (one row per control step or guided tick) and
returns the keys of :data:`SUMMARY_KEYS` plus a few extras.  The daemon's flight recorder (and
through it every in-process run of the one loop, :mod:`mavguide_sim.scenarios`) and the sweep
call it, so a number means the same thing everywhere.  ENU/FLU frame.  Pure (numpy only).

Definitions (``half`` = the samples with t ≥ t_last/2, t the run's time, 0 at its start):

- ``rmse_pos_m`` / ``rmse_yaw_rad``: RMS of ‖p − p_r‖ (m) / |wrap(ψ − ψ_r)| (rad) over ``half``;
- ``final_pos_err_m``: ‖p − p_r‖ at the last sample (m);
- ``max_abs_u``: max |u_i| over all samples and axes (m/s, rad/s);
- ``min_obstacle_clearance_m``: min(distance − r_s) over the finite clearances (None without obstacles);
- ``fallback_steps``: samples that flew h(x) instead of the NMPC's plan;
- ``slack_max``: the largest finite slack of (7e) (0 when none);
- ``solve_ms_p50`` / ``solve_ms_p99``: percentiles of the finite solve times (ms; None when none);
- ``horizon_min`` / ``horizon_max``: N over the samples (0 for h(x) alone);
- ``steps``: number of samples;
- extras: ``max_pos_err_second_half_m``, ``u_total_variation`` (Σ|u_k+1 − u_k| over axes),
  ``entered_safety_region`` (some clearance < 0).

:func:`progress_summary` (both timings; ``reference.timing``): ``rmse_contouring_m`` RMS of the
contouring error ‖e_c‖ over the whole run (m), ``max_abs_lag_m`` max |e_l| (m; e_c, e_l against the
reference point of each sample, :func:`mavguide.control.reference.contour_lag`),
``path_complete_s`` the time from the first sample to the first one whose θ reached the path's end
(s; None when it never did), ``theta_final`` θ at the last sample.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from mavguide.link.frames import wrap_angle

__all__ = ["SUMMARY_KEYS", "certificate_summary", "progress_summary", "summarize"]

SUMMARY_KEYS = (
    "rmse_pos_m", "rmse_yaw_rad", "final_pos_err_m", "max_abs_u", "min_obstacle_clearance_m",
    "fallback_steps", "slack_max", "solve_ms_p50", "solve_ms_p99", "horizon_min", "horizon_max", "steps",
)
EXTRA_KEYS = ("max_pos_err_second_half_m", "u_total_variation", "entered_safety_region")


def summarize(
    t_s: ArrayLike,
    state: ArrayLike,
    ref: ArrayLike,
    command: ArrayLike,
    *,
    fallback: ArrayLike,
    slack: ArrayLike,
    clearance_m: ArrayLike,
    solve_ms: ArrayLike,
    horizon: ArrayLike,
    label: str,
) -> dict[str, Any]:
    """The summary of one run.

    ``t_s`` (n,) time of each sample (s); ``state``/``ref`` (n, 8) state and reference (ENU/FLU,
    ψ_r unwrapped is fine); ``command`` (n, 4) the applied command; ``fallback`` (n,) bool;
    ``slack``, ``clearance_m``, ``solve_ms`` (n,) with NaN for "none"; ``horizon`` (n,) N.
    With n = 0 every metric is None (``steps`` 0, ``fallback_steps`` 0).
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    out: dict[str, Any] = {"label": label}
    if t.size == 0:
        out.update({k: None for k in (*SUMMARY_KEYS, *EXTRA_KEYS)})
        out.update({"steps": 0, "fallback_steps": 0})
        return out
    x = np.asarray(state, dtype=float).reshape(t.size, -1)
    xr = np.asarray(ref, dtype=float).reshape(t.size, -1)
    u = np.asarray(command, dtype=float).reshape(t.size, -1)
    pos_err = np.linalg.norm(x[:, 0:3] - xr[:, 0:3], axis=1)
    yaw_err = np.abs(np.asarray(wrap_angle(x[:, 3] - xr[:, 3])))
    half = t >= 0.5 * t[-1]
    sl = np.asarray(slack, dtype=float).reshape(-1)
    sl = sl[np.isfinite(sl)]
    clr = np.asarray(clearance_m, dtype=float).reshape(-1)
    clr = clr[np.isfinite(clr)]
    ms = np.asarray(solve_ms, dtype=float).reshape(-1)
    ms = ms[np.isfinite(ms)]
    hz = np.asarray(horizon).reshape(-1)
    out.update({
        "rmse_pos_m": float(np.sqrt(np.mean(pos_err[half] ** 2))),
        "rmse_yaw_rad": float(np.sqrt(np.mean(yaw_err[half] ** 2))),
        "final_pos_err_m": float(pos_err[-1]),
        "max_abs_u": float(np.max(np.abs(u))),
        "min_obstacle_clearance_m": float(np.min(clr)) if clr.size else None,
        "fallback_steps": int(np.sum(np.asarray(fallback, dtype=bool))),
        "slack_max": float(np.max(sl)) if sl.size else 0.0,
        "solve_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
        "solve_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
        "horizon_min": int(np.min(hz)),
        "horizon_max": int(np.max(hz)),
        "steps": int(t.size),
        "max_pos_err_second_half_m": float(np.max(pos_err[half])),
        "u_total_variation": float(np.sum(np.abs(np.diff(u, axis=0)))),
        "entered_safety_region": bool(clr.size and np.min(clr) < 0.0),
    })
    return out


def progress_summary(t_s: ArrayLike, contouring_m: ArrayLike, lag_m: ArrayLike, theta: ArrayLike,
                     theta_end: float) -> dict[str, Any]:
    """Progress along the path over a run (see the module docstring); one row per sample, NaN
    entries ignored.  Empty without samples."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    if t.size == 0:
        return {}
    ec = np.asarray(contouring_m, dtype=float).reshape(-1)
    el = np.asarray(lag_m, dtype=float).reshape(-1)
    th = np.asarray(theta, dtype=float).reshape(-1)
    ec, el = ec[np.isfinite(ec)], el[np.isfinite(el)]
    done = np.flatnonzero(np.isfinite(th) & (th >= theta_end - 1e-6 * max(1.0, abs(theta_end))))
    return {
        "rmse_contouring_m": float(np.sqrt(np.mean(ec ** 2))) if ec.size else None,
        "max_abs_lag_m": float(np.max(np.abs(el))) if el.size else None,
        "path_complete_s": float(t[done[0]] - t[0]) if done.size else None,
        "theta_final": float(th[np.isfinite(th)][-1]) if np.isfinite(th).any() else None,
    }


def certificate_summary(t_s: ArrayLike, lyapunov: ArrayLike, bound: ArrayLike, v1: ArrayLike,
                        scale: ArrayLike) -> dict[str, Any]:
    """The discrete contraction certificate over a run (one row per tick; see
    :func:`mavguide.control.backstepping.certificate_bound`).

    - ``certificate_model_violations``: ticks whose command's model-predicted V(x̂₁) (``v1``)
      exceeds the ``bound`` (0 in stability mode "discrete" by construction);
    - ``certificate_projected_steps``: ticks where the plan's û₀ was moved toward sat h(x)
      (``scale`` < 1);
    - ``certificate_measured_excess_max``: max over k of V(x_{k+1}) − bound_k with the V measured at
      the next tick (``lyapunov``): the true plant differs from the model (gain error, gusts,
      noise), so this says how far the real V went above what the model certified (None: no rows);
    - ``v_increase_sum``: Σ max(V_{k+1} − V_k, 0).

    Empty when the arrays are missing (a controller that reports no certificate).
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    b = np.asarray(bound, dtype=float).reshape(-1)
    if b.size != t.size or t.size < 2:
        return {}
    vv = np.asarray(lyapunov, dtype=float).reshape(-1)
    v1a = np.asarray(v1, dtype=float).reshape(-1)
    sc = np.asarray(scale, dtype=float).reshape(-1)
    ok = np.isfinite(b) & np.isfinite(v1a)
    tol = 1e-9 * (1.0 + np.abs(b))
    excess = vv[1:] - b[:-1]
    excess = excess[np.isfinite(excess)]
    dv = np.diff(vv)
    return {
        "certificate_model_violations": int(np.sum(ok & (v1a > b + tol))),
        "certificate_projected_steps": int(np.sum(np.isfinite(sc) & (sc < 1.0))),
        "certificate_measured_excess_max": float(np.max(excess)) if excess.size else None,
        "v_increase_sum": float(np.sum(np.clip(dv[np.isfinite(dv)], 0.0, None))),
    }
