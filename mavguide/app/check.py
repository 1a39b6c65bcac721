"""``mavguide check``: validate a config, print the problem size and the Theorem 4.3 bound (23).

Reads files (so it is not part of the pure core) but computes nothing the core does not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mavguide import config as cfgmod
from mavguide.control.backstepping import feasibility_bound
from mavguide.control.model import NU, NX
from mavguide.control.nmpc import Layout
from mavguide.control.reference import derivative_bounds, validate_config

__all__ = ["check_report"]


def check_report(path: str | Path) -> str:
    """Human-readable report; raises ``ConfigError`` when the file is invalid."""
    cfg = cfgmod.load(path)
    c, h = cfg.controller, cfg.horizon
    ref = validate_config(cfg)
    lines = [f"{path}: valid"]
    n = c.horizon
    n_var = Layout(n, 1 if c.stability == "paper" else 0).nw
    n_con = NX * n + (0 if c.stability == "off" else 1)
    what = {"discrete": "the discrete contraction certificate V(x̂₁) ≤ bound",
            "paper": "the paper's contraction constraint (7e), with 1 slack on the first stage",
            "off": "no contraction constraint"}[c.stability]
    lines.append(
        f"NMPC: solver {c.solver}, {c.integrator} discretisation, δ = {c.dt_s:g} s, N = {n} "
        f"(adaptive {h.n_min}..{h.n_max} by {h.delta_n}, ω = {h.omega:g}) -> {n_var} variables "
        f"({NX} states + {NU} inputs per stage), {n_con} constraints ({what}), "
        f"{len(cfg.obstacles)} obstacle(s)"
    )
    lines.append(
        f"reference: {cfg.reference.path}, v_t = {cfg.reference.speed:g}, "
        f"duration {cfg.reference.duration_s:g} s, origin {cfg.reference.origin}"
    )
    eta1, eta2 = derivative_bounds(ref, cfg.reference.duration_s)
    x0 = np.asarray(cfg.truth.initial_state, dtype=float)
    offset = np.zeros(3)
    where = "truth.initial_state"
    if cfg.reference.origin == "engage":
        # the path is translated to start where the vehicle engages: x₀ sits on S(0) itself
        offset = x0[0:3] - ref.position(0.0)
        where = "truth.initial_state, path translated there (origin = engage)"
    xr0, acc0 = ref.at(0.0, offset)
    rep = feasibility_bound(x0, xr0, acc0, cfg.model, c.alpha1, c.alpha2, c.u_max, eta1, eta2)
    lines.append(f"start ({where}): x₀ = {np.array2string(x0, precision=3)}")
    lines.append(rep.text())
    return "\n".join(lines)
