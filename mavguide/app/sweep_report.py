"""The outputs of a sweep: rows as CSV and Parquet, the aggregate per variant, plots, reproduction configs."""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.app.sweep_exec import TIMING_KEYS, json_default
from mavguide.app.sweep_spec import SweepSpec, Task

__all__ = [
    "AGG_METRICS", "aggregate", "finite_values", "format_aggregate", "influential_key", "toml_text",
    "write_draw", "write_outputs",
]

AGG_METRICS = ("rmse_pos_m", "final_pos_err_m", "max_pos_err_second_half_m", "min_obstacle_clearance_m",
               "u_total_variation", "fallback_steps", "max_abs_u")


# --------------------------------------------------------------------------- outputs


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every key of the rows in first-seen order, with an ok row's order first and timings last."""
    cols: list[str] = []
    seen: set[str] = set()
    for r in sorted(rows, key=lambda r: r.get("status") != "ok"):
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    return [c for c in cols if c not in TIMING_KEYS] + [c for c in cols if c in TIMING_KEYS]


def finite_values(vals: Iterable[Any]) -> np.ndarray:
    a = np.array([float(v) for v in vals if isinstance(v, int | float) and not isinstance(v, bool)], float)
    return a[np.isfinite(a)]


def aggregate(rows: Sequence[Mapping[str, Any]], variants: Sequence[str]) -> list[dict[str, Any]]:
    """Per variant: n, success / collision / divergence / error rates, and median, p5, p95, worst of
    :data:`AGG_METRICS` over the runs that flew (worst = max; for the clearance, min)."""
    table = []
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        n = len(rs)
        flew = [r for r in rs if r.get("status") == "ok"]
        rec: dict[str, Any] = {
            "variant": v, "runs": n,
            "success_rate": sum(bool(r.get("success")) for r in rs) / n if n else math.nan,
            "collision_rate": sum(bool(r.get("collision")) for r in rs) / n if n else math.nan,
            "divergence_rate": sum(bool(r.get("diverged")) for r in rs) / n if n else math.nan,
            "error_rate": sum(r.get("status") != "ok" for r in rs) / n if n else math.nan,
            # with sweep.converged_m: final position error below it (None: not judged)
            "converged_rate": (sum(bool(r.get("converged")) for r in rs) / n
                               if n and any("converged" in r for r in rs) else None),
        }
        for m in AGG_METRICS:
            a = finite_values(r.get(m) for r in flew)
            if a.size:
                p5, med, p95 = np.percentile(a, [5, 50, 95])
                worst = float(np.min(a) if m == "min_obstacle_clearance_m" else np.max(a))
                rec.update({f"{m}_median": float(med), f"{m}_p5": float(p5), f"{m}_p95": float(p95),
                            f"{m}_worst": worst})
            else:
                rec.update({f"{m}_{s}": None for s in ("median", "p5", "p95", "worst")})
        table.append(rec)
    return table


def format_aggregate(table: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of the main aggregate numbers."""
    def f(v: Any, fmt: str = ".4f") -> str:
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)

    head = ("| variant | runs | success | collision | diverged | converged | error | RMSE median (m) "
            "| RMSE p5 | RMSE p95 | RMSE worst | max err p95 (m) | min clearance worst (m) | TV(u) p5 "
            "| TV(u) median | TV(u) p95 | fallback p95 |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in table:
        lines.append(
            f"| {r['variant']} | {r['runs']} | {f(r['success_rate'], '.1%')} "
            f"| {f(r['collision_rate'], '.1%')} "
            f"| {f(r['divergence_rate'], '.1%')} | {f(r.get('converged_rate'), '.1%')} "
            f"| {f(r['error_rate'], '.1%')} | {f(r['rmse_pos_m_median'])} "
            f"| {f(r['rmse_pos_m_p5'])} | {f(r['rmse_pos_m_p95'])} | {f(r['rmse_pos_m_worst'])} "
            f"| {f(r['max_pos_err_second_half_m_p95'])} | {f(r['min_obstacle_clearance_m_worst'])} "
            f"| {f(r['u_total_variation_p5'], '.2f')} | {f(r['u_total_variation_median'], '.2f')} "
            f"| {f(r['u_total_variation_p95'], '.2f')} | {f(r['fallback_steps_p95'], '.0f')} |")
    return "\n".join(lines)


def influential_key(rows: Sequence[Mapping[str, Any]], keys: Sequence[str], metric: str = "rmse_pos_m"
                    ) -> tuple[str | None, float]:
    """The varied column with the largest |Spearman ρ| against ``metric`` over the runs that flew.

    ρ is computed within each (base, variant) group — the scenario itself would otherwise dominate
    — and averaged with the groups' sizes as weights.
    """
    flew = [r for r in rows if r.get("status") == "ok" and isinstance(r.get(metric), int | float)]
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in flew:
        groups.setdefault((r["base"], r["variant"]), []).append(r)
    best: tuple[str | None, float] = (None, 0.0)
    for k in keys:
        num, den = 0.0, 0
        for g in groups.values():
            pairs = [(r[k], r[metric]) for r in g
                     if isinstance(r.get(k), int | float) and not isinstance(r.get(k), bool)
                     and math.isfinite(r[k]) and math.isfinite(r[metric])]
            if len(pairs) < 3:
                continue
            x, y = np.array(pairs, float).T
            if np.ptp(x) == 0 or np.ptp(y) == 0:
                continue
            rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
            num += len(pairs) * float(np.corrcoef(rx, ry)[0, 1])
            den += len(pairs)
        if den and abs(num / den) > abs(best[1]):
            best = (k, num / den)
    return best


def toml_text(data: Mapping[str, Any], header: str = "") -> str:
    """Plain TOML data (tables, arrays, inline tables, numbers, strings, booleans) as TOML text."""
    def key(k: str) -> str:
        return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            if math.isfinite(v):
                return repr(v)
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{ " + ", ".join(f"{key(k)} = {val(x)}" for k, x in v.items() if x is not None) + " }"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    lines = [header] if header else []

    def table(t: Mapping[str, Any], path: list[str]) -> None:
        scalars = [(k, v) for k, v in t.items() if v is not None and not isinstance(v, Mapping)]
        subs = [(k, v) for k, v in t.items() if isinstance(v, Mapping)]
        if path and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(key(p) for p in path) + "]")
        for k, v in scalars:
            lines.append(f"{key(k)} = {val(v)}")
        for k, v in subs:
            table(v, [*path, k])

    table(data, [])
    return "\n".join(lines).lstrip("\n") + "\n"


def write_draw(out: Path, task: Task, why: str) -> Path:
    """``out/draws/CASE--VARIANT.toml``: the run as a scenario config (``mavguide scenario --config``)."""
    d = out / "draws"
    d.mkdir(parents=True, exist_ok=True)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{task.case}--{task.variant}")
    p = d / f"{safe}.toml"
    header = (f"# mavguide sweep: {why}\n# reproduce: mavguide scenario --config {p}\n"
              f"# from {task.source}, draw {task.draw}, seed {task.seed}; varied: "
              + json.dumps(dict(task.varied), default=str))
    if "__error__" in task.data:
        p.write_text(header + "\n# the variant does not build: " + str(task.data["__error__"]) + "\n")
    else:
        p.write_text(toml_text(task.data, header))
    return p


def write_outputs(out: Path, spec: SweepSpec, rows: Sequence[dict[str, Any]], tasks: Sequence[Task], *,
                  plots: bool = True) -> dict[str, Any]:
    """rows.csv, rows.parquet, aggregate.csv/.md, plots and reproduction configs from ``rows``."""
    order = {(t.case, t.variant): i for i, t in enumerate(tasks)}
    rows = sorted(rows, key=lambda r: order.get((r["case"], r["variant"]), len(order)))
    cols = _columns(rows)
    with (out / "rows.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    notes = []
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table_pa = pa.Table.from_pylist(_typed_columns(rows, cols))
        pq.write_table(table_pa, out / "rows.parquet")
    except ImportError:
        notes.append("rows.parquet not written: pyarrow is not installed (pip install 'mavguide[cluster]')")
    variants = [v.name for v in spec.variants]
    table = aggregate(rows, variants)
    with (out / "aggregate.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    text = format_aggregate(table)
    by_base = []
    if len(spec.bases) > 1:
        for base in spec.bases:
            for rec in aggregate([r for r in rows if r["base"] == base.name], variants):
                by_base.append({**rec, "variant": f"{base.name} / {rec['variant']}"})
        with (out / "aggregate_by_base.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(by_base[0]))
            w.writeheader()
            w.writerows(by_base)
        text += "\n\nper base:\n\n" + format_aggregate(by_base)
    if spec.obstacles is not None:  # with drawn obstacles: per number placed beside the reference
        by_ob = []
        for n in sorted({r["obstacles.placed"] for r in rows if isinstance(r.get("obstacles.placed"), int)}):
            for rec in aggregate([r for r in rows if r.get("obstacles.placed") == n], variants):
                by_ob.append({**rec, "variant": f"{n} obstacle{'' if n == 1 else 's'} / {rec['variant']}"})
        if by_ob:
            with (out / "aggregate_by_obstacles.csv").open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(by_ob[0]))
                w.writeheader()
                w.writerows(by_ob)
            text += "\n\nper number of obstacles drawn beside the reference:\n\n" + format_aggregate(by_ob)
    (out / "aggregate.md").write_text(f"# sweep {spec.name}: {len(rows)} runs\n\n{text}\n")
    by_id = {(t.case, t.variant): t for t in tasks}
    repro = []
    for r in rows:
        if not r.get("success"):
            t = by_id.get((r["case"], r["variant"]))
            if t is not None:
                why = r.get("reason") or r.get("status", "failed")
                status = "" if r.get("status") == "ok" else f" ({r.get('status')})"
                repro.append(write_draw(out, t, f"failed{status}: {why}"))
    for v in variants:
        flew = [r for r in rows if r["variant"] == v and r.get("status") == "ok"
                and isinstance(r.get("rmse_pos_m"), float) and math.isfinite(r["rmse_pos_m"])]
        if flew:
            worst = max(flew, key=lambda r: r["rmse_pos_m"])
            t = by_id.get((worst["case"], worst["variant"]))
            if t is not None:
                why = f"worst rmse_pos_m of variant {v}: {worst['rmse_pos_m']:.6g} m"
                repro.append(write_draw(out, t, why))
    key, rho = influential_key(rows, [c for c in cols if _is_varied(c, spec)])
    if plots and rows:
        _plots(out, rows, variants, key, rho)
    summary = {"sweep": spec.name, "file": spec.path, "runs": len(rows), "aggregate": table,
               "influential_key": key, "spearman_rho": rho, "reproduction_configs": [str(p) for p in repro],
               "notes": notes, "warnings": list(spec.warnings)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=json_default) + "\n")
    return summary


def _typed_columns(rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> list[dict[str, Any]]:
    """Rows with one type per column for Parquet: ints mixed with floats become floats, anything
    mixed with strings becomes a string (None stays null)."""
    kinds: dict[str, set[type]] = {c: set() for c in cols}
    for r in rows:
        for c in cols:
            v = r.get(c)
            if v is not None:
                kinds[c].add(type(v))
    out = []
    for r in rows:
        rec: dict[str, Any] = {}
        for c in cols:
            v, k = r.get(c), kinds[c]
            if v is not None and len(k) > 1:
                v = float(v) if k <= {int, float, bool} and k != {bool, int} else str(v)
            rec[c] = v
        out.append(rec)
    return out


def _is_varied(col: str, spec: SweepSpec) -> bool:
    base = col.split("[")[0] if col.endswith("]") else col
    return base in spec.varied_keys and base != "truth.seed"


def _plots(out: Path, rows: Sequence[Mapping[str, Any]], variants: Sequence[str], key: str | None,
           rho: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    metrics = [("rmse_pos_m", "position RMSE, 2nd half (m)"), ("max_pos_err_second_half_m", "max error (m)"),
               ("u_total_variation", "total variation of u"),
               ("min_obstacle_clearance_m", "min clearance (m)")]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 4))
    for ax, (m, label) in zip(axes, metrics, strict=True):
        data = [finite_values(r.get(m) for r in rows if r["variant"] == v and r.get("status") == "ok")
                for v in variants]
        keep = [(v, d) for v, d in zip(variants, data, strict=True) if d.size]
        if keep:
            ax.boxplot([d for _, d in keep], whis=(5, 95), showfliers=True)
            ax.set_xticks(range(1, len(keep) + 1), [v for v, _ in keep], rotation=20)
            if m != "min_obstacle_clearance_m" and all(np.all(d > 0) for _, d in keep):
                ax.set_yscale("log")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(f"per variant, whiskers p5–p95 ({len(rows)} runs)")
    fig.tight_layout()
    fig.savefig(out / "distributions.png", dpi=90)
    plt.close(fig)
    if key is None:
        return
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for v in variants:
        pts = [(r[key], r["rmse_pos_m"]) for r in rows if r["variant"] == v and r.get("status") == "ok"
               and isinstance(r.get(key), int | float) and isinstance(r.get("rmse_pos_m"), float)]
        if pts:
            x, y = np.array(pts, float).T
            ax.scatter(x, y, s=10, alpha=0.6, label=v)
    xs = finite_values(r.get(key) for r in rows)
    if xs.size and np.min(xs) > 0 and np.max(xs) > 20 * np.min(xs):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel(key)
    ax.set_ylabel("position RMSE, 2nd half (m)")
    ax.set_yscale("log")
    ax.set_title(f"most influential varied key: {key}\n(Spearman ρ = {rho:+.2f} within base and variant)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "influence.png", dpi=90)
    plt.close(fig)
