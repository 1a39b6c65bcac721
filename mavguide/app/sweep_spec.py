"""The sweep file of ``mavguide sweep``: validation, dotted config keys, distributions, the tasks.

The format is described in :mod:`mavguide.app.sweep`.  Pure: files are read, nothing runs here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavguide import config as cfgmod
from mavguide.app.sweep_obstacles import ObstacleDraw, parse_obstacles
from mavguide.config import Config, RunConfig
from mavguide.errors import ConfigError, MavguideError

__all__ = [
    "Base", "Distribution", "SweepSpec", "Task", "Variant", "apply_values", "check_keys", "expect_table",
    "fail", "find_sweep", "load_sweep", "parse_key", "tasks_of",
]

DISTS = ("uniform", "normal", "log-uniform", "choice")
_KEY_SEG = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


def fail(file: str, key: str, msg: str) -> Any:
    raise ConfigError(f"{file}: key '{key}': {msg}")


# --------------------------------------------------------------------------- dotted keys


def parse_key(key: str) -> list[tuple[str, int | None]]:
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
    for name, idx in parse_key(key):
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
    segs = parse_key(key)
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
    fixed: tuple[tuple[str, Any], ...] = ()      # [sweep.set]: the same value in every draw
    obstacles: ObstacleDraw | None = None        # [sweep.obstacles]: drawn beside the reference
    converged_m: float | None = None             # final position error below this: converged

    @property
    def varied_keys(self) -> list[str]:
        """Grid keys, random keys, then the drawn obstacles' columns."""
        extra = ["obstacles.placed"] if self.obstacles is not None else []
        return [k for k, _ in self.grid] + [d.key for d in self.random] + extra


def _resolve_base(name: str, sweep_path: Path) -> Path:
    from mavguide.config import find_config

    p = Path(name)
    if p.suffix == ".toml" and not p.is_absolute():
        cand = sweep_path.parent / p
        if cand.exists():
            return cand
    return find_config(name)


def expect_table(v: Any, file: str, key: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        fail(file, key, f"expected a table, got {type(v).__name__}")
    return v


def check_keys(t: Mapping[str, Any], allowed: Sequence[str], file: str, prefix: str) -> None:
    for k in t:
        if k not in allowed:
            fail(file, f"{prefix}.{k}", f"unknown key; allowed keys here: {', '.join(allowed)}")


def _number(v: Any, file: str, key: str, *, positive: bool = False) -> Any:
    vals = v if isinstance(v, list) else [v]
    bad = [x for x in vals if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)]
    if not vals or bad:
        fail(file, key, f"expected a finite number or an array of them, got {v!r}")
    if positive and any(x <= 0 for x in vals):
        fail(file, key, f"value {v!r} out of range; allowed: > 0")
    return v


def _distribution(key: str, spec: Any, file: str, bases: Sequence[Base]) -> Distribution:
    where = f"sweep.random.{key}"
    t = expect_table(spec, file, where)
    dist = str(t.get("dist"))
    if dist not in DISTS:
        fail(file, f"{where}.dist", f"value {dist!r} not allowed; allowed: {', '.join(map(repr, DISTS))}")
    need = {"uniform": ("low", "high"), "normal": ("mean", "std"), "log-uniform": ("low", "high"),
            "choice": ("values",)}[dist]
    check_keys(t, ("dist", "scale", *need), file, where)
    for k in need:
        if k not in t:
            fail(file, f"{where}.{k}", "required key is missing")
    if dist == "choice":
        if not isinstance(t["values"], list) or not t["values"]:
            fail(file, f"{where}.values", "expected a non-empty array of values")
        if "scale" in t:
            fail(file, f"{where}.scale", "not allowed with dist = 'choice'")
        return Distribution(key, dist, {"values": t["values"]})
    params = {k: _number(t[k], file, f"{where}.{k}", positive=(dist == "log-uniform" or k == "std"))
              for k in need}
    lens = {len(v) for v in params.values() if isinstance(v, list)}
    if len(lens) > 1:
        fail(file, where, f"per-axis arrays of different lengths {sorted(lens)}")
    a, b = params.get("low"), params.get("high")
    if a is not None and b is not None and np.any(np.asarray(a, float) > np.asarray(b, float)):
        fail(file, f"{where}.low", f"low {a!r} must be <= high {b!r}")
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
            fail(file, f"{where}.scale", f"{sk!r} is not a numeric config key of {bases[0].name}")
        scale = tuple(float(x) for x in sv) if isinstance(sv, list) else (float(typing.cast(float, sv)),)
    size = 0
    if isinstance(current, list) or (scale is not None and len(scale) > 1) or lens:
        size = lens.pop() if lens else (len(scale) if scale is not None and len(scale) > 1
                                        else len(current) if isinstance(current, list) else 0)
        if size == 0:
            fail(file, where, f"cannot tell the array length of {key!r}: give per-axis arrays or a scale")
    if scale is not None and len(scale) not in (1, size or 1):
        fail(file, f"{where}.scale", f"{t['scale']!r} has {len(scale)} elements, the key {size or 1}")
    if scale is not None and len(scale) == 1 and size:
        scale = scale * size
    return Distribution(key, dist, params, size, scale)


def _fingerprint(data: Mapping[str, Any], bases: Sequence[Base]) -> str:
    """A hash of the sweep file and its bases without ``sweep.draws`` and ``[tune]``: draw i is the
    same draw whatever the count, so a resumed sweep may grow or shrink."""
    sweep_t = {k: v for k, v in data.get("sweep", {}).items() if k != "draws"}
    h = hashlib.sha256(json.dumps(sweep_t, sort_keys=True, default=str).encode())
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
    check_keys(data, ("sweep", "tune"), file, "<top>")
    sw = expect_table(data.get("sweep"), file, "sweep")
    check_keys(sw, ("name", "base", "bases", "draws", "seed", "duration_s", "divergence_m", "converged_m",
                     "set", "grid", "random", "obstacles", "variants"), file, "sweep")
    if ("base" in sw) == ("bases" in sw):
        fail(file, "sweep.bases",
              "give exactly one of sweep.base (a name or path) or sweep.bases (an array)")
    names = [sw["base"]] if "base" in sw else sw["bases"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        fail(file, "sweep.bases", f"expected a non-empty array of scenario names or paths, got {names!r}")
    bases = []
    for i, n in enumerate(names):
        try:
            bp = _resolve_base(n, p)
            raw = tomllib.loads(bp.read_text())
        except MavguideError as exc:
            fail(file, f"sweep.bases[{i}]", str(exc))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            fail(file, f"sweep.bases[{i}]", f"cannot read {n!r}: {exc}")
        bases.append(Base(name=Path(n).stem, path=str(bp), data=raw,
                          cfg=cfgmod.from_dict(raw, source=str(bp))))
    if len({b.name for b in bases}) != len(bases):
        fail(file, "sweep.bases", "two bases have the same name")

    def integer(key: str, default: int, lo: int, hi: int) -> int:
        v = sw.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            fail(file, f"sweep.{key}", f"expected an integer, got {v!r}; allowed: >= {lo} and <= {hi}")
        return int(v)

    def positive(key: str, default: float | None) -> float | None:
        v = sw.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            fail(file, f"sweep.{key}", f"expected a number, got {v!r}; allowed: > 0")
        return float(v)

    if draws is not None:
        sw = {**sw, "draws": draws}
        data = {**data, "sweep": sw}
    draws = integer("draws", 1, 1, 1_000_000)
    seed = integer("seed", 0, 0, 2**32 - 1)
    duration = positive("duration_s", None)
    divergence = positive("divergence_m", 2.0)
    converged = positive("converged_m", None)
    name = sw.get("name", p.stem)
    if not isinstance(name, str):
        fail(file, "sweep.name", f"expected a string, got {name!r}")
    grid_t = expect_table(sw.get("grid", {}), file, "sweep.grid")
    grid = []
    for k, vals in grid_t.items():
        if not isinstance(vals, list) or not vals:
            fail(file, f"sweep.grid.{k}", f"expected a non-empty array of values, got {vals!r}")
        grid.append((k, tuple(vals)))
    rand_t = expect_table(sw.get("random", {}), file, "sweep.random")
    for k in rand_t:
        if k in grid_t:
            fail(file, f"sweep.random.{k}", "also in sweep.grid: vary a key in one of them")
    set_t = expect_table(sw.get("set", {}), file, "sweep.set")
    for k in set_t:
        if k in grid_t or k in rand_t:
            fail(file, f"sweep.set.{k}", "also varied in sweep.grid or sweep.random: fix it or vary it")
    obstacles = (parse_obstacles(expect_table(sw["obstacles"], file, "sweep.obstacles"), file)
                 if "obstacles" in sw else None)
    random = [_distribution(k, v, file, bases) for k, v in rand_t.items()]
    vlist = sw.get("variants", [{"name": "nmpc"}])
    if not isinstance(vlist, list) or not vlist:
        fail(file, "sweep.variants", "expected a non-empty array of tables [[sweep.variants]]")
    variants = []
    run_fields = {f.name for f in dataclasses.fields(RunConfig)} - {"label"}
    for i, v in enumerate(vlist):
        where = f"sweep.variants[{i}]"
        t = expect_table(v, file, where)
        check_keys(t, ("name", "run", "set"), file, where)
        vn = t.get("name")
        if not isinstance(vn, str) or not vn:
            fail(file, f"{where}.name", "required: a non-empty string")
        assert isinstance(vn, str)
        run = dict(expect_table(t.get("run", {}), file, f"{where}.run"))
        for k in run:
            if k not in run_fields:
                fail(file, f"{where}.run.{k}",
                      f"unknown key; allowed keys here: {', '.join(sorted(run_fields))}")
        variants.append(Variant(vn, run, dict(expect_table(t.get("set", {}), file, f"{where}.set"))))
    if len({v.name for v in variants}) != len(variants):
        fail(file, "sweep.variants", "two variants have the same name")
    for key in [*set_t, *[k for k, _ in grid], *[d.key for d in random],
                *[k for v in variants for k in v.overrides]]:
        try:
            parse_key(key)
        except ValueError as exc:
            fail(file, key, str(exc))
    tune = dict(expect_table(data.get("tune", {}), file, "tune"))
    spec = SweepSpec(path=file, name=name, bases=tuple(bases), draws=draws, seed=seed, duration_s=duration,
                     divergence_m=divergence or 2.0, grid=tuple(grid), random=tuple(random),
                     variants=tuple(variants), tune=tune, warnings=(), fingerprint=_fingerprint(data, bases),
                     fixed=tuple(set_t.items()), obstacles=obstacles, converged_m=converged)
    return dataclasses.replace(spec, warnings=tuple(_validate(spec)))


def _validate(spec: SweepSpec) -> list[str]:
    """Apply every grid value, every choice and the central value of every other distribution to
    every base with the config's own checks (a ConfigError names the key).  A draw outside a key's
    range (a normal's tail) is reported in its row; a variant that does not build is a warning (its
    rows report it), not an error of the file."""
    warnings = []
    rand = {**dict(spec.fixed),
            **{d.key: d.value(0) if d.dist == "choice" else d.central() for d in spec.random}}
    for base in spec.bases:
        probes: list[dict[str, Any]] = [{k: vals[0] for k, vals in spec.grid}]
        for k, vals in spec.grid:
            probes += [{k: v} for v in vals[1:]]
        for d in spec.random:
            if d.dist == "choice":
                probes += [{d.key: d.value(i)} for i in range(1, len(d.params["values"]))]
        for probe in probes:
            where = "sweep.set/sweep.grid/sweep.random"
            values = {**rand, **probe}
            data = apply_values(base, values, {}, spec.duration_s, spec.path, where)
            cfg = cfgmod.from_dict(data, source=f"{spec.path} ({base.name}, {where})")
            if spec.obstacles is not None:  # the drawn obstacles must make a valid config too
                most = dataclasses.replace(spec.obstacles, count=(spec.obstacles.count[1],) * 2)
                _, drawn = draw_obstacles(most, data, cfg, np.random.default_rng(0))
                data = apply_values(base, {**values, "obstacles": drawn}, {}, spec.duration_s, spec.path,
                                    "sweep.obstacles")
                cfgmod.from_dict(data, source=f"{spec.path} ({base.name}, sweep.obstacles)")
        for v in spec.variants:
            try:
                run_config_of(v)
                data = apply_values(base, rand, v.overrides, spec.duration_s, spec.path,
                              f"sweep.variants '{v.name}'")
                cfg = cfgmod.from_dict(data, source=f"{spec.path} ({base.name}, variant {v.name})")
            except ConfigError as exc:
                warnings.append(f"variant {v.name!r} does not build on {base.name}: {exc}")
                continue
            if cfg.virtual.solve_time == "measured" and v.run.get("controller") != "lbsc":
                warnings.append(f"variant {v.name!r} on {base.name}: virtual.solve_time = 'measured' times "
                                "the solves on the wall clock: its rows depend on the machine's load (not "
                                "reproducible)")
    return warnings


def apply_values(base: Base, values: Mapping[str, Any], overrides: Mapping[str, Any],
                 duration_s: float | None,
           file: str, where: str) -> dict[str, Any]:
    data = json.loads(json.dumps(base.data))  # a deep copy of plain TOML data
    for key, value in [*values.items(), *overrides.items()]:
        try:
            set_value(data, base.cfg, key, json.loads(json.dumps(value)))
        except KeyError:
            fail(file, key, f"({where}) not a config key of {base.name} (or an index out of range)")
    if duration_s is not None:
        data.setdefault("reference", {})["duration_s"] = duration_s
    return data


def draw_obstacles(od: ObstacleDraw, data: Mapping[str, Any], cfg: Config, rng: np.random.Generator
                   ) -> tuple[int, list[Any]]:
    """(requested count, the draw's whole ``obstacles`` array: the config's own then the drawn ones
    beside ``cfg``'s reference over its duration)."""
    from mavguide.control.reference import build_reference

    requested, placed = od.draw(build_reference(cfg.reference), cfg.reference.duration_s, rng)
    own = data.get("obstacles", [])
    return requested, [*(own if isinstance(own, list) else []), *placed]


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
    converged_m: float | None = None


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
                values = {**dict(spec.fixed), **gvals, **{d.key: d.value(drawn[d.key]) for d in spec.random}}
                seed = draw_seed(spec.seed, i)
                if "truth.seed" not in values:
                    values["truth.seed"] = seed
                varied: dict[str, Any] = {}
                for k, v in gvals.items():
                    varied.update(_flat(k, v))
                for d in spec.random:
                    varied.update(_flat(d.key, drawn[d.key]))
                error = None
                if spec.obstacles is not None:  # on the draw's reference, the same for every variant
                    try:
                        d0 = apply_values(base, values, {}, spec.duration_s, spec.path, "sweep.obstacles")
                        c0 = cfgmod.from_dict(d0, source=f"{spec.path} [{case}]")
                        rng_ob = np.random.default_rng([spec.seed, i, 2])
                        req, obs = draw_obstacles(spec.obstacles, d0, c0, rng_ob)
                        values["obstacles"] = obs
                        varied.update({"obstacles.requested": req,
                                       "obstacles.placed": len(obs) - len(d0.get("obstacles", []))})
                    except MavguideError as exc:
                        error = str(exc)
                for v in variants or spec.variants:
                    try:
                        if error is not None:
                            raise ConfigError(error)
                        data = apply_values(base, values, v.overrides, spec.duration_s, spec.path,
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
                                    divergence_m=spec.divergence_m, converged_m=spec.converged_m))
    return out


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
