"""``mavguide bench --daemon-cpu`` (mavguide.app.bench_daemon): its cases are the shipped default
with the named keys changed, and its CPU quota really limits the process it holds."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mavguide.app.bench_daemon import CpuQuota, case_config_text, format_daemon_cpu
from mavguide.config import load, shipped_configs


def test_the_cases_are_the_shipped_default_with_their_keys(tmp_path: Path) -> None:
    base = load(shipped_configs() / "default.toml")
    c0 = base.controller
    shipped = (c0.dt_s, c0.horizon, base.horizon.n_max, base.service.telemetry_rate_hz)
    for case, want in {"50hz": (0.02, 50, 50, 100.0), "10hz": shipped}.items():
        path = tmp_path / f"{case}.toml"
        path.write_text(case_config_text(case, 12.5))
        c = load(path)
        assert (c.controller.dt_s, c.controller.horizon, c.horizon.n_max, c.service.telemetry_rate_hz) == want
        assert c.reference.duration_s == 12.5
        assert c.horizon.adaptive
        assert c.controller.solver == base.controller.solver
        assert c.model == base.model
        assert c.compensation == base.compensation


def test_the_rti_case_differs_from_the_50hz_case_in_its_solver_alone(tmp_path: Path) -> None:
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(case_config_text("50hz", 10.0))
    b.write_text(case_config_text("50hz-rti", 10.0))
    ca, cb = load(a), load(b)
    assert (ca.controller.solver, cb.controller.solver) == ("fastrti", "rti")
    assert dataclasses.replace(cb, controller=ca.controller, source=ca.source) == ca


def test_an_error_row_is_reported_not_raised() -> None:
    text = format_daemon_cpu([{"case": "50hz", "quota": 0.25, "error": "no CPU quota here (denied)"}])
    assert "no CPU quota here" in text


def _quota_or_skip() -> CpuQuota:
    try:
        return CpuQuota(0.25)
    except OSError as exc:
        pytest.skip(f"no writable CPU cgroup here: {exc}")


def test_the_quota_throttles_a_busy_process() -> None:
    q = _quota_or_skip()
    try:
        child = subprocess.run([sys.executable, "-c", "import time\nt = time.process_time()\n"
                                "while time.process_time() - t < 0.3: pass"],
                               preexec_fn=q.enter, timeout=60, check=True)
        assert child.returncode == 0
        stat = q.throttled()
        assert stat.get("nr_throttled", 0) > 0  # the kernel held it back: the limit is in force
        assert q.quota_us * 4 == q.period_us  # a quarter of a core, in periods of ≥ 4 ms
    finally:
        q.remove()
    assert not q.path.exists()
    assert os.getpid() > 0


def test_deadline_to_setpoint_counts_from_the_deadline_the_tick_row_names(tmp_path: Path) -> None:
    """A tick 3 ms late (its row's n, µs) that ended 5 ms after its start sent its setpoint 8 ms
    after its deadline; a tick without n (a daemon before it) counts from its start; a tick
    that sent nothing is not counted; rows are matched to ticks on guidance.csv's 0.1 ms times."""
    from mavguide.app.bench_daemon import deadline_to_setpoint_ms
    from mavguide.app.recorder import LoopEventLog

    ev = LoopEventLog(tmp_path / "loop_events.csv")
    t0 = 1_000_000
    ev.write("start", t0, 0, text='{"t0_us": 1000000}')
    for start, late, end in ((1_020_000, 3000, 1_025_000), (1_040_000, None, 1_046_000),
                             (1_060_000, 0, 1_061_000)):
        ev.write("tick", start, 0, n=late)
        ev.write("finish", end, 0)
    ev.close()
    rows = [{"t_wall_s": "0.0200", "u_x": "0.1"}, {"t_wall_s": "0.0400", "u_x": "0.1"},
            {"t_wall_s": "0.0600", "u_x": "nan"}]
    assert deadline_to_setpoint_ms(tmp_path, rows) == [8.0, 6.0]
