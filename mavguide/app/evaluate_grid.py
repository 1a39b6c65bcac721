"""``mavguide evaluate grid``: the quality grid's goal, cell by cell, over the rows of a sweep.

The shipped sweep ``configs/sweeps/grid.toml`` flies every cell (path x speed x telemetry noise x
link latency, with a 30 % gain error and a gust) three times through the same loop and front end:
the evaluated variant (``NMPC``, the daemon default), the reference ``LBSC`` (sat h(x) alone from
the same filtered, delay-compensated state) and ``paper`` (the paper's settings).  Per cell the goal
(:func:`judge`) is

- **RMSE**: the true position RMSE (second half: ``rmse_true_pos_m``, the simulator's truth
  against the reference each tick logged, both at the instant its measured state describes)
  ≤ 0.3 x LBSC's, or ≤ 1.2 x the estimator-error floor where LBSC itself is near that floor.
  The floor is the evaluated run's ``rmse_estimate_pos_m``: the RMS distance between the daemon's
  own position estimate at each tick (its filter's, at the filter's time; the measured position
  without the filter) and the truth at that instant, over the same second half — a controller
  that tracks its estimate perfectly is still that far off.  (Not the measured position's error,
  ``rmse_telemetry_pos_m``: the filter averages the white telemetry noise down, so that is larger
  than the floor and made the allowance looser than the goal.)  LBSC is *near* the floor when its
  RMSE is within :attr:`Goals.near_floor` floors, where the two clauses meet (1.2 / 0.3 = 4): at
  fewer floors 0.3 x LBSC would ask for less than the floor's 1.2 x, at more the floor clause would
  allow more than 0.3 x LBSC — the allowance is continuous in LBSC's RMSE, and below 1 / 0.3 floors
  0.3 x LBSC alone would be an error no estimate allows;
- **TV**: the input total variation ≤ 1.5 x LBSC's;
- **fallbacks**: 0 ticks that flew h(x) instead of the plan (late or failed solves);
- **clean cells** (the smallest noise, no link latency): RMSE ≤ 1.1 x the paper's settings'.

Outputs (next to the sweep's own in ``--out``): ``grid.csv`` and ``grid.md`` (one row per cell,
every ratio, which goals fail), ``grid.png`` (heat maps: RMSE over its allowance, TV over 1.5 x
LBSC's; ≤ 1 meets the goal).  With ``--holdout`` the cells are split into a tuning subset and
hold-out cells (:func:`split`), reported separately.  Pure over the rows apart from the writers.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.app.sweep_spec import SweepSpec
from mavguide.config import ReferenceConfig

__all__ = ["GOALS", "Goals", "cells", "judge", "main", "split", "summary_lines", "write_report"]


@dataclass(frozen=True, slots=True)
class Goals:
    """The goal of a cell (ratios, –)."""

    rmse_vs_lbsc: float = 0.3
    rmse_vs_floor: float = 1.2
    tv_vs_lbsc: float = 1.5
    clean_rmse_vs_paper: float = 1.1

    @property
    def near_floor(self) -> float:
        """LBSC is near the estimator-error floor when its RMSE is at most this many floors
        (rmse_vs_floor / rmse_vs_lbsc: where the two RMSE clauses give the same allowance)."""
        return self.rmse_vs_floor / self.rmse_vs_lbsc


GOALS = Goals()


def _path_speed_m_s(cfg: ReferenceConfig) -> float:
    """The mean path speed of a reference (m/s), rounded to cm/s: mean |dS/dt| over one period of a
    periodic path (circle, ellipse, figure-8, helix), else over its duration."""
    from mavguide.control.reference import build_reference, mean_speed_m_s

    return round(mean_speed_m_s(build_reference(cfg)), 2)


def _labels(spec: SweepSpec) -> list[dict[str, Any]]:
    """Per grid point (the sweep's order), from the first draw's configuration of the first
    variant: path, speed_m_s (mean path speed), noise_pos_cm (telemetry σ_pos), link_ms (one way,
    without the jitter)."""
    from mavguide import config as cfgmod
    from mavguide.app.sweep_spec import tasks_of

    first: dict[int, Mapping[str, Any]] = {}
    for t in tasks_of(spec):
        if t.draw == 0 and t.grid not in first:
            first[t.grid] = t.data
    out = []
    for gi in sorted(first):
        c = cfgmod.from_dict(first[gi], source=f"{spec.path} [grid point {gi}]")
        out.append({"path": c.reference.path, "speed_m_s": _path_speed_m_s(c.reference),
                    "noise_pos_cm": round(100.0 * c.truth.noise.pos_m, 3),
                    "link_ms": round(1000.0 * c.sim.downlink_delay_s, 3)})
    return out


def _num(row: Mapping[str, Any] | None, key: str) -> float:
    v = None if row is None else row.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _rmse(row: Mapping[str, Any] | None) -> float:
    """The true position RMSE of a row (``rmse_true_pos_m``: the truth against the reference each
    tick logged, at the instant its measured state describes), else the recorded one
    (``rmse_pos_m``: the measured position) when a row has no truth (m)."""
    true = _num(row, "rmse_true_pos_m")
    return true if math.isfinite(true) else _num(row, "rmse_pos_m")


def judge(nmpc: Mapping[str, Any] | None, lbsc: Mapping[str, Any] | None, paper: Mapping[str, Any] | None,
          *, clean: bool, goals: Goals = GOALS) -> dict[str, Any]:
    """The goal of one cell from its three rows (summary keys; a missing or failed row: NaN).

    Returns the numbers (``rmse_m``, ``lbsc_rmse_m``, ``floor_m``, ``lbsc_near_floor`` (the floor
    clause applies), ``allowed_rmse_m``, ``tv``,
    ``lbsc_tv``, ``fallbacks``, ``paper_rmse_m``), the ratios (``rmse_vs_lbsc``,
    ``rmse_vs_allowed``, ``tv_vs_lbsc``, ``tv_vs_allowed``, ``rmse_vs_paper``), ``fails`` (the goals
    not met: "rmse", "tv", "fallbacks", "clean", "missing") and ``ok``.

    >>> j = judge({"rmse_pos_m": 0.01, "u_total_variation": 9.0, "fallback_steps": 0,
    ...            "rmse_estimate_pos_m": 0.009}, {"rmse_pos_m": 0.02, "u_total_variation": 10.0},
    ...           None, clean=False)
    >>> j["allowed_rmse_m"], j["ok"]   # LBSC near the floor: 1.2 x floor = 0.0108 m allowed
    (0.0108, True)
    """
    rmse, tv = _rmse(nmpc), _num(nmpc, "u_total_variation")
    l_rmse, l_tv = _rmse(lbsc), _num(lbsc, "u_total_variation")
    floor = _num(nmpc, "rmse_estimate_pos_m")
    fb = _num(nmpc, "fallback_steps")
    p_rmse = _rmse(paper)
    near = math.isfinite(floor) and floor > 0.0 and l_rmse <= goals.near_floor * floor
    allowed = goals.rmse_vs_floor * floor if near else goals.rmse_vs_lbsc * l_rmse
    allowed_tv = goals.tv_vs_lbsc * l_tv
    fails = []
    if not (math.isfinite(rmse) and math.isfinite(l_rmse) and math.isfinite(tv) and math.isfinite(l_tv)):
        fails.append("missing")
    else:
        if rmse > allowed:
            fails.append("rmse")
        if tv > allowed_tv:
            fails.append("tv")
        if fb != 0:
            fails.append("fallbacks")
    if clean and "missing" not in fails and not rmse <= goals.clean_rmse_vs_paper * p_rmse:
        fails.append("clean")
    return {
        "rmse_m": rmse, "lbsc_rmse_m": l_rmse, "floor_m": floor, "lbsc_near_floor": near,
        "allowed_rmse_m": round(allowed, 12),
        "tv": tv, "lbsc_tv": l_tv, "fallbacks": fb, "paper_rmse_m": p_rmse,
        "rmse_vs_lbsc": rmse / l_rmse, "rmse_vs_allowed": rmse / allowed if allowed > 0 else math.nan,
        "tv_vs_lbsc": tv / l_tv, "tv_vs_allowed": tv / allowed_tv, "rmse_vs_paper": rmse / p_rmse,
        "clean": clean, "fails": fails, "ok": not fails,
    }


def split(labels: Sequence[Mapping[str, Any]]) -> list[str]:
    """"tune" or "holdout" per cell: the hold-out cells are the middle speed at the middle noise
    on every path and link, and every cell of the middle link at the middle speed: conditions
    between the tuning cells', never flown while tuning."""
    def mid(key: str) -> Any:
        vals = sorted({lab[key] for lab in labels})
        return vals[len(vals) // 2]

    s, n, ln = mid("speed_m_s"), mid("noise_pos_cm"), mid("link_ms")
    return ["holdout" if lab["speed_m_s"] == s and (lab["noise_pos_cm"] == n or lab["link_ms"] == ln)
            else "tune" for lab in labels]


def cells(spec: SweepSpec, rows: Sequence[Mapping[str, Any]], *, evaluated: str = "NMPC",
          reference: str = "LBSC", paper: str = "paper", goals: Goals = GOALS,
          holdout: bool = False) -> list[dict[str, Any]]:
    """One judged row per grid point of ``spec`` (labels + :func:`judge`), from the sweep's rows
    (``grid`` index, ``variant``; rows that did not fly count as missing)."""
    labels = _labels(spec)
    by: dict[tuple[int, str], Mapping[str, Any]] = {
        (int(r["grid"]), str(r["variant"])): r for r in rows if r.get("status") == "ok"}
    noise_min = min((lab.get("noise_pos_cm", 0.0) for lab in labels), default=0.0)
    sets = split(labels) if holdout else ["all"] * len(labels)
    out = []
    for gi, lab in enumerate(labels):
        clean = lab.get("noise_pos_cm", 0.0) == noise_min and lab.get("link_ms", 0.0) == 0.0
        j = judge(by.get((gi, evaluated)), by.get((gi, reference)), by.get((gi, paper)), clean=clean,
                  goals=goals)
        out.append({"cell": gi, **lab, "set": sets[gi], **j})
    return out


def summary_lines(table: Sequence[Mapping[str, Any]]) -> list[str]:
    """How many cells meet each goal, per set (all / tune / holdout)."""
    lines = []
    for name in sorted({str(c["set"]) for c in table}):
        cs = [c for c in table if c["set"] == name]
        n = len(cs)
        clean = [c for c in cs if c["clean"]]

        def count(goal: str, among: Sequence[Mapping[str, Any]]) -> int:
            return sum(goal not in c["fails"] and "missing" not in c["fails"] for c in among)

        rv = np.array([c["rmse_vs_lbsc"] for c in cs], float)
        tv = np.array([c["tv_vs_lbsc"] for c in cs], float)
        lines.append(
            f"{name}: {sum(bool(c['ok']) for c in cs)}/{n} cells meet every goal; "
            f"RMSE {count('rmse', cs)}/{n}, "
            f"TV {count('tv', cs)}/{n}, fallbacks {count('fallbacks', cs)}/{n}, clean vs paper "
            f"{count('clean', clean)}/{len(clean)}; {sum('missing' in c['fails'] for c in cs)} missing; "
            f"LBSC near the floor (its clause) in {sum(bool(c['lbsc_near_floor']) for c in cs)}; "
            f"RMSE/LBSC median {np.nanmedian(rv):.2f} "
            f"(worst {np.nanmax(rv):.2f}), TV/LBSC median {np.nanmedian(tv):.2f} (worst {np.nanmax(tv):.2f})")
    return lines


_COLS = ("cell", "set", "path", "speed_m_s", "noise_pos_cm", "link_ms", "rmse_m", "lbsc_rmse_m", "floor_m",
         "lbsc_near_floor", "allowed_rmse_m", "rmse_vs_lbsc", "rmse_vs_allowed", "tv", "lbsc_tv",
         "tv_vs_lbsc", "fallbacks", "paper_rmse_m", "rmse_vs_paper", "clean", "fails")


def _markdown(table: Sequence[Mapping[str, Any]]) -> str:
    head = ("| path | v m/s | σ cm | link ms | set | RMSE m | LBSC m | floor m | RMSE/LBSC | RMSE/allowed "
            "| TV/LBSC | fb | RMSE/paper | fails |")
    lines = [head, "|" + "---|" * 14]
    for c in table:
        paper = f"{c['rmse_vs_paper']:.2f}" if c["clean"] else "–"
        near = "*" if c["lbsc_near_floor"] else ""
        lines.append(
            f"| {c['path']} | {c['speed_m_s']:g} | {c['noise_pos_cm']:g} | {c['link_ms']:g} | {c['set']} | "
            f"{c['rmse_m']:.4f} | {c['lbsc_rmse_m']:.4f} | {c['floor_m']:.4f}{near} | "
            f"{c['rmse_vs_lbsc']:.2f} | {c['rmse_vs_allowed']:.2f} | {c['tv_vs_lbsc']:.2f} | "
            f"{c['fallbacks']:g} | {paper} | "
            f"{', '.join(c['fails']) or 'ok'} |")
    return "\n".join(lines) + "\n"


def _heatmap(table: Sequence[Mapping[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    rows = sorted({(c["path"], c["speed_m_s"]) for c in table})
    cols = sorted({(c["link_ms"], c["noise_pos_cm"]) for c in table})
    panels = [("rmse_vs_allowed", "RMSE / allowed (max(0.3 LBSC, 1.2 floor))"),
              ("tv_vs_allowed", "TV / (1.5 x LBSC's)")]
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.1 * len(cols) * 2, 1.5 + 0.55 * len(rows)))
    for ax, (key, title) in zip(axes, panels, strict=True):
        m = np.full((len(rows), len(cols)), np.nan)
        for c in table:
            m[rows.index((c["path"], c["speed_m_s"])), cols.index((c["link_ms"], c["noise_pos_cm"]))] = c[key]
        finite = m[np.isfinite(m)]
        hi = max(2.0, float(np.max(finite)) if finite.size else 2.0)
        im = ax.imshow(m, cmap="RdYlGn_r", norm=TwoSlopeNorm(vmin=0.0, vcenter=1.0, vmax=hi), aspect="auto")
        for i, j in itertools.product(range(len(rows)), range(len(cols))):
            if np.isfinite(m[i, j]):
                ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(cols)), [f"{ln:g} ms\n{n:g} cm" for ln, n in cols], fontsize=7)
        ax.set_yticks(range(len(rows)), [f"{p} {v:g} m/s" for p, v in rows], fontsize=7)
        ax.set_xlabel("link each way / telemetry σ_pos")
        ax.set_title(title + "; ≤ 1 meets it", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_report(out: Path, table: Sequence[Mapping[str, Any]], *, plots: bool = True) -> list[str]:
    """``grid.csv``, ``grid.md``, ``grid.json`` (and ``grid.png``) in ``out``; the summary lines."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "grid.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(_COLS), extrasaction="ignore")
        w.writeheader()
        for c in table:
            w.writerow({**c, "fails": " ".join(c["fails"])})
    lines = summary_lines(table)
    note = "\n(*: LBSC near the estimator-error floor, the allowance is 1.2 x the floor)\n"
    (out / "grid.md").write_text("\n".join(f"- {ln}" for ln in lines) + "\n\n" + _markdown(table) + note)
    (out / "grid.json").write_text(json.dumps(list(table), indent=1, default=float) + "\n")
    if plots:
        _heatmap(table, out / "grid.png")
    return lines


def main(argv: Sequence[str]) -> int:
    """``mavguide evaluate grid --out DIR [--sweep FILE] [--workers N] [--resume] [--report-only]``."""
    import argparse

    from mavguide.app import sweep as sw
    from mavguide.app.sweep_exec import read_rows
    from mavguide.app.sweep_spec import find_sweep, load_sweep

    ap = argparse.ArgumentParser(prog="mavguide evaluate grid",
                                 description="the quality grid: the daemon default vs LBSC per cell")
    ap.add_argument("--out", required=True, help="output directory of the sweep and the grid report")
    ap.add_argument("--sweep", default="grid", help="the sweep (default: the shipped grid)")
    ap.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: usable cores; 0: in this process)")
    ap.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    ap.add_argument("--report-only", action="store_true", help="judge the rows already in --out")
    ap.add_argument("--holdout", action="store_true", help="report the tuning and hold-out cells apart")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if not a.report_only:
        workers = ["--workers", str(a.workers)] if a.workers is not None else []
        rc = sw.main([a.sweep, "--out", a.out, *workers,
                      *(["--resume"] if a.resume else []), *(["--no-plots"] if a.no_plots else [])])
        if rc != 0:
            return rc
    spec = load_sweep(find_sweep(a.sweep))
    table = cells(spec, read_rows(out), holdout=a.holdout)
    for line in write_report(out, table, plots=not a.no_plots):
        print(line)
    failing = [c for c in table if not c["ok"]]
    for c in failing:
        print(f"fails: {c['path']} {c['speed_m_s']:g} m/s, σ {c['noise_pos_cm']:g} cm, "
              f"link {c['link_ms']:g} ms: "
              f"{', '.join(c['fails'])} (RMSE/LBSC {c['rmse_vs_lbsc']:.2f}, RMSE/allowed "
              f"{c['rmse_vs_allowed']:.2f}, TV/LBSC {c['tv_vs_lbsc']:.2f})")
    print(f"{out}/grid.md, grid.csv, grid.png")
    return 0
