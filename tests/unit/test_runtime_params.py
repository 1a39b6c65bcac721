"""Run-time parameters of the built problem (Q, R, R_Δ, λ, k, v_t): a value changed between ticks
gives exactly the plan of a problem rebuilt with that value, and nothing is rebuilt.

"Exactly": the rebuilt problem is the same code evaluated on the same numbers (the values are
inputs of the CasADi Function / the compiled step, not constants folded into it), so the plans
are compared bit for bit, for ``rti`` (CasADi sqpmethod + hpipm) and ``fastrti`` (compiled C).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from mavguide.config import Config, ObstacleConfig, from_dict
from mavguide.control import fastrti
from mavguide.control.guidance import Guidance
from mavguide.control.nmpc import Nmpc, Plan
from mavguide.control.reference import build_reference
from mavguide.control.runtime import RuntimeParams
from tests.unit.test_loop import Bench, config

CFG: Config = from_dict({
    "reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5], "z_cos_m": -2.0},
    "obstacles": [{"shape": "sphere", "center_m": [0.45, 0.25, 1.2], "safe_radius_m": 0.25,
                   "weight": 2000.0, "sharpness": 60.0},
                  {"shape": "cylinder", "center_m": [-0.5, 0.1, 0.0], "safe_radius_m": 0.2,
                   "weight": 500.0, "sharpness": 20.0}],
})
SOLVERS = ["rti", pytest.param("fastrti", marks=pytest.mark.skipif(
    fastrti.compiler() is None, reason="no C compiler: fastrti is rti here"))]

# one change of each run-time parameter: (config section, key, new value)
CHANGES: list[tuple[str, str, Any]] = [
    ("controller", "q_diag", (50.0, 2e3, 400.0, 10.0, 5.0, 300.0, 1.0, 20.0)),
    ("controller", "r_diag", (8.0, 0.5, 3.0, 20.0)),
    ("controller", "r_rate_diag", (5.0, 5.0, 5.0, 1.0)),
    ("obstacles", "weight", (150.0, 9000.0)),
    ("obstacles", "sharpness", (5.0, 90.0)),
    ("reference", "speed", 0.9),
]


def _changed(cfg: Config, section: str, key: str, value: Any) -> Config:
    if section == "obstacles":
        obs = tuple(dataclasses.replace(ob, **{key: v}) for ob, v in zip(cfg.obstacles, value, strict=True))
        return dataclasses.replace(cfg, obstacles=obs)
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **{key: value})})


def _nmpc(cfg: Config, solver: str, stability: Any = None) -> Nmpc:
    return Nmpc(cfg.model, dataclasses.replace(cfg.controller, solver=solver), build_reference(cfg.reference),
                cfg.obstacles, stability=stability)


def _ticks(nm: Nmpc, params: RuntimeParams | None, n: int = 12, ticks: int = 5) -> list[Plan]:
    """Warm-started ticks from a few starts near and far from the path (active box, obstacles)."""
    rng = np.random.default_rng(7)
    ref = build_reference(CFG.reference)  # the same starts for every problem compared
    plans = []
    for _ in range(4):
        t = float(rng.uniform(0.0, 30.0))
        x = ref.at(t)[0] + rng.normal(0.0, 0.4, 8)
        prev = None
        for k in range(ticks):
            p = nm.solve(x, t + k * 0.1, horizon=n, previous=prev, params=params)
            plans.append(p)
            prev = p
            x = p.x[1] if p.success else x
    return plans


def _same(a: list[Plan], b: list[Plan]) -> None:
    for pa, pb in zip(a, b, strict=True):
        assert pa.status == pb.status
        assert pa.success
        np.testing.assert_array_equal(pa.u, pb.u)
        np.testing.assert_array_equal(pa.x, pb.x)
        assert pa.cost == pb.cost


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("stability", ["discrete", "paper"])
@pytest.mark.parametrize(("section", "key", "value"), CHANGES, ids=[f"{s}.{k}" for s, k, _ in CHANGES])
def test_changed_value_plans_as_a_rebuild_without_rebuilding(solver: str, stability: Any, section: str,
                                                             key: str, value: Any) -> None:
    tuned = _nmpc(CFG, solver, stability)
    base = _ticks(tuned, None)  # builds N = 12 once
    builds = tuned.builds
    changed_cfg = _changed(CFG, section, key, value)
    params = RuntimeParams.from_config(changed_cfg)
    assert params != tuned.default_params
    after = _ticks(tuned, params)
    assert tuned.builds == builds == 1  # the change built nothing
    rebuilt = _nmpc(changed_cfg, solver, stability)
    _same(after, _ticks(rebuilt, None))
    # the change is not a no-op: the plans move
    assert max(float(np.max(np.abs(a.u - b.u))) for a, b in zip(base, after, strict=True)) > 1e-3
    if solver == "fastrti":
        step = tuned.built(12).fast
        assert isinstance(step, fastrti.FastRtiStep)
        # no value is baked into the C: the rebuilt problem's source (and library) is the same one
        assert tuned._fastrti_src[0] == rebuilt._fastrti_src[0]  # type: ignore[attr-defined]
        assert rebuilt.built(12).fast.lib is step.lib


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_value_at_once_and_back(solver: str) -> None:
    """All changes together, then the configured values again: the first plans come back."""
    nm = _nmpc(CFG, solver)
    first = _ticks(nm, None)
    cfg = CFG
    for section, key, value in CHANGES:
        cfg = _changed(cfg, section, key, value)
    _same(_ticks(nm, RuntimeParams.from_config(cfg)), _ticks(_nmpc(cfg, solver), None))
    _same(_ticks(nm, nm.default_params), first)
    assert nm.builds == 1


def test_speed_change_keeps_the_reference_position_continuous() -> None:
    """v_t changed at reference time t_c: θ(t_c), so the reference position, is the same before
    and after; the reference speed scales by v'/v; later the path is followed at v'."""
    ref = build_reference(CFG.reference)
    p0 = RuntimeParams.from_config(CFG)
    t_c = 7.3
    p1 = p0.with_speed(3.0 * p0.speed, t_c)
    a, _ = ref.at(t_c, timing=p0.timing())
    b, _ = ref.at(t_c, timing=p1.timing())
    np.testing.assert_allclose(b[0:3], a[0:3], rtol=0, atol=1e-12)
    assert b[4] == pytest.approx(3.0 * a[4], rel=1e-12)  # u_r, the path speed
    assert p1.theta(t_c + 2.0) == pytest.approx(p0.theta(t_c) + 3.0 * p0.speed * 2.0, rel=1e-12)
    # before the engage (no reference time) the phase stays
    assert p0.with_speed(1.0, float("nan")).phase == 0.0


def test_guidance_fallback_and_diagnostics_follow_the_parameters() -> None:
    """h(x) (the fallback and the LBSC) flies the tuned timing law; the certificate's σ uses the
    tuned λ, k (an obstacle tuned to λ = 0 no longer counts)."""
    g = Guidance(CFG, controller="lbsc")
    x = np.array([0.4, 0.2, 1.15, 0.0, 0.0, 0.0, 0.0, 0.0])
    fast = RuntimeParams.from_config(_changed(CFG, "reference", "speed", 0.9))
    h_fast = g.fallback(x, 2.0, params=fast).command
    np.testing.assert_array_equal(h_fast, Guidance(_changed(CFG, "reference", "speed", 0.9),
                                                   controller="lbsc").fallback(x, 2.0).command)
    assert not np.array_equal(h_fast, g.fallback(x, 2.0).command)
    off = RuntimeParams.from_config(_changed(CFG, "obstacles", "weight", (0.0, 0.0)))
    near = g.fallback(x, 2.0).diag.certificate_bound
    assert g.fallback(x, 2.0, params=off).diag.certificate_bound < near  # σ = 0: no allowance near it


def test_obstacles_count_must_match() -> None:
    g = Guidance(CFG)
    with pytest.raises(ValueError, match="obstacles"):
        g.step(np.zeros(8), 0.0, params=RuntimeParams.of(CFG.controller, (), CFG.reference.speed))


def test_zero_weight_obstacle_is_skipped_in_the_params_too() -> None:
    """An obstacle configured with λ = 0 is not in the problem; its entries are dropped from p."""
    obs = (*CFG.obstacles, ObstacleConfig(center_m=(9.0, 9.0, 9.0), weight=0.0))
    cfg = dataclasses.replace(CFG, obstacles=obs)
    nm = _nmpc(cfg, "rti")
    assert len(nm.obstacles) == 2
    _same(_ticks(nm, None, ticks=2), _ticks(_nmpc(CFG, "rti"), None, ticks=2))


def test_loop_applies_a_change_from_the_next_tick_without_a_rebuild() -> None:
    """The daemon's loop on a virtual clock: a change between ticks goes into the next job (the
    tick in progress keeps its own), the worker builds nothing, and the logged reference stays
    continuous across a speed change."""
    b = Bench(config(horizon={"adaptive": False}))  # one N: a build per new N is not the point here
    b.engage()
    jobs = []
    recs = []
    for _ in range(5):
        _msgs, end, job = b.step()
        jobs.append(job)
        recs.append(end.record)
    builds = b.worker.nmpc.builds if b.worker.nmpc else 0
    t_ref = b.loop.reference_time_s(b.t)
    new = b.loop.params.with_speed(2.0 * b.loop.params.speed, t_ref)
    new = dataclasses.replace(new, q_diag=(2e3,) * 4 + (10.0,) * 4)
    b.loop.set_params(new, b.t)
    for _ in range(5):
        _msgs, end, job = b.step()
        jobs.append(job)
        recs.append(end.record)
    assert all(j is not None for j in jobs)
    assert all(j.params == RuntimeParams.from_config(b.cfg) for j in jobs[:5] if j is not None)
    assert all(j.params is new for j in jobs[5:] if j is not None)
    assert (b.worker.nmpc.builds if b.worker.nmpc else 0) == builds
    # the logged reference moves on smoothly: no step bigger than the faster path speed allows
    xr = np.array([r.x_ref[0:3] for r in recs if r is not None])
    steps = np.linalg.norm(np.diff(xr, axis=0), axis=1)
    v_max = 2.0 * b.cfg.reference.speed * max(b.cfg.reference.radius_m)
    assert np.all(steps <= v_max * 0.1 * 1.05)
    with pytest.raises(ValueError, match="obstacle"):
        b.loop.set_params(dataclasses.replace(new, obstacle_weight=(1.0,), obstacle_sharpness=(1.0,)), b.t)


def test_rate_weights_scheduled_on_the_path_speed() -> None:
    """controller.rate_speed_m_s: R_Δ's x, y weights times (v_s / v)^p, clipped to [1, max], v the
    configured path's mean speed; the loop's job, the worker's guidance and the NMPC's defaults all
    carry the scheduled weights, and unset it is r_rate_diag as configured."""
    def cfg(speed: float, **ctrl: Any) -> Config:
        return from_dict({"reference": {"path": "circle", "center_m": [0.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                                        "speed": speed},
                          "controller": {"r_rate_diag": [50.0, 50.0, 500.0, 500.0], **ctrl}})

    sched = {"rate_speed_m_s": 0.6, "rate_speed_exponent": 1.0, "rate_speed_max_factor": 2.5}
    slow, mid, fast = cfg(0.2, **sched), cfg(0.4, **sched), cfg(0.8, **sched)
    # 0.2 m/s: 3x, capped at 2.5x; 0.4 m/s: 0.6 / 0.4
    assert RuntimeParams.from_config(slow).r_rate_diag == pytest.approx((125.0, 125.0, 500.0, 500.0))
    assert RuntimeParams.from_config(mid).r_rate_diag == pytest.approx((75.0, 75.0, 500.0, 500.0))
    assert RuntimeParams.from_config(fast).r_rate_diag == (50.0, 50.0, 500.0, 500.0)  # faster: as configured
    assert RuntimeParams.from_config(cfg(0.2)).r_rate_diag == (50.0, 50.0, 500.0, 500.0)  # unset
    up = {**sched, "rate_speed_m_s": 0.4, "rate_speed_exponent": -1.0}  # heavier above 0.4 m/s
    assert RuntimeParams.from_config(cfg(0.8, **up)).r_rate_diag == pytest.approx((100.0, 100.0, 500, 500))
    assert RuntimeParams.from_config(cfg(0.2, **up)).r_rate_diag == (50.0, 50.0, 500.0, 500.0)
    g = Guidance(mid)
    assert g.default_params == RuntimeParams.from_config(mid)
    assert g.nmpc is not None
    assert g.nmpc.default_params.r_rate_diag == pytest.approx((75.0, 75.0, 500.0, 500.0))
    b = Bench(config(reference={"speed": 0.2}, controller={"r_rate_diag": [50.0, 50.0, 500.0, 500.0],
                                                          **sched}))
    assert b.loop.params.r_rate_diag[0] > 50.0
    assert b.loop.params == RuntimeParams.from_config(b.cfg)
