"""Checks of the ``fastrti`` solver path that are evaluations, not tests (issue 12).

    python benchmarks/fastrti_checks.py scenarios [NAME ...]   # every shipped scenario, rti vs fastrti
    python benchmarks/fastrti_checks.py same-tick [NAME ...]   # rti's closed loop, fastrti on each tick
    python benchmarks/fastrti_checks.py stress [--starts 400]  # random far-off starts: QP statuses

``scenarios`` runs every ``[[scenario.runs]]`` of the shipped scenarios with ``controller.solver``
= rti and = fastrti and prints every summary number that differs by more than 1e-6 relative (the
solve times always do).  ``same-tick`` flies rti's closed loop and solves every one of its ticks
(same state, time, previous plan, N) with fastrti too: the largest |Δu| shows whether a
closed-loop difference is solver disagreement or the loop amplifying round-off.  ``stress`` solves
three warm-started ticks from random starts up to 5 m / 5 m/s off the circle at N in {1, 2, 7, 20,
50}, in every stability mode, with and without an obstacle, and counts the plan statuses
(``rti`` = the tick whose active set did not settle, solved by rti).  Nothing here is timed.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

import mavguide.configs
from mavguide import config as cfgmod
from mavguide.config import ObstacleConfig, StabilityMode, from_dict
from mavguide.control.guidance import Guidance
from mavguide.control.nmpc import Nmpc
from mavguide.control.reference import build_reference
from mavguide_sim.flight import VirtualFlight
from mavguide_sim.scenarios import flight_config, run_loaded, run_variant

CONFIGS = Path(mavguide.configs.__file__).resolve().parent
SCENARIOS = ("circle", "sinusoid-wind", "obstacle", "gap")


def _with_solver(cfg: cfgmod.Config, solver: str) -> cfgmod.Config:
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, solver=solver))  # type: ignore[arg-type]


def scenarios(names: list[str]) -> None:
    for name in names:
        cfg = cfgmod.load(CONFIGS / f"{name}.toml")
        res = {}
        for solver in ("rti", "fastrti"):
            with tempfile.TemporaryDirectory() as d:
                runs = run_loaded(_with_solver(cfg, solver), d, plots=False)["runs"]
                res[solver] = {r["label"]: r for r in runs}
        print(f"{name}:")
        for label, a in res["rti"].items():
            b = res["fastrti"][label]
            for k, v in a.items():
                w = b.get(k)
                if k.startswith("solve_ms") or isinstance(v, bool) or not isinstance(v, int | float):
                    continue
                if isinstance(w, int | float) and abs(v - w) > 1e-9 and abs(v - w) > 1e-6 * abs(v):
                    rel = abs(v - w) / max(abs(v), 1e-12)
                    print(f"  {label} / {k}: rti {v:.6g}, fastrti {w:.6g} (rel {rel:.1e})")


class Shadow:
    """The worker's controller: rti (``g``) flies, fastrti (``gf``) solves the same job beside it."""

    def __init__(self, g: Guidance, gf: Guidance) -> None:
        self.g, self.gf, self.reference = g, gf, g.reference
        self.worst, self.disagree = 0.0, 0

    def step(self, x: Any, t: float, previous: Any = None, **kw: Any) -> Any:
        res = self.g.step(x, t, previous, **kw)
        r = self.gf.step(x, t, previous, **kw)
        self.disagree += int(r.diag.fallback != res.diag.fallback)
        self.worst = max(self.worst, float(np.max(np.abs(r.command - res.command))))
        return res

    def fallback(self, x: Any, t: float, **kw: Any) -> Any:
        return self.g.fallback(x, t, **kw)


def same_tick(names: list[str]) -> None:
    for name in names:
        cfg = cfgmod.load(CONFIGS / f"{name}.toml")
        for run in cfg.scenario.runs:
            if run.controller != "nmpc":
                continue
            c, g = run_variant(_with_solver(cfg, "rti"), run)
            gf = Guidance(_with_solver(c, "fastrti"), stability=run.stability,
                          obstacle_penalty=run.obstacle_penalty)
            shadow = Shadow(g, gf)
            VirtualFlight(flight_config(c), controller=shadow, keep_truth=False).run()
            worst, disagree = [shadow.worst], [shadow.disagree]
            print(f"{name} / {run.label}: max |Δu| on the same tick {worst[0]:.2e}, "
                  f"fallback disagreements {disagree[0]}")


def stress(starts: int, seed: int) -> None:
    cfg = from_dict({"reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5],
                                   "z_cos_m": -2.0}})
    ref = build_reference(cfg.reference)
    ob = ObstacleConfig(shape="sphere", center_m=(0.45, 0.25, 1.2), safe_radius_m=0.25, weight=2000.0,
                        sharpness=60.0)
    rng = np.random.default_rng(seed)
    modes: tuple[StabilityMode, ...] = ("discrete", "paper", "off")
    for mode in modes:
        for obs in ((), (ob,)):
            ctrl = dataclasses.replace(cfg.controller, solver="fastrti")
            nm = Nmpc(cfg.model, ctrl, ref, obs, stability=mode)
            st: collections.Counter[str] = collections.Counter()
            its = []
            for k in range(starts):
                t = float(rng.uniform(0, 40))
                xr, _ = ref.at(t)
                x = xr + rng.normal(0, [0.05, 0.5, 2.0, 5.0][k % 4], 8)
                n = int(rng.choice([1, 2, 7, 20, 50]))
                prev = None
                for j in range(3):
                    p = nm.solve(x, t + 0.1 * j, horizon=n, previous=prev)
                    st[p.status] += 1
                    its.append(p.iterations)
                    if p.success:
                        prev, x = p, p.x[1]
            print(f"{mode:<8} obstacles {len(obs)}: {dict(st)}; active-set iterations max {max(its)}, "
                  f"mean {np.mean(its):.2f}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("scenarios", "same-tick"):
        sp = sub.add_parser(name)
        sp.add_argument("names", nargs="*", default=list(SCENARIOS))
    sp = sub.add_parser("stress")
    sp.add_argument("--starts", type=int, default=400)
    sp.add_argument("--seed", type=int, default=11)
    a = ap.parse_args(argv)
    if a.cmd == "scenarios":
        scenarios(a.names)
    elif a.cmd == "same-tick":
        same_tick(a.names)
    else:
        stress(a.starts, a.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
