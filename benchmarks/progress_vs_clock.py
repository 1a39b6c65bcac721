"""Progress vs clock timing (``reference.timing``) on the same cases: the tables of the progress page.

Every case flies twice, ``timing = "clock"`` (the paper's θ = v_t·t) and ``"progress"`` (θ a state
of the NMPC), everything else equal; a third row flies progress with ``reference.max_speed`` =
2·v_t where the case asks how much faster the path completes.  Every run is the one loop
(:class:`mavguide_sim.flight.VirtualFlight`: the daemon's GuidanceLoop against the simulator's
Simulation exchanging MAVLink bytes over the ``[sim]`` link model on a virtual clock, ``--engage
auto``, the solve's virtual duration ``[virtual]``, fixed by default: every number repeats).
A path in the truth frame (``reference.origin = "absolute"``) flies with the simulated EKF's origin
at the truth's and a vehicle above the ground starts airborne (:func:`flight_config`).

Cases (``--cases``):

- ``engage``: configs/default.toml as the daemon flies it (1 m circle at 0.2 m/s, fastrti, rate
  weights, compensation; PX4 ``--engage auto`` from the ground, the path 1.5 m above the engage
  point): the first 5 s after engage, max |u|, the input total variation, the ticks with an input
  at the limit, the largest lag and the overshoot above the path.
- ``draw``: the randomised evaluation's draw that hesitated at a 0.45 m passage between two safety
  regions (configs/sweeps/random.toml, draw :data:`NARROW_DRAW`, its NMPC variant as the sweep
  flies it).
- ``passages``: the paper's gap (configs/gap.toml: a line 0.4 m from a post, r_s 0.5) and two own
  paths between posts (vertical cylinders, r_s 0.3 m): a slalom at 0.25 m/s through three 0.6 m
  passages and a narrow one at 0.35 m/s whose line grazes a post (0.45 m between the safety
  regions, the line 0.05 m outside one): contouring RMSE, largest lag, clearance, time to complete.
- ``disturbed``: the paper's sinusoid with the gusts (30) and the 30 % gain error
  (configs/sinusoid-wind.toml) and the 3-D circle with the 30 % gain error (configs/circle.toml):
  contouring RMSE, the time to complete the path (the lap time).
- ``blocker``: a line at 0.3 m/s with a sphere (r_s 0.3 m, k = 20) standing on it 2 m ahead from
  engage to 8 s after, then moving off sideways at 0.5 m/s (the NMPC is told where it is each
  tick through :class:`MovingObstacles`, a controller hook of the same loop): clearance, the
  largest lag, max |u| in the 2 s after it left (the rush), time to complete.
- ``random``: ``--draws`` draws from ``--first`` of the randomised evaluation (configs/sweeps/random.toml,
  its NMPC variant: the daemon default), each flown with either timing (``--workers`` processes):
  entries into r_s, the share that completed the path, stalls (τ below 0.1 v_t for more than
  5 s before the end), contouring RMSE, clearance, completion time.

Metrics (the simulator's truth at 100 Hz from the engage on; commands from the daemon's records):
contouring error = the distance to the path (nearest point of a dense sample of S(θ), θ from 0 to
the path's end; progress along it tracked monotonically, so a closed path is not mistaken for its
start); lag = e_l against the reference point of the tick in force
(:func:`mavguide.control.reference.contour_lag`: < 0 behind); time to complete = the first
instant after engage whose path projection is within 0.05 m of the path's end and whose distance
to the path is below 0.2 m.  A clock run's reference runs 15 s past the path's end (to see the
vehicle get there; the metrics stop at completion); a progress run ends as the daemon ends it,
when τ reached the path's end (then 3 s of the daemon's hold).

Usage::

    python benchmarks/progress_vs_clock.py --cases engage,draw,passages,disturbed,blocker --json OUT
    python benchmarks/progress_vs_clock.py --cases random --draws 40 --workers 2 --json OUT

A benchmark, not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.app.sweep_spec import find_sweep, load_sweep, tasks_of
from mavguide.config import Config, ObstacleConfig, from_dict, load, shipped_configs
from mavguide.control.guidance import Guidance, StepResult
from mavguide.control.nmpc import Plan
from mavguide.control.reference import Reference, build_reference, contour_lag
from mavguide.control.runtime import RuntimeParams
from mavguide.link.loop import TickRecord
from mavguide_sim import scenarios
from mavguide_sim.flight import FlightResult, VirtualFlight

LOOP = "the one loop (mavguide_sim.flight.VirtualFlight: daemon loop vs simulator, virtual clock)"
EXTRA_CLOCK_S = 15.0
SETTLE_S = 3.0


# ----------------------------------------------------------------------------- metrics


class Flown:
    """One virtual flight from its engage on: the truth (100 Hz) in the path frame and the
    daemon's guided ticks.  (A plain class: the docs test loads this script without registering
    it as a module, which a dataclass needs.)

    ``t_s`` truth row times since engage (s); ``pos_m`` (n, 3) the true position, path frame (ENU
    m); ``tick_s`` the guided ticks' times since engage (s); ``tau_s`` the reference time τ of each
    tick (s); ``command`` (k, 4) the command sent (FLU); ``fallback`` the ticks that flew h(x).
    """

    def __init__(self, *, t_s: NDArray[np.float64], pos_m: NDArray[np.float64], tick_s: NDArray[np.float64],
                 tau_s: NDArray[np.float64], command: NDArray[np.float64], fallback: NDArray[np.bool_],
                 result: FlightResult) -> None:
        self.t_s, self.pos_m, self.tick_s, self.tau_s = t_s, pos_m, tick_s, tau_s
        self.command, self.fallback, self.result = command, fallback, result

    def tau_at(self, t: ArrayLike) -> NDArray[np.float64]:
        """τ in force at truth times ``t`` (the latest tick at or before; τ(0) before the first)."""
        k = np.clip(np.searchsorted(self.tick_s, np.asarray(t, float), side="right") - 1, 0, None)
        return np.asarray(self.tau_s[k], float)


def flight_config(cfg: Config) -> Config:
    """``cfg`` as an in-process run flies it (:func:`mavguide_sim.scenarios.flight_config`: the
    simulated EKF's origin at the truth's, the path frame the truth frame for ``origin =
    "absolute"``; airborne when ``truth.initial_state`` is above the ground); for ``origin =
    "engage"`` the same origin, the path translated to the engage point by the daemon."""
    absolute = dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, origin="absolute"))
    return dataclasses.replace(cfg, sim=scenarios.flight_config(absolute).sim)


def fly(cfg: Config, controller: Any = None) -> Flown:
    """One virtual flight of ``cfg`` (see the module docstring for how long each timing flies)."""
    c = flight_config(cfg)
    if c.reference.timing == "clock":  # the reference runs on past the path's end
        c = dataclasses.replace(c, reference=dataclasses.replace(
            c.reference, duration_s=c.reference.duration_s + EXTRA_CLOCK_S))
    vf = VirtualFlight(c, controller=controller, label=c.reference.timing, out_dir=None,
                       exit_after_finish_s=SETTLE_S)  # the logs in memory
    if isinstance(controller, MovingObstacles):
        controller.flight = vf
    if c.reference.timing == "clock" and cfg.reference.origin == "absolute":
        _stop_when_complete(vf, cfg)
    res = vf.run()
    e0 = vf.loop.companion.engaged_at_s
    guided: list[TickRecord] = [r for r in res.records if r.action == "guide"]
    if e0 is None or not guided:
        raise RuntimeError(f"the flight never guided ({res.exit_reason})")
    tt = np.array([r.t_s for r in res.truth])
    pos = np.array([r.state[0:3] for r in res.truth])
    # the path frame: the truth translated by where the loop put the path's origin at engage
    k0 = int(np.searchsorted(tt, e0))
    offset = pos[k0] - guided[0].x[0:3] if cfg.reference.origin == "engage" else np.zeros(3)
    keep = tt >= e0
    return Flown(t_s=tt[keep] - e0, pos_m=pos[keep] - offset,
                 tick_s=np.array([r.t_wall_s for r in guided]) - e0,
                 tau_s=np.array([r.t_ref_s for r in guided]),
                 command=np.array([r.u for r in guided]), fallback=np.array([r.fallback for r in guided]),
                 result=res)


def _stop_when_complete(vf: VirtualFlight, cfg: Config, every_s: float = 0.5) -> None:
    """End a clock run :data:`SETTLE_S` after the vehicle completed the path (as :func:`metrics`
    decides it, on the same truth rows in the same order), not :data:`EXTRA_CLOCK_S` past the
    path's end: the metrics stop at completion, so every number is the same, a third cheaper.
    Only for a path in the truth frame (``origin = "absolute"``: no translation at engage)."""
    proj = PathProjector(build_reference(cfg.reference), cfg.reference.duration_s)
    state = {"k": 0, "done_s": None}

    def check(f: VirtualFlight, now: float) -> None:
        e0 = f.loop.companion.engaged_at_s
        if e0 is not None and state["done_s"] is None:
            rows = f.truth
            while state["k"] < len(rows):
                r = rows[state["k"]]
                state["k"] += 1
                if r.t_s < e0:
                    continue
                _, d, rest = proj(r.state)
                if rest < 0.05 and d < 0.2:
                    state["done_s"] = r.t_s
                    break
        if state["done_s"] is not None and now >= state["done_s"] + SETTLE_S:
            f.exit_reason = "complete (benchmark)"
            return
        f.at(now + every_s, check)

    vf.at(every_s, check)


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


def metrics(fl: Flown, cfg: Config, centers: Callable[[float], NDArray[np.float64]] | None = None
            ) -> dict[str, Any]:
    """The case's numbers from a flight (see the module docstring)."""
    ref = build_reference(cfg.reference)
    proj = PathProjector(ref, cfg.reference.duration_s)
    taus = fl.tau_at(fl.t_s)
    dist, left, lags, clr = [], [], [], []
    obstacles = cfg.obstacles
    for k in range(len(fl.t_s)):
        p = fl.pos_m[k]
        _, d, rest = proj(p)
        dist.append(d)
        left.append(rest)
        lags.append(contour_lag(p, ref.at(float(taus[k]))[0])[1])
        if obstacles:
            cen = (centers(float(fl.t_s[k])) if centers is not None
                   else np.array([o.center_m for o in obstacles]))
            clr.append(min(_clearance(p, o, c) for o, c in zip(obstacles, cen, strict=True)))
    dist_a, left_a = np.asarray(dist), np.asarray(left)
    done = np.flatnonzero((left_a < 0.05) & (dist_a < 0.2))
    t_done = float(fl.t_s[done[0]]) if done.size else None
    upto = done[0] + 1 if done.size else len(fl.t_s)
    ku = fl.tick_s <= (t_done if t_done is not None else math.inf)
    u = fl.command[ku]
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
        "fallbacks": int(np.sum(fl.fallback[ku])),
        "longest_wait_s": longest_wait(fl, cfg.reference.duration_s),
    }


def longest_wait(fl: Flown, end_s: float, rate_below: float = 0.1) -> float:
    """The longest stretch (s) before τ reached the path's end ``end_s`` during which the
    reference advanced at less than ``rate_below`` of v_t (a stall; 0 under the clock)."""
    dt = np.diff(fl.tick_s)
    rate = np.diff(fl.tau_s) / np.where(dt > 0, dt, np.inf)
    end = end_s
    slow = (rate < rate_below) & (fl.tau_s[1:] < end - 1e-6)
    best = run = 0.0
    for s, d in zip(slow, dt, strict=True):
        run = run + d if s else 0.0
        best = max(best, run)
    return float(best)


def _clearance(p: NDArray[np.float64], ob: ObstacleConfig, c: NDArray[np.float64]) -> float:
    d = p[0:3] - c
    if ob.shape == "cylinder":
        d = d[0:2]
    return float(np.linalg.norm(d)) - ob.safe_radius_m


def first_seconds(fl: Flown, seconds: float = 5.0, u_max: float = 1.0) -> dict[str, Any]:
    """max |u|, the input total variation and the ticks with an input at the limit over the first
    ``seconds`` from engage."""
    u = fl.command[fl.tick_s <= seconds + 1e-9]
    return {"max_abs_u_5s": float(np.max(np.abs(u))), "u_tv_5s": float(np.sum(np.abs(np.diff(u, axis=0)))),
            "saturated_ticks_5s": int(np.sum(np.max(np.abs(u), axis=1) >= 0.999 * u_max))}


# ----------------------------------------------------------------------------- flying


#: controller overrides for the progress runs (``--set controller.KEY=VALUE``), e.g. a lag weight
OVERRIDES: dict[str, float] = {}


def variant(cfg: Config, timing: str, *, fast: bool = False) -> Config:
    ref = dataclasses.replace(cfg.reference, timing=timing,  # type: ignore[arg-type]
                              max_speed=2.0 * cfg.reference.speed if fast else None)
    ctrl = dataclasses.replace(cfg.controller, **OVERRIDES) if timing == "progress" else cfg.controller
    return dataclasses.replace(cfg, reference=ref, controller=ctrl)


def rows_of(name: str, cfg: Config, *, fast: bool,
            extra: Callable[[Flown, Config], dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    out = []
    for label, c in [("clock", variant(cfg, "clock")), ("progress", variant(cfg, "progress"))] + (
            [("progress, v_max = 2 v_t", variant(cfg, "progress", fast=True))] if fast else []):
        t0 = time.perf_counter()
        fl = fly(c)
        row = {"case": name, "timing": label, **metrics(fl, c), "cpu_s": fl.result.cpu_s,
               "wall_s": time.perf_counter() - t0}
        if extra is not None:
            row.update(extra(fl, c))
        out.append(row)
    return out


# ----------------------------------------------------------------------------- cases


def case_engage() -> list[dict[str, Any]]:
    cfg = load(shipped_configs() / "default.toml")

    def extra(fl: Flown, c: Config) -> dict[str, Any]:
        ref = build_reference(c.reference)
        k = fl.t_s <= 5.0 + 1e-9
        taus = fl.tau_at(fl.t_s)
        z_path = ref.position(0.0)[2]  # a level circle
        lag5 = [contour_lag(fl.pos_m[i], ref.at(float(taus[i]))[0])[1] for i in np.flatnonzero(k)]
        return {**first_seconds(fl, u_max=c.controller.u_max), "max_lag_5s_m": float(np.max(np.abs(lag5))),
                "overshoot_above_m": float(np.max(fl.pos_m[:, 2] - z_path))}

    return rows_of("engage (default.toml, PX4 auto engage on the ground)", cfg, fast=False, extra=extra)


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


#: the randomised evaluation's draw that hesitated at a 0.45 m passage between two safety regions
NARROW_DRAW = 40


#: draws are expanded in blocks of this many (once per block and process: a draw's expansion
#: costs the expansion of every draw before it, O(draw) per run otherwise)
DRAW_BLOCK = 50


@functools.cache
def _sweep_tasks(draws: int) -> dict[tuple[int, str], Any]:
    spec = load_sweep(find_sweep("random"), draws=draws)
    return {(t.draw, t.variant): t for t in tasks_of(spec)}


def sweep_draw(draw: int, variant: str = "NMPC") -> Config:
    """The config of one draw of the randomised evaluation (configs/sweeps/random.toml; draw i
    is the same draw whatever the count expanded)."""
    task = _sweep_tasks(DRAW_BLOCK * (draw // DRAW_BLOCK + 1))[(draw, variant)]
    return from_dict(dict(task.data), source=task.source)


def case_draw() -> list[dict[str, Any]]:
    return rows_of(f"random draw d{NARROW_DRAW:04d} (0.45 m passage)", sweep_draw(NARROW_DRAW), fast=True)


def case_disturbed() -> list[dict[str, Any]]:
    out = []
    for name, file in (("sinusoid, gusts (30) + 30 % gain", "sinusoid-wind.toml"),
                       ("3-D circle, 30 % gain", "circle.toml")):
        cfg = load(shipped_configs() / file)
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, solver="fastrti"))
        out += rows_of(name, cfg, fast=True)
    return out


class MovingObstacles:
    """The worker's controller with the obstacles where ``centers`` (s since engage -> (m, 3) ENU)
    puts them at the flight's current tick (:attr:`flight`, set before it runs): the guidance law
    of the daemon, told each tick where a moving obstacle is (``Guidance.step``'s
    ``obstacle_centers_m``), in the same loop; the fallback h(x) has no obstacles to move."""

    def __init__(self, guidance: Guidance, centers: Callable[[float], NDArray[np.float64]]) -> None:
        self.guidance = guidance
        self.centers = centers
        self.reference = guidance.reference
        self.nmpc = guidance.nmpc  # prebuilt by the flight
        self.flight: VirtualFlight | None = None

    def _since_engage(self) -> float:
        assert self.flight is not None
        e0 = self.flight.loop.companion.engaged_at_s
        return self.flight.now_s - (e0 if e0 is not None else self.flight.now_s)

    def step(self, x: ArrayLike, t_s: float, previous: Plan | None = None, **kw: Any) -> StepResult:
        centers = self.centers(self._since_engage())
        return self.guidance.step(x, t_s, previous, obstacle_centers_m=centers, **kw)

    def fallback(self, x: ArrayLike, t_s: float, *, status: str = "lbsc", reason: str = "", horizon: int = 0,
                 params: RuntimeParams | None = None) -> StepResult:
        return self.guidance.fallback(x, t_s, status=status, reason=reason, horizon=horizon, params=params)


def case_blocker() -> list[dict[str, Any]]:
    base = from_dict({
        "controller": {"solver": "fastrti"},
        "horizon": {"adaptive": False},
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.3,
                      "duration_s": 20.0},
        "obstacles": [{"shape": "sphere", "center_m": [2.0, 0.0, 1.0], "safe_radius_m": 0.3, "weight": 2000.0,
                       "sharpness": 20.0}],
        "truth": {"gain_factor": 1.3, "initial_state": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    }, source="benchmarks/progress_vs_clock.py")
    leave_s, speed = 8.0, 0.5

    def centers(t: float) -> NDArray[np.float64]:
        y = 0.0 if t < leave_s else speed * (t - leave_s)
        return np.array([[2.0, min(y, 3.0), 1.0]])

    out = []
    for label, c in (("clock", variant(base, "clock")), ("progress", variant(base, "progress"))):
        t0 = time.perf_counter()
        fl = fly(c, MovingObstacles(Guidance(flight_config(c)), centers))
        m = metrics(fl, c, centers)
        after = (fl.tick_s >= leave_s) & (fl.tick_s <= leave_s + 2.0)
        k_last = int(np.searchsorted(fl.t_s, leave_s)) - 1
        out.append({"case": "blocker on the line until 8 s", "timing": label, **m,
                    "max_abs_u_after_release": float(np.max(np.abs(fl.command[after]))),
                    "distance_while_blocked_m": float(np.linalg.norm(fl.pos_m[k_last] - centers(0.0)[0])),
                    "cpu_s": fl.result.cpu_s, "wall_s": time.perf_counter() - t0})
    return out


#: options of the ``random`` case (``--draws``, ``--workers``)
RANDOM: dict[str, Any] = {"draws": 200, "workers": 1, "first": 0, "timings": ("clock", "progress")}


def _random_run(args: tuple[int, str, dict[str, float]]) -> dict[str, Any]:
    draw, timing, overrides = args
    OVERRIDES.update(overrides)
    c = variant(sweep_draw(draw), timing)
    t0 = time.perf_counter()
    try:
        fl = fly(c)
    except Exception as exc:  # a run that raises is a result, reported per row
        return {"draw": draw, "timing": timing, "error": f"{type(exc).__name__}: {exc}"}
    return {"draw": draw, "timing": timing, **metrics(fl, c), "exit_reason": fl.result.exit_reason,
            "obstacles": len(c.obstacles), "cpu_s": fl.result.cpu_s, "wall_s": time.perf_counter() - t0}


def case_random() -> list[dict[str, Any]]:
    """The randomised evaluation's first ``--draws`` draws (configs/sweeps/random.toml, its NMPC
    variant: the daemon default), each flown with either timing through :func:`fly`."""
    import multiprocessing

    draws = range(RANDOM["first"], RANDOM["first"] + RANDOM["draws"])
    jobs = [(d, t, dict(OVERRIDES)) for d in draws for t in RANDOM["timings"]]
    log = RANDOM.get("log")
    runs = []

    def keep(run: dict[str, Any]) -> None:
        runs.append(run)
        if log is not None:  # one JSON line per run as it ends (a long sweep's partial result)
            with open(log, "a") as f:
                f.write(json.dumps(run) + "\n")

    if RANDOM["workers"] > 1:
        with multiprocessing.get_context("spawn").Pool(RANDOM["workers"]) as pool:
            for run in pool.imap_unordered(_random_run, jobs, chunksize=1):
                keep(run)
    else:
        for j in jobs:
            keep(_random_run(j))
    out = []
    for v in RANDOM["timings"]:
        rs = [r for r in runs if r["timing"] == v]
        ok = [r for r in rs if "error" not in r]
        rmse = np.array([r["rmse_contouring_m"] for r in ok])
        tdone = np.array([r["complete_s"] for r in ok if r["complete_s"] is not None])
        clr = [r["min_clearance_m"] for r in ok if r["min_clearance_m"] is not None]
        pct = 100.0 / max(len(rs), 1)
        out.append({
            "case": f"randomised evaluation, draws {draws[0]}-{draws[-1]}", "timing": v, "runs": len(rs),
            "errors": len(rs) - len(ok), "entries_into_r_s": sum(bool(r["entered_r_s"]) for r in ok),
            "completed": f"{pct * tdone.size:.1f} %",
            "stalls_over_5s": sum(r["longest_wait_s"] > 5.0 for r in ok),
            "rmse_contouring_median_m": float(np.median(rmse)) if rmse.size else None,
            "rmse_contouring_p95_m": float(np.percentile(rmse, 95)) if rmse.size else None,
            "rmse_contouring_worst_m": float(np.max(rmse)) if rmse.size else None,
            "min_clearance_worst_m": float(min(clr)) if clr else None,
            "complete_median_s": float(np.median(tdone)) if tdone.size else None,
            "complete_worst_s": float(np.max(tdone)) if tdone.size else None,
            "not_completed": [r["draw"] for r in ok if r["complete_s"] is None],
            "stalled": [r["draw"] for r in ok if r["longest_wait_s"] > 5.0],
            "per_draw": rs,
        })
    return out


CASES: dict[str, Callable[[], list[dict[str, Any]]]] = {
    "engage": case_engage, "draw": case_draw, "passages": case_passages, "disturbed": case_disturbed,
    "blocker": case_blocker, "random": case_random,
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
    "draw": ["rmse_contouring_m", "max_lag_m", "max_behind_m", "min_clearance_m", "complete_s",
             "longest_wait_s", "u_tv", "fallbacks"],
    "passages": ["rmse_contouring_m", "max_lag_m", "max_behind_m", "min_clearance_m", "complete_s",
                 "longest_wait_s", "u_tv", "fallbacks"],
    "disturbed": ["rmse_contouring_m", "max_contouring_m", "max_lag_m", "complete_s", "u_tv"],
    "blocker": ["min_clearance_m", "distance_while_blocked_m", "max_lag_m", "max_behind_m",
                "max_abs_u_after_release", "complete_s", "u_tv"],
    "random": ["runs", "errors", "entries_into_r_s", "completed", "stalls_over_5s",
               "rmse_contouring_median_m", "rmse_contouring_p95_m", "rmse_contouring_worst_m",
               "min_clearance_worst_m", "complete_median_s", "complete_worst_s"],
}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated from {','.join(CASES)}")
    ap.add_argument("--json", type=Path, default=None, help="write every row to this file")
    ap.add_argument("--set", action="append", default=[], metavar="controller.KEY=VALUE",
                    help="override a controller key of the progress runs (repeatable)")
    ap.add_argument("--draws", type=int, default=RANDOM["draws"], help="random: how many draws")
    ap.add_argument("--first", type=int, default=0, help="random: the first draw")
    ap.add_argument("--workers", type=int, default=RANDOM["workers"], help="random: local worker processes")
    ap.add_argument("--log", type=Path, default=None, help="random: append each run as a JSON line here")
    ap.add_argument("--timings", default="clock,progress", help="random: which timings fly (comma-separated)")
    a = ap.parse_args(argv)
    RANDOM.update(draws=a.draws, workers=a.workers, first=a.first,
                  timings=tuple(t for t in a.timings.split(",") if t), log=a.log)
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
