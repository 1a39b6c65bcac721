"""``mavguide sweep``: many in-process scenario runs over drawn variations, on local cores or Dask.

A sweep file (TOML) names base scenario configs, what varies by dotted config key, and the
controller variants compared on the same draws::

    [sweep]
    name = "robustness"
    bases = ["circle", "sinusoid-wind"]   # shipped names or paths (relative to this file)
    draws = 50                            # random draws per base and grid point
    seed = 1
    duration_s = 20.0                     # optional: override reference.duration_s
    divergence_m = 2.0                    # a run whose second-half error exceeds this diverged

    [sweep.grid]                          # every combination (Cartesian product)
    "controller.horizon" = [3, 7]

    [sweep.random]                        # one value per draw
    "truth.gain_factor" = { dist = "uniform", low = 0.6, high = 1.4 }
    "truth.tau_s" = { dist = "uniform", low = 0.6, high = 1.4, scale = "model.tau_s" }  # per axis
    "truth.noise.pos_m" = { dist = "log-uniform", low = 0.001, high = 0.02 }
    "reference.speed" = { dist = "normal", mean = 0.2, std = 0.02 }
    "truth.gusts" = { dist = "choice", values = [[], [{ axis = "x", start_s = 5.0, peak_m_s = 0.3 }]] }

    [[sweep.variants]]                    # default: one variant "nmpc"
    name = "NMPC"
    set = { "controller.alpha1" = 0.45 }  # dotted-key overrides of this variant
    [[sweep.variants]]
    name = "LBSC"
    run = { controller = "lbsc" }         # a [[scenario.runs]] entry (without label)

Keys are the config's dotted keys; ``name[i]`` indexes an array (``controller.r_diag[0]``,
``obstacles[1].center_m``).  Distributions: ``uniform`` (low, high), ``normal`` (mean, std),
``log-uniform`` (low, high > 0), ``choice`` (values; the row records the index).  For an array
key, numeric parameters may be arrays (one per axis) and every axis is drawn independently;
``scale = "KEY"`` multiplies the draw by the base config's value of KEY (e.g. ±40 % of the
model's τ).  Draw i of a sweep uses the random generator seeded with (seed, i) for every base,
grid point and variant, and sets ``truth.seed`` (the noise) to a value derived from it unless
``truth.seed`` is varied itself: the same seeds give the same rows on any machine or cluster
(solve times and ``wall_s`` excepted; a config with ``horizon.adaptive = true`` adapts N to the
wall clock and is therefore not reproducible: the sweep warns).

Each run is one in-process scenario run (:func:`mavguide_sim.runner.run_config`, the runner of
``mavguide scenario``).  Execution: a local process pool (``--workers N``, default all usable
cores) or a Dask distributed cluster (``--scheduler tcp://HOST:PORT``, extra ``[cluster]``); a
worker builds each CasADi solver once and reuses it for every run with the same controller side.
Dask workers need the same mavguide installed; ``dask worker ADDRESS --nworkers N --nthreads 1``
(the Python around each solve holds the GIL: processes scale, threads would not).

Outputs in ``--out DIR``: ``rows.jsonl`` (appended as runs finish: what ``--resume`` reads),
``rows.csv`` and ``rows.parquet`` (one row per draw and variant: varied values, seed, every
summary key, status and failure reason), ``aggregate.csv`` / ``aggregate.md`` (per variant:
median, p5, p95, worst of the main metrics; success / collision / divergence / error rates; with
several bases also per base and variant, ``aggregate_by_base.csv``),
``distributions.png``, ``influence.png`` (the metric against the varied key with the largest
|Spearman ρ| within each base and variant) and ``draws/ID.toml`` for every failed draw and the
worst draw of each variant — ``mavguide scenario --config DIR/draws/ID.toml`` reproduces it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import tomllib
import typing
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mavguide import config as cfgmod
from mavguide.config import Config, RunConfig
from mavguide.errors import ConfigError, MavguideError

__all__ = [
    "Distribution", "SweepSpec", "Task", "Variant", "aggregate", "execute", "load_sweep", "main", "run_task",
    "tasks_of", "write_outputs",
]

DISTS = ("uniform", "normal", "log-uniform", "choice")
#: metrics of the aggregate table; "worst" is the max except for the clearance (min)
AGG_METRICS = ("rmse_pos_m", "final_pos_err_m", "max_pos_err_second_half_m", "min_obstacle_clearance_m",
               "u_total_variation", "fallback_steps", "max_abs_u")
#: row keys that depend on the machine (excluded when comparing runs of the same seeds)
TIMING_KEYS = ("solve_ms_p50", "solve_ms_p99", "wall_s", "worker")
_KEY_SEG = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


def _fail(file: str, key: str, msg: str) -> Any:
    raise ConfigError(f"{file}: key '{key}': {msg}")


# --------------------------------------------------------------------------- dotted keys


def _parse_key(key: str) -> list[tuple[str, int | None]]:
    segs = []
    for part in key.split("."):
        m = _KEY_SEG.match(part)
        if not m:
            raise ValueError(f"not a dotted config key: {key!r}")
        segs.append((m.group(1), None if m.group(2) is None else int(m.group(2))))
    return segs


def _plain(v: Any) -> Any:
    """A config value as TOML-like data (dataclasses -> dicts, tuples -> lists)."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)
                if not f.metadata.get("internal")}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def get_value(cfg: Config, key: str) -> Any:
    """The effective value (defaults included) of a dotted key in a loaded config, as plain data."""
    obj: Any = cfg
    for name, idx in _parse_key(key):
        if not hasattr(obj, name):
            raise KeyError(key)
        obj = getattr(obj, name)
        if idx is not None:
            if not isinstance(obj, tuple) or idx >= len(obj):
                raise KeyError(key)
            obj = obj[idx]
    return _plain(obj)


def set_value(data: dict[str, Any], cfg: Config, key: str, value: Any) -> None:
    """Set a dotted key in raw config data (tables created; an indexed array is filled from ``cfg``)."""
    segs = _parse_key(key)
    node: Any = data
    path: list[str] = []
    for i, (name, idx) in enumerate(segs):
        last = i == len(segs) - 1
        path.append(name if idx is None else f"{name}[{idx}]")
        if idx is None:
            if last:
                node[name] = value
                return
            if not isinstance(node.get(name), dict):
                node[name] = {}
            node = node[name]
            continue
        if not isinstance(node.get(name), list):
            try:
                node[name] = get_value(cfg, ".".join([*path[:-1], name]))
            except KeyError:
                node[name] = None
            if not isinstance(node[name], list):
                raise KeyError(key)
        arr = node[name]
        if idx >= len(arr):
            raise KeyError(key)
        if last:
            arr[idx] = value
            return
        if not isinstance(arr[idx], dict):
            raise KeyError(key)
        node = arr[idx]


# --------------------------------------------------------------------------- the sweep file


@dataclass(frozen=True, slots=True)
class Distribution:
    """One random axis: ``dist`` with its parameters; ``size`` > 0 draws an array of that length."""

    key: str
    dist: str
    params: Mapping[str, Any]
    size: int = 0
    scale: tuple[float, ...] | None = None

    def sample(self, rng: np.random.Generator) -> Any:
        """One value (float, list of floats, or for ``choice`` the index)."""
        if self.dist == "choice":
            return int(rng.integers(len(self.params["values"])))
        n = self.size or 1
        p = {k: np.broadcast_to(np.asarray(v, float), (n,)) for k, v in self.params.items()}
        if self.dist == "uniform":
            x = rng.uniform(p["low"], p["high"])
        elif self.dist == "normal":
            x = rng.normal(p["mean"], p["std"])
        else:
            x = np.exp(rng.uniform(np.log(p["low"]), np.log(p["high"])))
        if self.scale is not None:
            x = x * np.asarray(self.scale)
        vals = [float(v) for v in x]
        return vals if self.size else vals[0]

    def central(self) -> Any:
        """A representative value for checking the file: the middle of the range (geometric for
        log-uniform), the mean; for ``choice`` see :meth:`value` of each index."""
        n = self.size or 1
        p = {k: np.broadcast_to(np.asarray(v, float), (n,)) for k, v in self.params.items() if k != "values"}
        if self.dist == "uniform":
            x = 0.5 * (p["low"] + p["high"])
        elif self.dist == "normal":
            x = p["mean"]
        else:
            x = np.sqrt(p["low"] * p["high"])
        if self.scale is not None:
            x = x * np.asarray(self.scale)
        vals = [float(v) for v in x]
        return vals if self.size else vals[0]

    def value(self, drawn: Any) -> Any:
        """The config value of a drawn sample (``choice``: the chosen entry)."""
        return self.params["values"][drawn] if self.dist == "choice" else drawn


@dataclass(frozen=True, slots=True)
class Variant:
    """A named controller variant: a scenario run entry and dotted-key overrides."""

    name: str
    run: Mapping[str, Any] = field(default_factory=dict)
    overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Base:
    """A base scenario: its name, raw TOML data and the loaded config."""

    name: str
    path: str
    data: Mapping[str, Any]
    cfg: Config


@dataclass(frozen=True, slots=True)
class SweepSpec:
    """A validated sweep file."""

    path: str
    name: str
    bases: tuple[Base, ...]
    draws: int
    seed: int
    duration_s: float | None
    divergence_m: float
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    random: tuple[Distribution, ...]
    variants: tuple[Variant, ...]
    tune: Mapping[str, Any]
    warnings: tuple[str, ...]
    fingerprint: str

    @property
    def varied_keys(self) -> list[str]:
        """Grid keys then random keys."""
        return [k for k, _ in self.grid] + [d.key for d in self.random]


def _resolve_base(name: str, sweep_path: Path) -> Path:
    from mavguide.app.cli import find_config

    p = Path(name)
    if p.suffix == ".toml" and not p.is_absolute():
        cand = sweep_path.parent / p
        if cand.exists():
            return cand
    return find_config(name)


def _table(v: Any, file: str, key: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        _fail(file, key, f"expected a table, got {type(v).__name__}")
    return v


def _check_keys(t: Mapping[str, Any], allowed: Sequence[str], file: str, prefix: str) -> None:
    for k in t:
        if k not in allowed:
            _fail(file, f"{prefix}.{k}", f"unknown key; allowed keys here: {', '.join(allowed)}")


def _number(v: Any, file: str, key: str, *, positive: bool = False) -> Any:
    vals = v if isinstance(v, list) else [v]
    bad = [x for x in vals if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)]
    if not vals or bad:
        _fail(file, key, f"expected a finite number or an array of them, got {v!r}")
    if positive and any(x <= 0 for x in vals):
        _fail(file, key, f"value {v!r} out of range; allowed: > 0")
    return v


def _distribution(key: str, spec: Any, file: str, bases: Sequence[Base]) -> Distribution:
    where = f"sweep.random.{key}"
    t = _table(spec, file, where)
    dist = str(t.get("dist"))
    if dist not in DISTS:
        _fail(file, f"{where}.dist", f"value {dist!r} not allowed; allowed: {', '.join(map(repr, DISTS))}")
    need = {"uniform": ("low", "high"), "normal": ("mean", "std"), "log-uniform": ("low", "high"),
            "choice": ("values",)}[dist]
    _check_keys(t, ("dist", "scale", *need), file, where)
    for k in need:
        if k not in t:
            _fail(file, f"{where}.{k}", "required key is missing")
    if dist == "choice":
        if not isinstance(t["values"], list) or not t["values"]:
            _fail(file, f"{where}.values", "expected a non-empty array of values")
        if "scale" in t:
            _fail(file, f"{where}.scale", "not allowed with dist = 'choice'")
        return Distribution(key, dist, {"values": t["values"]})
    params = {k: _number(t[k], file, f"{where}.{k}", positive=(dist == "log-uniform" or k == "std"))
              for k in need}
    lens = {len(v) for v in params.values() if isinstance(v, list)}
    if len(lens) > 1:
        _fail(file, where, f"per-axis arrays of different lengths {sorted(lens)}")
    a, b = params.get("low"), params.get("high")
    if a is not None and b is not None and np.any(np.asarray(a, float) > np.asarray(b, float)):
        _fail(file, f"{where}.low", f"low {a!r} must be <= high {b!r}")
    # the array length of the key, from the (first) base config: its value or the scale's
    scale: tuple[float, ...] | None = None
    base_cfg = bases[0].cfg
    try:
        current = get_value(base_cfg, key)
    except KeyError:
        current = None  # unknown keys are reported by the config when the value is applied
    if "scale" in t:
        sk = t["scale"]
        try:
            sv = get_value(base_cfg, sk) if isinstance(sk, str) else None
        except KeyError:
            sv = None
        if sv is None or isinstance(sv, bool) or not isinstance(sv, int | float | list):
            _fail(file, f"{where}.scale", f"{sk!r} is not a numeric config key of {bases[0].name}")
        scale = tuple(float(x) for x in sv) if isinstance(sv, list) else (float(typing.cast(float, sv)),)
    size = 0
    if isinstance(current, list) or (scale is not None and len(scale) > 1) or lens:
        size = lens.pop() if lens else (len(scale) if scale is not None and len(scale) > 1
                                        else len(current) if isinstance(current, list) else 0)
        if size == 0:
            _fail(file, where, f"cannot tell the array length of {key!r}: give per-axis arrays or a scale")
    if scale is not None and len(scale) not in (1, size or 1):
        _fail(file, f"{where}.scale", f"{t['scale']!r} has {len(scale)} elements, the key {size or 1}")
    if scale is not None and len(scale) == 1 and size:
        scale = scale * size
    return Distribution(key, dist, params, size, scale)


def _fingerprint(data: Mapping[str, Any], bases: Sequence[Base]) -> str:
    h = hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode())
    for b in bases:
        h.update(json.dumps(b.data, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def load_sweep(path: str | Path, *, draws: int | None = None) -> SweepSpec:
    """Read and validate a sweep file; errors name the file, the key and the allowed values.

    ``draws`` overrides ``sweep.draws`` (draw i stays the same draw: a smaller count is a prefix).
    """
    p = Path(path)
    file = str(p)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read as a sweep file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    _check_keys(data, ("sweep", "tune"), file, "<top>")
    sw = _table(data.get("sweep"), file, "sweep")
    _check_keys(sw, ("name", "base", "bases", "draws", "seed", "duration_s", "divergence_m", "grid",
                     "random", "variants"), file, "sweep")
    if ("base" in sw) == ("bases" in sw):
        _fail(file, "sweep.bases",
              "give exactly one of sweep.base (a name or path) or sweep.bases (an array)")
    names = [sw["base"]] if "base" in sw else sw["bases"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        _fail(file, "sweep.bases", f"expected a non-empty array of scenario names or paths, got {names!r}")
    bases = []
    for i, n in enumerate(names):
        try:
            bp = _resolve_base(n, p)
            raw = tomllib.loads(bp.read_text())
        except MavguideError as exc:
            _fail(file, f"sweep.bases[{i}]", str(exc))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            _fail(file, f"sweep.bases[{i}]", f"cannot read {n!r}: {exc}")
        bases.append(Base(name=Path(n).stem, path=str(bp), data=raw,
                          cfg=cfgmod.from_dict(raw, source=str(bp))))
    if len({b.name for b in bases}) != len(bases):
        _fail(file, "sweep.bases", "two bases have the same name")

    def integer(key: str, default: int, lo: int, hi: int) -> int:
        v = sw.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            _fail(file, f"sweep.{key}", f"expected an integer, got {v!r}; allowed: >= {lo} and <= {hi}")
        return int(v)

    def positive(key: str, default: float | None) -> float | None:
        v = sw.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            _fail(file, f"sweep.{key}", f"expected a number, got {v!r}; allowed: > 0")
        return float(v)

    if draws is not None:
        sw = {**sw, "draws": draws}
        data = {**data, "sweep": sw}
    draws = integer("draws", 1, 1, 1_000_000)
    seed = integer("seed", 0, 0, 2**32 - 1)
    duration = positive("duration_s", None)
    divergence = positive("divergence_m", 2.0)
    name = sw.get("name", p.stem)
    if not isinstance(name, str):
        _fail(file, "sweep.name", f"expected a string, got {name!r}")
    grid_t = _table(sw.get("grid", {}), file, "sweep.grid")
    grid = []
    for k, vals in grid_t.items():
        if not isinstance(vals, list) or not vals:
            _fail(file, f"sweep.grid.{k}", f"expected a non-empty array of values, got {vals!r}")
        grid.append((k, tuple(vals)))
    rand_t = _table(sw.get("random", {}), file, "sweep.random")
    for k in rand_t:
        if k in grid_t:
            _fail(file, f"sweep.random.{k}", "also in sweep.grid: vary a key in one of them")
    random = [_distribution(k, v, file, bases) for k, v in rand_t.items()]
    vlist = sw.get("variants", [{"name": "nmpc"}])
    if not isinstance(vlist, list) or not vlist:
        _fail(file, "sweep.variants", "expected a non-empty array of tables [[sweep.variants]]")
    variants = []
    run_fields = {f.name for f in dataclasses.fields(RunConfig)} - {"label"}
    for i, v in enumerate(vlist):
        where = f"sweep.variants[{i}]"
        t = _table(v, file, where)
        _check_keys(t, ("name", "run", "set"), file, where)
        vn = t.get("name")
        if not isinstance(vn, str) or not vn:
            _fail(file, f"{where}.name", "required: a non-empty string")
        assert isinstance(vn, str)
        run = dict(_table(t.get("run", {}), file, f"{where}.run"))
        for k in run:
            if k not in run_fields:
                _fail(file, f"{where}.run.{k}",
                      f"unknown key; allowed keys here: {', '.join(sorted(run_fields))}")
        variants.append(Variant(vn, run, dict(_table(t.get("set", {}), file, f"{where}.set"))))
    if len({v.name for v in variants}) != len(variants):
        _fail(file, "sweep.variants", "two variants have the same name")
    for key in [k for k, _ in grid] + [d.key for d in random] + [k for v in variants for k in v.overrides]:
        try:
            _parse_key(key)
        except ValueError as exc:
            _fail(file, key, str(exc))
    tune = dict(_table(data.get("tune", {}), file, "tune"))
    spec = SweepSpec(path=file, name=name, bases=tuple(bases), draws=draws, seed=seed, duration_s=duration,
                     divergence_m=divergence or 2.0, grid=tuple(grid), random=tuple(random),
                     variants=tuple(variants), tune=tune, warnings=(), fingerprint=_fingerprint(data, bases))
    return dataclasses.replace(spec, warnings=tuple(_validate(spec)))


def _validate(spec: SweepSpec) -> list[str]:
    """Apply every grid value, every choice and the central value of every other distribution to
    every base with the config's own checks (a ConfigError names the key).  A draw outside a key's
    range (a normal's tail) is reported in its row; a variant that does not build is a warning (its
    rows report it), not an error of the file."""
    warnings = []
    rand = {d.key: d.value(0) if d.dist == "choice" else d.central() for d in spec.random}
    for base in spec.bases:
        probes: list[dict[str, Any]] = [{k: vals[0] for k, vals in spec.grid}]
        for k, vals in spec.grid:
            probes += [{k: v} for v in vals[1:]]
        for d in spec.random:
            if d.dist == "choice":
                probes += [{d.key: d.value(i)} for i in range(1, len(d.params["values"]))]
        for probe in probes:
            data = _apply(base, {**rand, **probe}, {}, spec.duration_s, spec.path, "sweep.grid/sweep.random")
            cfgmod.from_dict(data, source=f"{spec.path} ({base.name}, sweep.grid/sweep.random)")
        for v in spec.variants:
            try:
                run_config_of(v)
                data = _apply(base, rand, v.overrides, spec.duration_s, spec.path,
                              f"sweep.variants '{v.name}'")
                cfg = cfgmod.from_dict(data, source=f"{spec.path} ({base.name}, variant {v.name})")
            except ConfigError as exc:
                warnings.append(f"variant {v.name!r} does not build on {base.name}: {exc}")
                continue
            if cfg.horizon.adaptive and v.run.get("horizon") is None and v.run.get("controller") != "lbsc":
                warnings.append(f"variant {v.name!r} on {base.name}: horizon.adaptive = true adapts N to the "
                                "wall clock: its rows depend on the machine's load (not reproducible)")
    return warnings


def _apply(base: Base, values: Mapping[str, Any], overrides: Mapping[str, Any], duration_s: float | None,
           file: str, where: str) -> dict[str, Any]:
    data = json.loads(json.dumps(base.data))  # a deep copy of plain TOML data
    for key, value in [*values.items(), *overrides.items()]:
        try:
            set_value(data, base.cfg, key, json.loads(json.dumps(value)))
        except KeyError:
            _fail(file, key, f"({where}) not a config key of {base.name} (or an index out of range)")
    if duration_s is not None:
        data.setdefault("reference", {})["duration_s"] = duration_s
    return data


def run_config_of(v: Variant) -> RunConfig:
    """The variant's run entry as a validated :class:`RunConfig` (label = the variant's name)."""
    cfg = cfgmod.from_dict({"scenario": {"runs": [{"label": v.name, **v.run}]}},
                           source=f"variant {v.name!r} (sweep.variants.run)")
    return cfg.scenario.runs[0]


# --------------------------------------------------------------------------- tasks


@dataclass(frozen=True, slots=True)
class Task:
    """One run: a draw of a base (at a grid point) with one variant.  Picklable."""

    case: str
    variant: str
    base: str
    draw: int
    grid: int
    seed: int
    varied: Mapping[str, Any]      # the row's varied columns (choice: the index)
    data: Mapping[str, Any]        # raw config data, everything applied
    run: Mapping[str, Any]         # the [[scenario.runs]] entry
    source: str
    divergence_m: float


def draw_seed(seed: int, draw: int) -> int:
    """The truth (noise) seed of a draw: derived from (seed, draw), the same on every machine."""
    return int(np.random.default_rng([seed, draw, 1]).integers(0, 2**31 - 1))


def _flat(key: str, value: Any) -> dict[str, Any]:
    if isinstance(value, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value):
        return {f"{key}[{i}]": x for i, x in enumerate(value)}
    if isinstance(value, list | dict):
        return {key: json.dumps(value)}
    return {key: value}


def tasks_of(spec: SweepSpec, variants: Sequence[Variant] | None = None) -> list[Task]:
    """Every (base, grid point, draw, variant) run, in a fixed order."""
    out = []
    grid_points = list(itertools.product(*[vals for _, vals in spec.grid])) or [()]
    for i in range(spec.draws):
        rng = np.random.default_rng([spec.seed, i])
        drawn = {d.key: d.sample(rng) for d in spec.random}
        for gi, point in enumerate(grid_points):
            gvals = dict(zip([k for k, _ in spec.grid], point, strict=True))
            for base in spec.bases:
                case = f"{base.name}-" + (f"g{gi:02d}-" if spec.grid else "") + f"d{i:04d}"
                values = {**gvals, **{d.key: d.value(drawn[d.key]) for d in spec.random}}
                seed = draw_seed(spec.seed, i)
                if "truth.seed" not in values:
                    values["truth.seed"] = seed
                varied: dict[str, Any] = {}
                for k, v in gvals.items():
                    varied.update(_flat(k, v))
                for d in spec.random:
                    varied.update(_flat(d.key, drawn[d.key]))
                for v in variants or spec.variants:
                    try:
                        data = _apply(base, values, v.overrides, spec.duration_s, spec.path,
                                      f"variant {v.name}")
                    except ConfigError as exc:
                        data = {"__error__": str(exc)}
                    data.setdefault("scenario", {})
                    if isinstance(data["scenario"], dict):
                        data["scenario"] = {**data["scenario"], "name": case,
                                            "runs": [{"label": v.name, **v.run}]}
                    out.append(Task(case=case, variant=v.name, base=base.name, draw=i, grid=gi, seed=seed,
                                    varied=varied, data=data, run={"label": v.name, **v.run},
                                    source=f"{spec.path} [{case}, variant {v.name}]",
                                    divergence_m=spec.divergence_m))
    return out


# --------------------------------------------------------------------------- the worker


_LOCAL = threading.local()
#: guidance laws kept per worker thread (a sweep that varies controller keys builds one per draw)
CACHE_SIZE = 16


class _LruCache(OrderedDict[Any, Any]):
    """A mapping that keeps the ``CACHE_SIZE`` most recently used entries."""

    def __getitem__(self, key: Any) -> Any:
        value = super().__getitem__(key)
        self.move_to_end(key)
        return value

    def get(self, key: Any, default: Any = None) -> Any:
        """The value (now most recent) or ``default``."""
        return self[key] if key in self else default

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > CACHE_SIZE:
            self.popitem(last=False)


def _cache() -> _LruCache:
    """This worker thread's guidance laws (built CasADi solvers), reused across runs."""
    c = getattr(_LOCAL, "cache", None)
    if c is None:
        c = _LOCAL.cache = _LruCache()
    return c


def run_task(task: Task) -> dict[str, Any]:
    """Fly one task in this process and return its row (never raises for a bad draw)."""
    from mavguide_sim.runner import run_config, summarize

    row: dict[str, Any] = {"case": task.case, "variant": task.variant, "base": task.base, "draw": task.draw,
                           "grid": task.grid, "seed": task.seed, **task.varied}
    t0 = time.perf_counter()
    try:
        if "__error__" in task.data:
            raise ConfigError(str(task.data["__error__"]))
        cfg = cfgmod.from_dict(task.data, source=task.source)
        run = cfg.scenario.runs[0]
        s = summarize(run_config(cfg, run, clock=time.perf_counter, cache=_cache()))
    except ConfigError as exc:
        row.update({"status": "config_error", "success": False, "collision": False, "diverged": False,
                    "reason": str(exc)})
        row["wall_s"] = time.perf_counter() - t0
        return row
    except Exception as exc:  # a run that raises is a result of the sweep, reported per row
        row.update({"status": "error", "success": False, "collision": False, "diverged": False,
                    "reason": f"{type(exc).__name__}: {exc}".splitlines()[0]})
        row["wall_s"] = time.perf_counter() - t0
        return row
    s.pop("label", None)
    worst = s.get("max_pos_err_second_half_m")
    diverged = not all(isinstance(s[k], int | float) and math.isfinite(s[k])
                       for k in ("rmse_pos_m", "final_pos_err_m", "max_pos_err_second_half_m"))
    diverged = diverged or (worst is not None and worst > task.divergence_m)
    collision = bool(s.get("entered_safety_region"))
    reasons = []
    if collision:
        reasons.append(f"collision: min clearance {s['min_obstacle_clearance_m']:.3f} m < 0")
    if diverged:
        reasons.append(f"diverged: max position error in the second half {worst:.3g} m "
                       f"> sweep.divergence_m = {task.divergence_m:g} m")
    row.update({"status": "ok", "success": not (collision or diverged), "collision": collision,
                "diverged": diverged, "reason": "; ".join(reasons), **s})
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = os.getpid()
    return row


def _worker_init() -> None:
    """Local pool workers leave Ctrl-C to the parent (which stops submitting and keeps results)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# --------------------------------------------------------------------------- execution


class Executor(Protocol):
    """Runs tasks somewhere; yields rows as they finish."""

    @property
    def workers(self) -> int:
        """How many tasks run at once."""
        ...

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Rows in completion order; on KeyboardInterrupt pending tasks are cancelled."""
        ...

    def close(self) -> None:
        """Release workers."""


class InlineExecutor:
    """Every task in this process, one after the other (``--workers 0``: debugging, tests)."""

    workers = 1

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Rows in task order."""
        for t in tasks:
            yield run_task(t)

    def close(self) -> None:
        """Nothing to release."""


class LocalExecutor:
    """A process pool of ``workers`` processes (spawned; each builds its solvers once)."""

    def __init__(self, workers: int) -> None:
        self._workers = workers
        self._pool = cf.ProcessPoolExecutor(max_workers=workers,
                                            mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_worker_init)

    @property
    def workers(self) -> int:
        """Worker processes."""
        return self._workers

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Submit everything, yield rows as they complete."""
        futs = [self._pool.submit(run_task, t) for t in tasks]
        try:
            for f in cf.as_completed(futs):
                yield f.result()
        except cf.process.BrokenProcessPool as exc:
            raise MavguideError(f"a worker process died ({exc}); the finished runs are kept: "
                                "rerun with --resume") from None
        except BaseException:
            for f in futs:
                f.cancel()
            raise

    def close(self) -> None:
        """Shut the pool down (cancels what has not started)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """A Dask distributed cluster at ``address`` (``dask scheduler``, ``dask worker`` started by the user)."""

    def __init__(self, address: str, *, timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise MavguideError("--scheduler needs Dask distributed: "
                                "pip install 'mavguide[cluster]'") from None
        try:
            self._client = Client(address, timeout=f"{timeout_s}s")
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
            raise MavguideError(f"cannot reach the Dask scheduler at {address!r}: {exc} "
                                "(expected tcp://HOST:PORT of a running `dask scheduler`)") from None
        self.address = address

    @property
    def workers(self) -> int:
        """Worker threads the scheduler knows of."""
        return int(sum(self._client.nthreads().values()))

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Submit everything (pure=False: every task runs), yield rows as they complete."""
        from distributed import as_completed

        futs = [self._client.submit(run_task, t, pure=False) for t in tasks]
        try:
            for f in as_completed(futs):
                yield f.result()
        except BaseException:
            self._client.cancel(futs)
            raise

    def close(self) -> None:
        """Disconnect (the cluster keeps running)."""
        self._client.close()


def usable_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def make_executor(workers: int | None, scheduler: str | None) -> Executor:
    """Dask with ``scheduler``, else a local pool of ``workers`` (default: usable cores; 0: inline)."""
    if scheduler:
        return DaskExecutor(scheduler)
    if workers == 0:
        return InlineExecutor()
    return LocalExecutor(workers or usable_cores())


class Progress:
    """A one-line progress bar with rate and ETA on ``stream`` (a line per 10 % if not a terminal)."""

    def __init__(self, total: int, done: int = 0, *, stream: Any = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.stream = stream or sys.stderr
        self._clock = clock
        self._t0 = clock()
        self._last = -1.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._next_pct = 10

    def line(self) -> str:
        """``[#####.....]  37/400 ( 9 %)  2.1 runs/s  ETA 2m53s``."""
        el = max(self._clock() - self._t0, 1e-9)
        rate = (self.done - self.start_done) / el
        left = self.total - self.done
        eta = f"{int(left / rate) // 60}m{int(left / rate) % 60:02d}s" if rate > 0 else "?"
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        return f"[{bar}] {self.done:>5}/{self.total} ({100 * frac:3.0f} %)  {rate:.2f} runs/s  ETA {eta}"

    def update(self, n: int = 1) -> None:
        """Count ``n`` finished runs and redraw (at most every 0.2 s)."""
        self.done += n
        now = self._clock()
        if self._tty:
            if now - self._last >= 0.2 or self.done == self.total:
                self._last = now
                self.stream.write("\r" + self.line())
                self.stream.flush()
        elif self.total and 100 * self.done >= self._next_pct * self.total:
            self._next_pct = 10 * (100 * self.done // self.total // 10 + 1)
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def finish(self) -> None:
        """End the line."""
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def read_rows(out: Path) -> list[dict[str, Any]]:
    """The rows of ``out/rows.jsonl`` (a half-written last line from a kill is ignored)."""
    p = out / "rows.jsonl"
    if not p.exists():
        return []
    rows = []
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def execute(tasks: Sequence[Task], executor: Executor, rows_path: Path, *, progress: Progress | None = None,
            on_row: Callable[[dict[str, Any]], None] | None = None) -> tuple[list[dict[str, Any]], bool]:
    """Run ``tasks``, appending each row to ``rows_path`` (JSON lines) as it finishes.

    ``on_row`` sees each row first (it may add columns).  Returns (new rows, interrupted).  Ctrl-C
    cancels what has not started and keeps every row already written.
    """
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    interrupted = False
    with rows_path.open("a") as fh:
        try:
            for row in executor.run(tasks):
                if on_row:
                    on_row(row)  # may add columns before the row is written
                fh.write(json.dumps(row, default=_json_default) + "\n")
                fh.flush()
                rows.append(row)
                if progress:
                    progress.update()
        except KeyboardInterrupt:
            interrupted = True
    if progress:
        progress.finish()
    return rows, interrupted


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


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


def _finite(vals: Iterable[Any]) -> np.ndarray:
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
        }
        for m in AGG_METRICS:
            a = _finite(r.get(m) for r in flew)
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

    head = ("| variant | runs | success | collision | diverged | error | RMSE median (m) | RMSE p5 "
            "| RMSE p95 | RMSE worst | max err p95 (m) | min clearance worst (m) | TV(u) p95 "
            "| fallback p95 |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in table:
        lines.append(
            f"| {r['variant']} | {r['runs']} | {f(r['success_rate'], '.1%')} "
            f"| {f(r['collision_rate'], '.1%')} "
            f"| {f(r['divergence_rate'], '.1%')} | {f(r['error_rate'], '.1%')} | {f(r['rmse_pos_m_median'])} "
            f"| {f(r['rmse_pos_m_p5'])} | {f(r['rmse_pos_m_p95'])} | {f(r['rmse_pos_m_worst'])} "
            f"| {f(r['max_pos_err_second_half_m_p95'])} | {f(r['min_obstacle_clearance_m_worst'])} "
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
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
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
        data = [_finite(r.get(m) for r in rows if r["variant"] == v and r.get("status") == "ok")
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
    xs = _finite(r.get(key) for r in rows)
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


# --------------------------------------------------------------------------- the command


def _prepare_out(out: Path, spec: SweepSpec, resume: bool) -> list[dict[str, Any]]:
    """Check ``out`` against the sweep (fingerprint); the rows already there when resuming."""
    meta = out / "sweep.json"
    rows = read_rows(out)
    if rows and not resume:
        raise MavguideError(f"{out} already holds {len(rows)} rows of a sweep: "
                            "use --resume, or another --out")
    if resume and meta.exists():
        old = json.loads(meta.read_text()).get("fingerprint")
        if old != spec.fingerprint:
            raise MavguideError(f"{out} holds another sweep (or the file or a base changed since): "
                                "use a new --out")
    out.mkdir(parents=True, exist_ok=True)
    meta.write_text(json.dumps({"fingerprint": spec.fingerprint, "file": spec.path,
                                "name": spec.name}) + "\n")
    return rows


def sweep(spec: SweepSpec, out: Path, executor: Executor, *, resume: bool = False, plots: bool = True,
          progress_stream: Any = None) -> tuple[dict[str, Any], bool]:
    """Run (or finish) a sweep into ``out``; returns (summary, interrupted)."""
    done = _prepare_out(out, spec, resume)
    tasks = tasks_of(spec)
    have = {(r["case"], r["variant"]) for r in done}
    todo = [t for t in tasks if (t.case, t.variant) not in have]
    prog = Progress(len(tasks), len(tasks) - len(todo), stream=progress_stream)
    keys = {(t.case, t.variant) for t in tasks}
    try:
        _, interrupted = execute(todo, executor, out / "rows.jsonl", progress=prog)
    except MavguideError:
        write_outputs(out, spec, [r for r in read_rows(out) if (r["case"], r["variant"]) in keys], tasks,
                      plots=False)
        raise
    rows = list({(r["case"], r["variant"]): r for r in reversed(read_rows(out))
                 if (r["case"], r["variant"]) in keys}.values())  # one row per run (the first kept)
    return write_outputs(out, spec, rows, tasks, plots=plots), interrupted


def main(argv: Sequence[str] | None = None) -> int:
    """``mavguide sweep FILE --out DIR [--workers N] [--scheduler tcp://HOST:PORT] [--resume]``."""
    ap = argparse.ArgumentParser(
        prog="mavguide sweep",
        description="Run a sweep file: many in-process scenario runs, local or on Dask.")
    ap.add_argument("file", help="the sweep TOML (see configs/sweeps/)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: usable cores; 0: in this process)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler, tcp://HOST:PORT (extra [cluster])")
    ap.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument("--draws", type=int, default=None, help="override sweep.draws (e.g. a quick look)")
    a = ap.parse_args(argv)
    if a.workers is not None and a.workers < 0:
        ap.error("--workers must be >= 0")
    spec = load_sweep(find_sweep(a.file), draws=a.draws)
    for w in spec.warnings:
        print(f"warning: {w}", file=sys.stderr)
    out = Path(a.out)
    executor = make_executor(a.workers, a.scheduler)
    where = (f"Dask at {a.scheduler} ({executor.workers} worker threads)" if a.scheduler
             else f"{executor.workers} local worker(s)" if a.workers != 0 else "this process")
    n = len(tasks_of(spec))
    print(f"sweep {spec.name}: {n} runs ({spec.draws} draws x {len(spec.bases)} base(s) x "
          f"{len(spec.variants)} variant(s)) on {where}", file=sys.stderr)
    t0 = time.monotonic()
    try:
        summary, interrupted = sweep(spec, out, executor, resume=a.resume, plots=not a.no_plots)
    finally:
        executor.close()
    print(format_aggregate(summary["aggregate"]))
    for note in summary["notes"]:
        print(f"note: {note}")
    print(f"{summary['runs']} runs in {out} ({time.monotonic() - t0:.1f} s); most influential varied key: "
          f"{summary['influential_key']} (Spearman ρ = {summary['spearman_rho']:+.2f}); "
          f"{len(summary['reproduction_configs'])} reproduction config(s) in {out}/draws/")
    if interrupted:
        print(f"interrupted: {summary['runs']} of {n} runs kept; finish with --resume", file=sys.stderr)
        return 130
    return 0


def find_sweep(name_or_path: str) -> Path:
    """A path, or the name of a shipped sweep (``configs/sweeps/NAME.toml``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return p
    import mavguide.configs

    cand = Path(mavguide.configs.__file__).resolve().parent / "sweeps" / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    raise MavguideError(f"no sweep file {name_or_path!r}")
