"""Progress vs clock timing (``reference.timing``) on the same cases: the tables of the progress page.

Every case flies twice, ``timing = "clock"`` (the paper's θ = v_t·t) and ``"progress"`` (θ a state
of the NMPC), everything else equal; a third row flies progress with ``reference.max_speed`` =
2·v_t where the case asks how much faster the path completes.  The loop is the in-process runner
(:func:`mavguide_sim.runner.run_config`: the guidance law against the truth vehicle at δ, over the
simulated link where the config enables it) — printed in the header of every table; the moving
blocker has its own small loop (the runner's, with the obstacle's centre passed each tick).

Cases (``--cases``):

- ``engage``: configs/default.toml (the daemon default: 1 m circle at 0.2 m/s, fastrti, rate
  weights, compensation), the vehicle at rest 1.5 m below S(0): the first 5 s, max |u| and the
  input total variation, the largest lag and the overshoot above the path.
- ``passages``: the paper's gap (configs/gap.toml: a line 0.4 m from a post, r_s 0.5) and two own
  paths between posts (vertical cylinders, r_s 0.3 m): a slalom at 0.25 m/s through three 0.6 m
  passages and a narrow one at 0.35 m/s whose line grazes a post (0.45 m between the safety
  regions, the line 0.05 m outside one): contouring RMSE, largest lag, clearance, time to complete.
- ``disturbed``: the paper's sinusoid with the gusts (30) and the 30 % gain error
  (configs/sinusoid-wind.toml) and the 3-D circle with the 30 % gain error (configs/circle.toml):
  contouring RMSE, the time to complete the path (the lap time).
- ``blocker``: a line at 0.3 m/s with a sphere (r_s 0.3 m, k = 20) standing on it 2 m ahead from
  t = 0 to 8 s, then moving off sideways at 0.5 m/s: clearance, the largest lag, max |u| in the
  2 s after it left (the rush), time to complete.

Metrics (the truth at each tick): contouring error = the distance to the path (nearest point of a
dense sample of S(θ), θ from 0 to the path's end; progress along it tracked monotonically, so a
closed path is not mistaken for its start); lag = e_l against the reference point of the tick
(:func:`mavguide.control.reference.contour_lag`: < 0 behind); time to complete = the first tick
whose path projection is within 0.05 m of the path's end and whose distance to the path is below
0.2 m (a clock run flies 15 s past its end to get there; None: never).

Usage::

    python benchmarks/progress_vs_clock.py [--cases engage,passages,disturbed,blocker] [--json OUT]

A benchmark, not a test: nothing here asserts.  About 2 minutes on a quiet 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mavguide.config import Config, ObstacleConfig, RunConfig, from_dict, load, shipped_configs
from mavguide.control.guidance import Guidance
from mavguide.control.reference import Reference, build_reference, contour_lag
from mavguide_sim import runner
from mavguide_sim.runner import RunTrace, Tick

LOOP = "in-process runner (mavguide_sim.runner: guidance law vs truth vehicle at δ)"
EXTRA_CLOCK_S = 15.0


# ----------------------------------------------------------------------------- metrics


class PathProjector:
    """θ of the vehicle's nearest point on the path, tracked forward from the previous one."""

    def __init__(self, ref: Reference, end_s: float, step_s: float = 0.01) -> None:
        self.taus = np.arange(0.0, end_s + step_s / 2, step_s)
        self.points = np.array([ref.position(float(t)) for t in self.taus])
        self.end_s = end_s
        self._k = 0
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(seg)])

    def __call__(self, p: NDArray[np.float64], window_m: float = 0.6) -> tuple[float, float, float]:
        """(τ, distance to the path (m), arc length left to the end (m)) of position ``p``."""
        k0 = self._k
        k1 = int(np.searchsorted(self.arc, self.arc[k0] + window_m)) + 1
        d = np.linalg.norm(self.points[k0:k1] - p[0:3], axis=1)
        k = k0 + int(np.argmin(d))
        self._k = k
        return float(self.taus[k]), float(d[k - k0]), float(self.arc[-1] - self.arc[k])


def metrics(tr: RunTrace, cfg: Config, centers: Callable[[float], NDArray[np.float64]] | None = None
            ) -> dict[str, Any]:
    """The case's numbers from a trace (see the module docstring)."""
    ref = build_reference(cfg.reference)
    proj = PathProjector(ref, cfg.reference.duration_s)
    dist, left, lags, clr = [], [], [], []
    obstacles = cfg.obstacles
    for k in range(len(tr.t_s)):
        p = tr.state[k, 0:3]
        _, d, rest = proj(p)
        dist.append(d)
        left.append(rest)
        xr_clock = ref.at(float(tr.progress_s[k]))[0]
        lags.append(contour_lag(p, xr_clock)[1])
        if obstacles:
            cen = (centers(float(tr.t_s[k])) if centers is not None
                   else np.array([o.center_m for o in obstacles]))
            clr.append(min(_clearance(p, o, c) for o, c in zip(obstacles, cen, strict=True)))
    dist_a, left_a = np.asarray(dist), np.asarray(left)
    done = np.flatnonzero((left_a < 0.05) & (dist_a < 0.2))
    t_done = float(tr.t_s[done[0]]) if done.size else None
    upto = done[0] + 1 if done.size else len(tr.t_s)
    u = tr.command[:upto]
    return {
        "rmse_contouring_m": float(np.sqrt(np.mean(dist_a[:upto] ** 2))),
        "max_contouring_m": float(np.max(dist_a[:upto])),
        "max_lag_m": float(np.max(np.abs(lags[:upto]))),
        "max_behind_m": float(max(0.0, -min(lags[:upto]))),
        "min_clearance_m": float(min(clr[:upto])) if clr else None,
        "entered_r_s": bool(clr and min(clr[:upto]) < 0.0),
        "complete_s": t_done,
        "max_abs_u": float(np.max(np.abs(u))),
        "u_tv": float(np.sum(np.abs(np.diff(u, axis=0)))),
        "fallbacks": int(np.sum(tr.fallback[:upto])),
    }


def _clearance(p: NDArray[np.float64], ob: ObstacleConfig, c: NDArray[np.float64]) -> float:
    d = p[0:3] - c
    if ob.shape == "cylinder":
        d = d[0:2]
    return float(np.linalg.norm(d)) - ob.safe_radius_m


def first_seconds(tr: RunTrace, seconds: float = 5.0) -> dict[str, Any]:
    """max |u| and the input total variation over the first ``seconds`` (from engage)."""
    k = tr.t_s <= seconds + 1e-9
    u = tr.command[k]
    return {"max_abs_u_5s": float(np.max(np.abs(u))), "u_tv_5s": float(np.sum(np.abs(np.diff(u, axis=0)))),
            "saturated_ticks_5s": int(np.sum(np.max(np.abs(u), axis=1) >= 0.999 * 1.0))}


# ----------------------------------------------------------------------------- flying


#: controller overrides for the progress runs (``--set controller.KEY=VALUE``), e.g. a lag weight
OVERRIDES: dict[str, float] = {}


def variant(cfg: Config, timing: str, *, fast: bool = False) -> Config:
    ref = dataclasses.replace(cfg.reference, timing=timing,  # type: ignore[arg-type]
                              max_speed=2.0 * cfg.reference.speed if fast else None)
    ctrl = dataclasses.replace(cfg.controller, **OVERRIDES) if timing == "progress" else cfg.controller
    return dataclasses.replace(cfg, reference=ref, controller=ctrl)


def fly(cfg: Config) -> RunTrace:
    """One run of ``cfg``: a clock run 15 s past the path's end (to see the vehicle get there), a
    progress run until τ reaches the end (or its time limit)."""
    run = RunConfig(label=cfg.reference.timing)
    if cfg.reference.timing == "clock":
        return runner.run_config(cfg, run, cfg.reference.duration_s + EXTRA_CLOCK_S)
    return runner.run_config(cfg, run)


def rows_of(name: str, cfg: Config, *, fast: bool, extra: Callable[[RunTrace], dict[str, Any]] | None = None
            ) -> list[dict[str, Any]]:
    out = []
    for label, c in [("clock", variant(cfg, "clock")), ("progress", variant(cfg, "progress"))] + (
            [("progress, v_max = 2 v_t", variant(cfg, "progress", fast=True))] if fast else []):
        t0 = time.perf_counter()
        tr = fly(c)
        row = {"case": name, "timing": label, **metrics(tr, c), "wall_s": time.perf_counter() - t0}
        if extra is not None:
            row.update(extra(tr))
        out.append(row)
    return out


# ----------------------------------------------------------------------------- cases


def case_engage() -> list[dict[str, Any]]:
    cfg = load(shipped_configs() / "default.toml")

    def extra(tr: RunTrace) -> dict[str, Any]:
        k = tr.t_s <= 5.0 + 1e-9
        over = float(np.max(tr.state[:, 2] - tr.ref[:, 2]))  # above the path (z up)
        return {**first_seconds(tr), "max_lag_5s_m": float(np.max(np.abs(
            [contour_lag(tr.state[i, 0:3], build_reference(cfg.reference).at(float(tr.progress_s[i]))[0])[1]
             for i in np.flatnonzero(k)]))), "overshoot_above_m": over}

    return rows_of("engage (default.toml, 1.5 m below S(0))", cfg, fast=False, extra=extra)


def _posts_cfg(speed: float, posts: Sequence[tuple[float, float]], duration_s: float,
               y0: float = 0.0) -> Config:
    return from_dict({
        "controller": {"solver": "fastrti"},
        "horizon": {"adaptive": False},
        "reference": {"path": "line", "start_m": [0.0, y0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": speed,
                      "duration_s": duration_s},
        "obstacles": [{"shape": "cylinder", "center_m": [x, y, 0.0], "safe_radius_m": 0.3, "weight": 2000.0,
                       "sharpness": 20.0} for x, y in posts],
        "truth": {"gain_factor": 1.3, "initial_state": [0.0, y0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    }, source="benchmarks/progress_vs_clock.py")


def case_passages() -> list[dict[str, Any]]:
    gap = load(shipped_configs() / "gap.toml")
    gap = dataclasses.replace(gap, controller=dataclasses.replace(gap.controller, solver="fastrti"))
    slalom = _posts_cfg(0.25, [(2.0, 0.6), (2.0, -0.6), (4.0, 0.6), (4.0, -0.6), (6.0, 0.6), (6.0, -0.6)],
                        32.0)
    # 0.45 m between the safety regions; the line 0.05 m outside the +y one
    narrow = _posts_cfg(0.35, [(3.0, 0.35), (3.0, -1.1)], 20.0)
    return (rows_of("gap (paper 5.4, line inside r_s)", gap, fast=True)
            + rows_of("slalom, three 0.6 m passages", slalom, fast=True)
            + rows_of("narrow 0.45 m passage, line grazing a post", narrow, fast=True))


def case_disturbed() -> list[dict[str, Any]]:
    out = []
    for name, file in (("sinusoid, gusts (30) + 30 % gain", "sinusoid-wind.toml"),
                       ("3-D circle, 30 % gain", "circle.toml")):
        cfg = load(shipped_configs() / file)
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, solver="fastrti"))
        out += rows_of(name, cfg, fast=True)
    return out


class BlockerLoop(runner.GuidanceLoop):
    """The runner's loop with the obstacles' centres passed each tick (a moving obstacle)."""

    def __init__(self, guidance: Guidance, centers: Callable[[float], NDArray[np.float64]]) -> None:
        super().__init__(guidance)
        self.centers = centers

    def step(self, x: NDArray[np.float64], t_s: float) -> Tick:
        g, pc = self.guidance, self.progress
        tau = pc.tau(t_s)
        kw: dict[str, Any] = {"obstacle_centers_m": self.centers(t_s)}
        if pc.progress:
            res = g.step(x, tau, self._plan, rate_prev=pc.rate, **kw)
        else:
            res = g.step(x, t_s, self._plan, **kw)
        self._plan = res.plan
        pc.set_rate(t_s, res.rate)
        d = res.diag
        return Tick(command=res.command, horizon=g.cfg.controller.horizon, fallback=d.fallback, slack=d.slack,
                    lyapunov=d.lyapunov, status=d.status, progress_s=tau if pc.progress else math.nan,
                    rate=res.rate)


def case_blocker() -> list[dict[str, Any]]:
    base = from_dict({
        "controller": {"solver": "fastrti"},
        "horizon": {"adaptive": False},
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.3,
                      "duration_s": 20.0},
        "obstacles": [{"shape": "sphere", "center_m": [2.0, 0.0, 1.0], "safe_radius_m": 0.3, "weight": 2000.0,
                       "sharpness": 20.0}],
        "truth": {"gain_factor": 1.3},
    }, source="benchmarks/progress_vs_clock.py")
    leave_s, speed = 8.0, 0.5

    def centers(t: float) -> NDArray[np.float64]:
        y = 0.0 if t < leave_s else speed * (t - leave_s)
        return np.array([[2.0, min(y, 3.0), 1.0]])

    out = []
    for label, c in (("clock", variant(base, "clock")), ("progress", variant(base, "progress"))):
        g = Guidance(c)
        dt = c.controller.dt_s
        total = (c.reference.duration_s + EXTRA_CLOCK_S if label == "clock"
                 else c.reference.progress_time_limit_s)
        end = None if label == "clock" else c.reference.duration_s
        t0 = time.perf_counter()
        tr = runner.fly(BlockerLoop(g, centers), runner.make_plant(c), dt_s=dt, samples=round(total / dt) + 1,
                        reference=g.reference, label=label, end_progress_s=end)
        m = metrics(tr, c, centers)
        after = (tr.t_s >= leave_s) & (tr.t_s <= leave_s + 2.0)
        stuck = tr.t_s < leave_s
        gap = [float(np.linalg.norm(tr.state[k, 0:3] - centers(float(tr.t_s[k]))[0]))
               for k in np.flatnonzero(stuck)]
        out.append({"case": "blocker on the line until 8 s", "timing": label, **m,
                    "max_abs_u_after_release": float(np.max(np.abs(tr.command[after]))),
                    "distance_while_blocked_m": float(gap[-1]) if gap else None,
                    "wall_s": time.perf_counter() - t0})
    return out


CASES: dict[str, Callable[[], list[dict[str, Any]]]] = {
    "engage": case_engage, "passages": case_passages, "disturbed": case_disturbed, "blocker": case_blocker,
}


# ----------------------------------------------------------------------------- report


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def table(rows: Sequence[dict[str, Any]], cols: Sequence[str]) -> str:
    head = ["case", "timing", *cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k in head) + " |")
    return "\n".join(lines)


COLUMNS = {
    "engage": ["max_abs_u_5s", "u_tv_5s", "saturated_ticks_5s", "max_lag_5s_m", "overshoot_above_m",
               "rmse_contouring_m", "complete_s"],
    "passages": ["rmse_contouring_m", "max_lag_m", "max_behind_m", "min_clearance_m", "complete_s", "u_tv",
                 "fallbacks"],
    "disturbed": ["rmse_contouring_m", "max_contouring_m", "max_lag_m", "complete_s", "u_tv"],
    "blocker": ["min_clearance_m", "distance_while_blocked_m", "max_lag_m", "max_behind_m",
                "max_abs_u_after_release", "complete_s", "u_tv"],
}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated from {','.join(CASES)}")
    ap.add_argument("--json", type=Path, default=None, help="write every row to this file")
    ap.add_argument("--set", action="append", default=[], metavar="controller.KEY=VALUE",
                    help="override a controller key of the progress runs (repeatable)")
    a = ap.parse_args(argv)
    for item in a.set:
        key, _, value = item.partition("=")
        OVERRIDES[key.removeprefix("controller.")] = float(value)
    names = [c for c in a.cases.split(",") if c]
    for c in names:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; known: {', '.join(CASES)}")
    t_all = time.perf_counter()
    result: dict[str, Any] = {"loop": LOOP, "overrides": dict(OVERRIDES), "cases": {}}
    if OVERRIDES:
        print(f"progress runs with {OVERRIDES}")
    for c in names:
        rows = CASES[c]()
        result["cases"][c] = rows
        print(f"\n### {c} ({LOOP})\n")
        print(table(rows, COLUMNS[c]))
    result["wall_s"] = time.perf_counter() - t_all
    print(f"\nwall time {result['wall_s']:.0f} s")
    if a.json is not None:
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
