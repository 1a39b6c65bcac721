"""Obstacles drawn beside the reference: the ``[sweep.obstacles]`` table of a sweep file.

Per draw (the same for every variant, seeded with (seed, draw, 2) so the other varied keys keep
their values) a count is drawn from ``count``, then each obstacle stands beside a point of the
draw's reference: at a reference time drawn from ``along_s`` the centre is put ``side_m`` (drawn)
to the left or right of the path (perpendicular to its heading ψ_r, at the point's height), with a
safety radius r_s drawn from ``safe_radius_m``.  A placement is kept only if the *whole*
reference over the run stays at least ``margin_m`` outside its r_s (so the reference itself is
safe: a closed path that comes back, or a figure-8's other lobe, does not run through it), and,
with ``end_clear_s`` > 0, the reference's last ``end_clear_s`` seconds stay ``end_clear_m`` from
its centre (convergence is judged at the end; a penalty there would hold the vehicle off the
path).  A path without room keeps fewer obstacles (up to :data:`TRIES` placements are tried);
the row records ``obstacles.requested`` and ``obstacles.placed``, the draw's config (and so
``draws/ID.toml``) holds every placed obstacle as an ``[[obstacles]]`` entry after the base's own.

Distances are 3-D for spheres and horizontal for cylinders (ENU, m).  Pure: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mavguide.control.reference import Reference
from mavguide.errors import ConfigError

__all__ = ["KEYS", "STEP_S", "TRIES", "ObstacleDraw", "parse_obstacles"]

KEYS = ("count", "side_m", "safe_radius_m", "along_s", "margin_m", "end_clear_s", "end_clear_m", "shape",
        "weight", "sharpness")
TRIES = 200     # placements tried per draw before keeping fewer obstacles
STEP_S = 0.05   # the reference is checked every STEP_S seconds of reference time (s)
MAX_COUNT = 20


def _fail(file: str, key: str, msg: str) -> Any:
    raise ConfigError(f"{file}: key 'sweep.obstacles.{key}': {msg}")


@dataclass(frozen=True, slots=True)
class ObstacleDraw:
    """A validated ``[sweep.obstacles]`` table (ranges are inclusive ``(low, high)`` pairs)."""

    count: tuple[int, int]
    side_m: tuple[float, float]
    safe_radius_m: tuple[float, float]
    along_s: tuple[float, float] | None  # None: the whole run
    margin_m: float = 0.1
    end_clear_s: float = 0.0
    end_clear_m: float = 0.0
    shape: str = "sphere"
    weight: float | None = None
    sharpness: float | None = None
    file: str = "<sweep>"

    def draw(self, reference: Reference, duration_s: float, rng: np.random.Generator
             ) -> tuple[int, list[dict[str, Any]]]:
        """(requested count, the placed obstacles as ``[[obstacles]]`` tables) for one draw.

        ``reference`` is the draw's path, ``duration_s`` (s) its run length.  Raises
        :class:`ConfigError` (file, key, allowed range) if ``along_s`` reaches past the run.
        """
        lo, hi = self.along_s if self.along_s is not None else (0.0, duration_s)
        if hi > duration_s + 1e-9:
            _fail(self.file, "along_s", f"high {hi:g} s is past the end of the run ({duration_s:g} s: "
                  "reference.duration_s or sweep.duration_s); allowed: <= the run's duration")
        n = int(rng.integers(self.count[0], self.count[1] + 1))
        ts = np.linspace(0.0, duration_s, max(math.ceil(duration_s / STEP_S), 1) + 1)
        path, _ = reference.sample(ts)
        tail = path[ts >= duration_s - self.end_clear_s - 1e-9] if self.end_clear_s > 0.0 else path[:0]
        horizontal = self.shape == "cylinder"
        placed: list[dict[str, Any]] = []
        for _ in range(TRIES):
            if len(placed) >= n:
                break
            t = float(rng.uniform(lo, hi))
            side = float(rng.choice([-1.0, 1.0])) * float(rng.uniform(*self.side_m))
            r_s = float(rng.uniform(*self.safe_radius_m))
            p, _ = reference.at(t)
            centre = np.array([p[0] - side * math.sin(p[3]), p[1] + side * math.cos(p[3]), p[2]])
            if _min_distance(path, centre, horizontal) < r_s + self.margin_m:
                continue  # another part of the path runs through it: the reference would not be safe
            if tail.size and _min_distance(tail, centre, horizontal) < self.end_clear_m:
                continue  # too close to the final stretch, where convergence is judged
            ob: dict[str, Any] = {"shape": self.shape, "center_m": [float(v) for v in centre],
                                  "safe_radius_m": r_s}
            if self.weight is not None:
                ob["weight"] = self.weight
            if self.sharpness is not None:
                ob["sharpness"] = self.sharpness
            placed.append(ob)
        return n, placed


def _min_distance(path: np.ndarray, centre: np.ndarray, horizontal: bool) -> float:
    d = path[:, 0:3] - centre
    if horizontal:
        d = d[:, 0:2]
    return float(np.min(np.linalg.norm(d, axis=1)))


def _pair(t: Mapping[str, Any], key: str, file: str, default: tuple[float, float] | None, *, lo: float,
          strict: bool, integer: bool = False) -> tuple[Any, Any] | None:
    """A number or ``[low, high]`` (low <= high), each >= lo (> lo if ``strict``)."""
    if key not in t:
        return default
    v = t[key]
    vals = v if isinstance(v, list) else [v]
    kind = "an integer" if integer else "a number"
    ok = len(vals) in (1, 2) and all(
        not isinstance(x, bool) and (isinstance(x, int) if integer else isinstance(x, int | float))
        and math.isfinite(x) for x in vals)
    if not ok:
        _fail(file, key, f"expected {kind} or [low, high], got {v!r}")
    bound = f"> {lo:g}" if strict else f">= {lo:g}"
    if any((x <= lo) if strict else (x < lo) for x in vals):
        _fail(file, key, f"value {v!r} out of range; allowed: {bound}")
    a, b = vals[0], vals[-1]
    if a > b:
        _fail(file, key, f"low {a!r} must be <= high {b!r}")
    return (int(a), int(b)) if integer else (float(a), float(b))


def _number(t: Mapping[str, Any], key: str, file: str, default: float | None, *, lo: float, strict: bool
            ) -> float | None:
    if key not in t:
        return default
    v = t[key]
    bound = f"> {lo:g}" if strict else f">= {lo:g}"
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or (
            v <= lo if strict else v < lo):
        _fail(file, key, f"expected a number, got {v!r}; allowed: {bound}")
    return float(v)


def parse_obstacles(t: Mapping[str, Any], file: str) -> ObstacleDraw:
    """Validate a ``[sweep.obstacles]`` table; errors name the file, the key and the allowed range."""
    for k in t:
        if k not in KEYS:
            raise ConfigError(f"{file}: key 'sweep.obstacles.{k}': unknown key; allowed keys here: "
                              + ", ".join(KEYS))
    if "count" not in t:
        _fail(file, "count", "required key is missing (an integer or [min, max])")
    count = _pair(t, "count", file, None, lo=0, strict=False, integer=True)
    assert count is not None
    if count[1] > MAX_COUNT:
        _fail(file, "count", f"value {t['count']!r} out of range; allowed: >= 0 and <= {MAX_COUNT}")
    side = _pair(t, "side_m", file, None, lo=0.0, strict=True)
    if side is None:
        _fail(file, "side_m", "required key is missing (the centre's distance beside the path, m: "
              "a number or [low, high])")
    assert side is not None
    r_s = _pair(t, "safe_radius_m", file, (0.25, 0.25), lo=0.0, strict=True)
    assert r_s is not None
    if r_s[1] > 100.0:
        _fail(file, "safe_radius_m", f"value {t['safe_radius_m']!r} out of range; allowed: > 0 and <= 100")
    along = _pair(t, "along_s", file, None, lo=0.0, strict=False)
    margin = _number(t, "margin_m", file, 0.1, lo=0.0, strict=False)
    end_s = _number(t, "end_clear_s", file, 0.0, lo=0.0, strict=False)
    end_m = _number(t, "end_clear_m", file, 0.0, lo=0.0, strict=False)
    assert margin is not None
    assert end_s is not None
    assert end_m is not None
    if side[0] < r_s[1] + margin:
        _fail(file, "side_m", f"low {side[0]:g} m must be >= safe_radius_m high {r_s[1]:g} m + margin_m "
              f"{margin:g} m: an obstacle beside the path would reach over the reference")
    shape = t.get("shape", "sphere")
    if shape not in ("sphere", "cylinder"):
        _fail(file, "shape", f"value {shape!r} not allowed; allowed: 'sphere', 'cylinder'")
    return ObstacleDraw(count=count, side_m=side, safe_radius_m=r_s, along_s=along, margin_m=margin,
                        end_clear_s=end_s, end_clear_m=end_m, shape=str(shape),
                        weight=_number(t, "weight", file, None, lo=0.0, strict=False),
                        sharpness=_number(t, "sharpness", file, None, lo=0.0, strict=True), file=file)
