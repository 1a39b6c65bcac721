"""``solver = "fastrti"``: the compiled RTI step solves the same QP as ``rti`` (hpipm), flies the
same closed loop and reports a failed QP by its status (the step then flies h(x)).  That it falls
back to ``rti`` without a C compiler is ``test_fastrti_without_compiler.py``, outside this module's
skip (which is exactly the machine where it matters).

The reference solution is the existing ``rti`` path (CasADi sqpmethod + hpipm, an interior-point
method, accurate to ~1e-7 here): both take ONE Gauss–Newton step of the same NLP from the same
guess, and the QP is strictly convex, so its optimum is unique.  The tolerance 1e-5 on the inputs
is hpipm's accuracy with margin, not a fit to the new path's numbers.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mavguide import config
from mavguide.config import Config, ObstacleConfig, StabilityMode, from_dict
from mavguide.control import backstepping as bs
from mavguide.control import fastrti
from mavguide.control.guidance import Guidance
from mavguide.control.nmpc import Nmpc, Plan
from mavguide.control.reference import Reference, build_reference
from mavguide_sim.scenarios import run_config

pytestmark = pytest.mark.skipif(fastrti.compiler() is None, reason="no C compiler: fastrti is rti here")

CFG: Config = from_dict({"profile": "paper",  # the paper's weights and circle
                         "reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5],
                                       "z_cos_m": -2.0}})
REF: Reference = build_reference(CFG.reference)
C = CFG.controller
OBSTACLE = ObstacleConfig(shape="sphere", center_m=(0.45, 0.25, 1.2), safe_radius_m=0.25, weight=2000.0,
                          sharpness=60.0)
MODES: tuple[StabilityMode, ...] = ("discrete", "paper", "off")
U_TOL = 1e-5


def _pair(mode: StabilityMode, obstacles: tuple[ObstacleConfig, ...] = (),
          **ctrl: object) -> tuple[Nmpc, Nmpc]:
    c = dataclasses.replace(C, **ctrl)
    ref = Nmpc(CFG.model, dataclasses.replace(c, solver="rti"), REF, obstacles, stability=mode)
    new = Nmpc(CFG.model, dataclasses.replace(c, solver="fastrti"), REF, obstacles, stability=mode)
    return ref, new


def _states(k: int, seed: int, scale: float) -> list[tuple[float, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        t = float(rng.uniform(0.0, 40.0))
        xr, _ = REF.at(t)
        out.append((t, xr + rng.normal(0.0, scale, 8)))
    return out


def _ticks(nm: Nmpc, starts: list[tuple[float, np.ndarray]], n: int, ticks: int = 4) -> list[Plan]:
    """From each start a few warm-started ticks along the plan (the warm start and the shifted
    active set are exercised, not only cold solves)."""
    plans = []
    for t, x in starts:
        prev = None
        for k in range(ticks):
            p = nm.solve(x, t + k * C.dt_s, horizon=n, previous=prev)
            plans.append(p)
            prev = p
            x = p.x[1] if p.success else x
    return plans


@pytest.mark.parametrize("mode", MODES)
def test_same_qp_solution_as_rti(mode: StabilityMode) -> None:
    """Near the path and far from it (the box active over several stages, the row active)."""
    ref, new = _pair(mode)
    assert isinstance(new.built(12).fast, fastrti.FastRtiStep)
    for scale in (0.05, 0.8):
        starts = _states(6, 1, scale)
        a, b = _ticks(ref, starts, 12), _ticks(new, starts, 12)
        for pa, pb in zip(a, b, strict=True):
            assert pa.success, pa.status
            assert pb.status == "fastrti"
            assert pb.success
            np.testing.assert_allclose(pb.u, pa.u, rtol=0, atol=U_TOL)
            np.testing.assert_allclose(pb.x, pa.x, rtol=0, atol=U_TOL)
            assert pb.cost == pytest.approx(pa.cost, rel=1e-6, abs=1e-9)
        if scale > 0.5:  # the far starts really exercise the active set
            assert max(p.iterations for p in b) > 1
            assert any(np.any(np.abs(p.u) >= C.u_max - 1e-12) for p in b)


def test_same_qp_solution_with_obstacle_rate_weight_and_rk4() -> None:
    for kw in ({}, {"r_rate_diag": (5.0, 5.0, 5.0, 1.0)}, {"integrator": "rk4"}):
        ref, new = _pair("paper", (OBSTACLE,), **kw)
        starts = [*_states(4, 2, 0.3), (0.0, np.array([0.4, 0.2, 1.15, 0, 0, 0, 0, 0.0]))]
        for pa, pb in zip(_ticks(ref, starts, 9, 3), _ticks(new, starts, 9, 3), strict=True):
            assert pa.success, (kw, pa.status)
            assert pb.status == "fastrti", (kw, pb.status)
            np.testing.assert_allclose(pb.u, pa.u, rtol=0, atol=U_TOL, err_msg=str(kw))


def test_paper_slack_when_h_is_unreachable() -> None:
    """Far off the path h(x) leaves the box and (7e) cannot be met: the L1 slack takes the
    violation, the same slack and inputs as rti's."""
    ref, new = _pair("paper")
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(40):
        t = float(rng.uniform(0.0, 40.0))
        xr, _ = REF.at(t)
        x = xr + np.concatenate([rng.uniform(-6, 6, 3), [rng.uniform(-3, 3)], rng.uniform(-3, 3, 4)])
        pa, pb = ref.solve(x, t), new.solve(x, t)
        assert pa.success
        assert pb.success
        assert pb.status == "fastrti"
        np.testing.assert_allclose(pb.u0, pa.u0, rtol=0, atol=U_TOL)
        assert pb.slack == pytest.approx(pa.slack, rel=1e-5, abs=1e-7)
        found += pa.slack > 1e-3
    assert found, "no start with an active slack: the test would be vacuous"


@pytest.mark.parametrize("mode", ["discrete", "paper"])
def test_closed_loop_same_as_rti(mode: StabilityMode) -> None:
    """120 ticks of the circle from rest (saturated start) through the one loop: the same
    commands as rti."""
    traces = []
    for solver in ("rti", "fastrti"):
        c = dataclasses.replace(CFG, controller=dataclasses.replace(C, solver=solver, horizon=20),
                                truth=dataclasses.replace(CFG.truth, gusts=(), noise=config.NoiseSpec()))
        traces.append(run_config(c, config.RunConfig(label=solver, horizon=20, stability=mode), 12.0))
    a, b = traces
    assert not np.any(a.fallback)
    assert not np.any(b.fallback)
    assert set(b.status) == {"fastrti"}
    np.testing.assert_allclose(b.command, a.command, rtol=0, atol=U_TOL)


def test_failed_qp_is_reported_by_status_and_h_flies() -> None:
    """A real failure of the real solver: with an active-set cap of one iteration the QP of a
    start far off the path (the box switching at later stages) does not converge; the QP says so
    (``qp_max_iter``), and the guidance step flies h(x) saturated."""
    cfg = dataclasses.replace(CFG, controller=dataclasses.replace(C, solver="fastrti", fastrti_max_iter=1,
                                                                  fastrti_retry_rti=False))
    g = Guidance(cfg)
    x = np.array([1.5, -1.0, 0.5, 2.0, 0.8, -0.5, 0.3, 0.5])
    r = g.step(x, 3.0, horizon=20)
    assert r.diag.fallback
    assert r.plan is None
    assert r.diag.status == "qp_max_iter"
    xr, acc = g.reference.at(3.0)
    np.testing.assert_array_equal(r.command, bs.saturate(bs.h(x, xr, acc, CFG.model, C.alpha1, C.alpha2),
                                                         C.u_max))
    # the same tick with the default cap converges (so the failure above is the cap's)
    cap = dataclasses.replace(cfg.controller, fastrti_max_iter=100)
    ok = Guidance(dataclasses.replace(cfg, controller=cap))
    assert ok.step(x, 3.0, horizon=20).diag.status == "fastrti"


def test_unsettled_active_set_is_solved_by_rti_when_allowed() -> None:
    """The same unsettled QP with ``fastrti_retry_rti`` (the default): that tick is solved by rti
    (status ``rti``), not flown by h(x); the next ticks are fastrti's again."""
    cfg = dataclasses.replace(CFG, controller=dataclasses.replace(C, solver="fastrti", fastrti_max_iter=1))
    g = Guidance(cfg)
    x = np.array([1.5, -1.0, 0.5, 2.0, 0.8, -0.5, 0.3, 0.5])
    r = g.step(x, 3.0, horizon=20)
    assert not r.diag.fallback
    assert r.diag.status == "rti"
    ref = Guidance(dataclasses.replace(CFG, controller=dataclasses.replace(C, solver="rti")))
    np.testing.assert_allclose(r.command, ref.step(x, 3.0, horizon=20).command, rtol=0, atol=1e-12)
    xr, _ = g.reference.at(3.1)
    assert g.step(xr, 3.1, horizon=20).diag.status == "fastrti"  # near the path one pass settles


def test_non_finite_data_reaching_the_qp_is_a_status() -> None:
    """NaN obstacle centres (parameters of the linearisation) reach the compiled QP: it refuses
    them (``qp_nonfinite``) instead of returning a plan."""
    _, new = _pair("discrete", (OBSTACLE,))
    t = 2.0
    xr, _ = REF.at(t)
    p = new.solve(xr, t, obstacle_centers_m=[np.nan, 0.0, 1.0])
    assert not p.success
    assert p.status == "qp_nonfinite"
    assert np.all(np.isnan(p.u))
    assert new.solve(xr, t).status == "fastrti"  # and the next good tick solves (cold start)


def test_working_set_warm_start() -> None:
    """Re-solving the same tick starts from the converged active set: one Riccati pass."""
    _, new = _pair("discrete")
    t = 1.0
    xr, _ = REF.at(t)
    x = xr + np.array([1.0, -1.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0])
    first = new.solve(x, t, horizon=15)
    step = new.built(15).fast
    assert first.iterations > 1
    assert np.any(step.working_set[:-1] != 0)
    again = new.solve(x, t, horizon=15)
    assert again.iterations == 1
    np.testing.assert_allclose(again.u, first.u, rtol=0, atol=1e-12)


def test_one_library_for_every_horizon(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The horizon is a run-time argument: one compiled library (one file in the cache) serves
    every N, and each N gives rti's solution."""
    monkeypatch.setenv("MAVGUIDE_CACHE_DIR", str(tmp_path))
    _, new = _pair("off")
    steps = [new.built(n).fast for n in (1, 2, 7, 33)]
    assert all(isinstance(s, fastrti.FastRtiStep) for s in steps)
    assert len({id(s.lib) for s in steps}) == 1
    assert len(list((tmp_path / "fastrti").glob("*.so"))) == 1
    t = 4.0
    xr, _ = REF.at(t)
    ref = Nmpc(CFG.model, C, REF, (), stability="off")
    for n in (1, 2, 33):
        np.testing.assert_allclose(new.solve(xr + 0.1, t, horizon=n).u, ref.solve(xr + 0.1, t, horizon=n).u,
                                   rtol=0, atol=U_TOL)


@pytest.mark.parametrize("mode", MODES)
def test_diagnostics_and_certificate_same_as_rti(mode: StabilityMode) -> None:
    """The certificate (and, in "discrete", the projection of û₀ toward sat h) is computed inside
    the compiled call: the step's diagnostics are the ones rti's Python path gives."""
    cfgs = [dataclasses.replace(CFG, controller=dataclasses.replace(C, solver=s)) for s in ("rti", "fastrti")]
    ga, gb = (Guidance(c, stability=mode) for c in cfgs)
    projected = 0
    for t, x in _states(12, 5, 0.4):
        ra, rb = ga.step(x, t, horizon=10), gb.step(x, t, horizon=10)
        assert not ra.diag.fallback
        assert rb.diag.status == "fastrti"
        np.testing.assert_allclose(rb.command, ra.command, rtol=0, atol=U_TOL)
        da, db = ra.diag, rb.diag
        for f in ("lyapunov", "lyapunov_rate", "contraction", "certificate_bound", "certificate_v1",
                  "certificate_scale"):
            va, vb = getattr(da, f), getattr(db, f)
            assert (np.isnan(va) and np.isnan(vb)) or vb == pytest.approx(va, rel=1e-5, abs=1e-7), f
        assert db.certificate_holds == da.certificate_holds
        projected += bool(da.certificate_scale < 1.0)
    if mode == "discrete":
        assert projected, "no start where the certificate projects: the test would not cover it"


def test_bench_runs_fastrti_rows_with_repeats(tmp_path: Path) -> None:
    """`mavguide bench` with the new rows and interleaved repeats writes one median row per
    (solver, N), each from two repeats, with the same tracking as rti."""
    import json

    from mavguide.app.bench import main

    out = tmp_path / "b.json"
    rc = main(["--steps", "30", "--horizons", "7", "--solvers", "rti,fastrti,fastrti-paper",
               "--repeats", "2", "--acados", "off", "--json", str(out)])
    assert rc == 0
    runs = {r["solver"]: r for r in json.loads(out.read_text())["runs"]}
    assert set(runs) == {"rti", "fastrti", "fastrti-paper"}
    assert all(r["repeats"] == 2 and len(r["per_repeat"]) == 2 for r in runs.values())
    assert runs["fastrti"]["failed_steps"] == 0
    assert runs["fastrti"]["rmse_pos_m"] == pytest.approx(runs["rti"]["rmse_pos_m"], rel=1e-4)


def test_daemon_benchmark_config(tmp_path: Path) -> None:
    """The config `mavguide bench --daemon` flies: the circle at δ = 0.05 s with Algorithm 1 up to 50."""
    from mavguide.app.bench import daemon_config_text
    from mavguide.config import load

    path = tmp_path / "daemon.toml"
    path.write_text(daemon_config_text("fastrti"))
    c = load(path)
    assert c.controller.dt_s == 0.05
    assert c.controller.solver == "fastrti"
    assert c.horizon.adaptive
    assert c.horizon.n_max == 50
    assert c.reference.origin == "engage"
    assert c.reference.path == "circle"
