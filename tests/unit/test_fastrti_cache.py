"""fastrti's compile cache (issue 17 item 8): keyed by compiler and machine, failures remembered
with the compiler's errors shown once, libraries pruned, the QP's C a shipped file, and the rti
solver of fastrti's retry built before any tick needs it."""

from __future__ import annotations

import dataclasses
import logging
import os
import stat
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from mavguide.config import from_dict
from mavguide.control import fastrti, fastrti_qp
from mavguide.control.nmpc import Nmpc
from mavguide.control.reference import build_reference

pytestmark = pytest.mark.skipif(fastrti.compiler() is None, reason="no C compiler: fastrti is rti here")

CFG = from_dict({"reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5]}})
REF = build_reference(CFG.reference)


@pytest.fixture(autouse=True)
def _fresh_process_state(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Each test as a new process: its own cache folder, nothing loaded, failed or warned yet."""
    monkeypatch.setenv("MAVGUIDE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(fastrti, "_LIBS", {})
    monkeypatch.setattr(fastrti, "_FAILED", {}, raising=False)
    monkeypatch.setattr(fastrti, "_WARNED", set(), raising=False)
    monkeypatch.setattr(fastrti, "_TOOLCHAINS", {}, raising=False)


def _nmpc(**ctrl: object) -> Nmpc:
    c = dataclasses.replace(CFG.controller, solver="fastrti", **ctrl)
    return Nmpc(CFG.model, c, REF, (), stability="discrete")


def _fake_cc(tmp_path: Path, stderr: str) -> tuple[Path, Path]:
    """A compiler that answers -dumpmachine / -dumpversion and fails every compile with
    ``stderr``, counting its compile runs in a file."""
    runs = tmp_path / "runs"
    cc = tmp_path / "badcc"
    cc.write_text("#!/bin/sh\n"
                  'case "$1" in -dumpmachine) echo x86_64-test-linux; exit 0;;\n'
                  '  -dumpversion) echo 1.0; exit 0;; esac\n'
                  f'echo run >> "{runs}"\n'
                  f"printf '%s\\n' '{stderr}' >&2\n"
                  "exit 1\n")
    cc.chmod(cc.stat().st_mode | stat.S_IEXEC)
    return cc, runs


def test_a_failed_build_runs_the_compiler_once_and_says_why_once(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cc, runs = _fake_cc(tmp_path, "fr.c:12:3: error: unknown type name casadi_real")
    monkeypatch.setenv("CC", str(cc))
    caplog.set_level(logging.WARNING, logger="mavguide.control.fastrti")
    nm = _nmpc()
    for n in (3, 7, 12, 20):  # every horizon Algorithm 1 may pick
        assert not hasattr(nm.built(n).fast, "solve_plan")  # rti flies
    assert runs.read_text().count("run") == 1  # the failure is remembered: one compiler run
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "fastrti not used" in warnings[0]
    assert "fr.c:12:3: error: unknown type name casadi_real" in warnings[0]  # the compiler's own words
    logs = list((tmp_path / "cache" / "fastrti").glob("fr_*.log"))
    assert len(logs) == 1
    assert "unknown type name" in logs[0].read_text()
    xr, _ = REF.at(1.0)
    assert nm.solve(xr, 1.0, horizon=7).status == "rti"


def test_no_compiler_is_one_warning_naming_it(monkeypatch: pytest.MonkeyPatch,
                                               caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    caplog.set_level(logging.WARNING, logger="mavguide.control.fastrti")
    for _ in range(2):  # two NMPCs, several horizons each
        nm = _nmpc()
        for n in (5, 9):
            nm.built(n)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == ["fastrti not used, rti flies the same problem instead: "
                        "$CC = '/nonexistent/cc' is not an executable"]


def test_the_key_names_the_compiler_and_the_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    cc = fastrti.compiler()
    assert cc is not None
    src = "int f(void) { return 1; }\n"
    here = fastrti.cache_key(src, cc)
    assert fastrti.cache_key(src, cc) == here  # stable
    assert fastrti.cache_key(src + " ", cc) != here
    monkeypatch.setattr(fastrti, "_TOOLCHAINS", {}, raising=False)
    monkeypatch.setattr(fastrti.platform, "machine", lambda: "aarch64")
    assert fastrti.cache_key(src, cc) != here  # another machine sharing the cache folder
    monkeypatch.setattr(fastrti, "_TOOLCHAINS", {cc: "another gcc"})
    assert fastrti.cache_key(src, cc) != here  # another compiler


def test_a_cached_library_that_does_not_load_is_built_again(tmp_path: Path,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    """A file of the right name that is not a library of this machine (a cache folder shared over
    NFS with an older scheme, a truncated write): rebuilt, and fastrti flies."""
    nm = _nmpc()
    src = fastrti.generate_source(nm, lambda q: q[0:1])
    assert src is not None
    folder = tmp_path / "cache" / "fastrti"
    folder.mkdir(parents=True)
    import hashlib
    cc = fastrti.compiler()
    assert cc is not None
    for name in (fastrti.cache_key(src[0], cc),  # this scheme's name, and the old (source + flags) one
                 hashlib.sha256((src[0] + "\0" + " ".join(fastrti.FLAGS)).encode()).hexdigest()[:24]):
        (folder / f"fr_{name}.so").write_bytes(b"\x7fELF garbage from another machine")
    caplog.set_level(logging.WARNING, logger="mavguide.control.fastrti")
    lib = fastrti._compile(src[0])
    assert lib is not None
    assert any("compiling it again" in r.getMessage() for r in caplog.records)


def test_the_cache_keeps_the_most_recently_used_libraries(tmp_path: Path) -> None:
    folder = tmp_path / "cache" / "fastrti"
    folder.mkdir(parents=True)
    now = time.time()
    for k in range(fastrti.CACHE_MAX_LIBS + 8):  # old libraries, e.g. one per weight set of a tune
        f = folder / f"fr_{k:024x}.so"
        f.write_bytes(b"x" * 1000)
        f.with_suffix(".log").write_text("log")
        os.utime(f, (now - 1000 + k, now - 1000 + k))
    nm = _nmpc()
    assert hasattr(nm.built(7).fast, "solve_plan")  # compiles one more, then prunes
    libs = sorted(folder.glob("fr_*.so"))
    assert len(libs) == fastrti.CACHE_MAX_LIBS
    kept_old = {int(f.stem[3:], 16) for f in libs if f.stat().st_size == 1000}
    assert kept_old == set(range(9, fastrti.CACHE_MAX_LIBS + 8))  # the newest ones stay
    assert len(list(folder.glob("fr_*.log"))) == len(kept_old)
    # a size cap as well
    removed = fastrti.prune_cache(folder, max_bytes=5000)
    assert len(list(folder.glob("fr_*.so"))) <= 6
    assert removed


def test_the_qp_is_a_shipped_c_file() -> None:
    """Compilers and linters see the QP's C: a .c file of the package, not a Python string."""
    c_file = resources.files("mavguide.control").joinpath("fastrti_qp.c")
    text = c_file.read_text()
    assert "#include <math.h>" in text
    assert fastrti_qp.SOURCE == text
    py = Path(fastrti_qp.__file__).read_text()
    assert "#include" not in py
    assert len(py.splitlines()) < 80


def test_the_retry_solver_is_built_before_the_tick_that_needs_it() -> None:
    """fastrti_max_iter = 1 makes the active set unsettled far from the path: that tick is solved
    by rti, whose solver prebuild made: the tick builds nothing."""
    nm = _nmpc(fastrti_max_iter=1)
    assert nm.prebuild(20) == 2  # the compiled step and the rti solver of its retry
    builds = nm.builds
    x = np.array([1.5, -1.0, 0.5, 2.0, 0.8, -0.5, 0.3, 0.5])
    plan = nm.solve(x, 3.0, horizon=20)
    assert plan.status == "rti"
    assert nm.builds == builds  # nothing built inside the tick
    assert nm.prebuild(20) == 0


def test_the_daemon_prebuilds_the_retry_solvers() -> None:
    """The service's prebuild (the worker, before guidance) builds every horizon's retry solver."""
    from mavguide.app.service import ServiceOptions, _Service

    cfg = from_dict({"reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5]},
                     "controller": {"solver": "fastrti", "horizon": 6},
                     "horizon": {"adaptive": True, "n_min": 5, "n_max": 7}})
    svc = _Service(cfg, ServiceOptions(listen=("127.0.0.1", 0)), None, time.monotonic, None)
    try:
        assert svc.prebuild() == 3
        cache = svc.controller.nmpc._cache  # type: ignore[attr-defined]
        assert sorted(cache) == [-7, -6, -5, 5, 6, 7]
    finally:
        svc.executor.shutdown(wait=False)


def test_the_cheaper_qp_gives_the_plain_qps_numbers_bit_for_bit() -> None:
    """fastrti_qp.c compiles its dense kernels (Cholesky, stage-0 QP, Riccati) with GCC's loop
    unrolling, and an active-set iteration's Riccati pass starts at the last stage whose working
    set changed.  Neither changes an operation or its order, so every tick of a recorded progress
    flight past a sphere (9 states, 5 inputs, the rate's box, the obstacle term; some ticks take
    several active-set iterations) comes out of the plain QP (no pragma, a full pass every
    iteration) with exactly the same iterate, cost, certificate, working set and iteration count."""
    from mavguide.control.guidance import Guidance
    from mavguide.control.progress import ProgressClock
    from mavguide_sim.vehicle import TruthVehicle

    cfg = from_dict({
        "controller": {"solver": "fastrti", "horizon": 20},
        "horizon": {"adaptive": False},
        "reference": {"path": "line", "start_m": [0.0, 0.0, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.3,
                      "duration_s": 12.0, "timing": "progress"},
        "obstacles": [{"shape": "sphere", "center_m": [1.2, 0.0, 1.0], "safe_radius_m": 0.3, "weight": 2000.0,
                       "sharpness": 20.0}],
        "truth": {"gain_factor": 1.3, "initial_state": [0.0, 0.02, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]},
    })
    g = Guidance(cfg)
    assert g.nmpc is not None
    step = g.nmpc.built(20).fast
    assert isinstance(step, fastrti.FastRtiStep)
    src = g.nmpc._fastrti_src[0]  # type: ignore[attr-defined]
    pragma = '#pragma GCC optimize("unroll-loops")'
    assert src.count(pragma) == 1
    restart = ("        top = 0;\n", "                    if (i > top) top = i;\n")
    assert all(src.count(r) == 1 for r in restart)
    plain_src = src.replace(pragma, "").replace(restart[0], "        top = n - 1;\n").replace(restart[1], "")
    plain_lib = fastrti._compile(plain_src)
    assert plain_lib is not None
    assert plain_lib is not step.lib
    plain = fastrti.FastRtiStep(plain_lib, 20, g.nmpc.n_params, cfg.controller.dt_s, step.layout,
                                step._n_extras, step._certified, rate_max=step.rate_max)
    solve = step._solve
    ticks: list[tuple[int, int]] = []

    def both() -> None:  # the tick's C call, then the same call on the plain library
        inp, ws, t_last, qp = step._in.copy(), step._ws.copy(), step._t_last, step.qp
        solve()
        plain._in[:], plain._ws[:], plain._t_last, plain.qp = inp, ws, t_last, qp
        plain._solve()
        assert plain.qp == step.qp
        np.testing.assert_array_equal(plain._out, step._out)  # NaN (no projection) equals NaN
        np.testing.assert_array_equal(plain._ws, step._ws)
        ticks.append((step.qp[1], int(np.sum(step._ws[:-1] != 0))))

    step._solve = both  # type: ignore[method-assign]
    veh = TruthVehicle(cfg.truth.params(cfg.model), cfg.truth.initial_state, substeps=10)
    pc = ProgressClock("progress", cfg.reference.duration_s)
    plan = None
    dt = cfg.controller.dt_s
    for k in range(60):
        t = k * dt
        res = g.step(veh.measure(), pc.tau(t), plan, rate_prev=pc.rate)
        plan = res.plan
        pc.set_rate(t, res.rate)
        veh.step(res.command, dt)
    assert len(ticks) == 60
    assert max(i for i, _ in ticks) > 1  # the active set changed within some tick
    assert max(a for _, a in ticks) > 0  # inputs at their bounds
