"""``mavguide check``: validate a config, print its profile and the keys that differ from the
daemon's defaults, the problem size and the Theorem 4.3 bound (23).

Reads files (so it is not part of the pure core) but computes nothing the core does not.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from mavguide import config as cfgmod
from mavguide.control.backstepping import feasibility_bound
from mavguide.control.model import NU, NX
from mavguide.control.nmpc import Layout
from mavguide.control.reference import derivative_bounds, validate_config

__all__ = ["check_report", "profile_report"]


def _set_in(data: Any, key: str) -> bool:
    """Whether the raw file data sets the dotted ``key`` (or a table containing it)."""
    node = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        return "[" + ", ".join(_value(float(x)) if isinstance(x, float) else str(x) for x in v) + "]"
    if isinstance(v, tuple):
        return f"{len(v)} table(s)" if v else "[]"
    return str(v)


def profile_report(cfg: cfgmod.Config, data: Any) -> list[str]:
    """The profile in force and every key whose value differs from the daemon's default, with its
    value, the default and where it comes from (``data``: the file's raw TOML tables)."""
    what = {"default": "the daemon's defaults, for a real vehicle",
            "paper": "the paper's section-5 settings, for reproducing the paper: not for a real vehicle"}
    lines = [f"profile: {cfg.profile} ({what[cfg.profile]})"]
    diff = [d for d in cfgmod.non_default_keys(cfg) if d[0] != "profile"]
    if not diff:
        lines.append("non-default keys in force: none (every key at the daemon's default)")
        return lines
    lines.append(f"non-default keys in force ({len(diff)}):")
    prof = cfgmod.profile_keys(cfg.profile)
    width = max(len(k) for k, _v, _d in diff)
    for key, v, d in diff:
        origin = "the file" if _set_in(data, key) or key not in prof else f"profile {cfg.profile}"
        lines.append(f"  {key:<{width}} = {_value(v)}   (from {origin}; daemon default {_value(d)})")
    return lines


def check_report(path: str | Path) -> str:
    """Human-readable report; raises ``ConfigError`` when the file is invalid."""
    cfg = cfgmod.load(path)
    with Path(path).open("rb") as fh:  # load() read it already: only the keys it sets
        data = tomllib.load(fh)
    c, h = cfg.controller, cfg.horizon
    ref = validate_config(cfg)
    lines = [f"{path}: valid", *profile_report(cfg, data)]
    n = c.horizon
    r = cfg.reference
    progress = r.timing == "progress"
    nx, nu = NX + int(progress), NU + int(progress)
    n_var = Layout(n, 1 if c.stability == "paper" else 0, nx, nu).nw
    n_con = nx * n + (0 if c.stability == "off" else 1)
    what = {"discrete": "the discrete contraction certificate V(x̂₁) ≤ bound",
            "paper": "the paper's contraction constraint (7e), with 1 slack on the first stage",
            "off": "no contraction constraint"}[c.stability]
    lines.append(
        f"NMPC: solver {c.solver}, {c.integrator} discretisation, δ = {c.dt_s:g} s, N = {n} "
        f"(adaptive {h.n_min}..{h.n_max} by {h.delta_n}, ω = {h.omega:g}) -> {n_var} variables "
        f"({nx} states + {nu} inputs per stage), {n_con} constraints ({what}), "
        f"{len(cfg.obstacles)} obstacle(s)"
    )
    lines.append(
        f"reference: {r.path}, v_t = {r.speed:g}, "
        f"duration {r.duration_s:g} s, origin {r.origin}"
    )
    if progress:
        v_max = r.max_speed if r.max_speed is not None else r.speed
        ramp = c.progress_weight / (2.0 * c.progress_rate_weight) if c.progress_rate_weight else math.inf
        lines.append(
            f"timing: progress — θ a state of the NMPC, dθ/dt = v_θ ∈ [0, {v_max:g}] chosen each tick "
            f"(s_max = {r.rate_max:g} × v_t; up to {max(r.rate_max, c.progress_boost):g} × v_t while the "
            f"obstacle penalty acts at the vehicle beside a clear path, controller.progress_boost); "
            f"lag weight {c.lag_weight:g} once the reference is "
            f"{c.lag_deadband_m:g} m ahead (within it, and across the path: q_diag's x, y, z), "
            f"reward {c.progress_weight:g} per metre of path, path-speed change weight "
            f"{c.progress_rate_weight:g} (the reference speeds up by ≈ {ramp:.3g} m/s per tick); "
            f"it starts at rest at engage and ends at θ = {r.speed * r.duration_s:g} "
            f"(τ = {r.duration_s:g} s) or {r.progress_time_limit_s:g} s after engage, whichever is first"
        )
    else:
        lines.append("timing: clock — θ = v_t·t (the paper's)")
    eta1, eta2 = derivative_bounds(ref, r.duration_s)
    if progress:  # η̇_r scales with the rate, η̈_r with its square: the bounds at the box's top
        top = max(r.rate_max, c.progress_boost) if cfg.obstacles else r.rate_max
        eta1, eta2 = eta1 * top, eta2 * top ** 2
    x0 = np.asarray(cfg.truth.initial_state, dtype=float)
    offset = np.zeros(3)
    where = "truth.initial_state"
    if cfg.reference.origin == "engage":
        # the path is translated to start where the vehicle engages: x₀ sits on S(0) itself
        offset = x0[0:3] - ref.position(0.0)
        where = "truth.initial_state, path translated there (origin = engage)"
    # progress timing starts with the reference at rest at S(0)
    xr0, acc0 = ref.at_rate(0.0, 0.0, offset) if progress else ref.at(0.0, offset)
    rep = feasibility_bound(x0, xr0, acc0, cfg.model, c.alpha1, c.alpha2, c.u_max, eta1, eta2)
    lines.append(f"start ({where}): x₀ = {np.array2string(x0, precision=3)}")
    lines.append(rep.text())
    return "\n".join(lines)
