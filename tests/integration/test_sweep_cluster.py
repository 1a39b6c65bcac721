"""mavguide sweep end to end: the CLI on a local process pool and on a real Dask cluster (a scheduler
and two worker processes on loopback, started here), and an interrupted sweep resumed."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from mavguide.app.sweep import TIMING_KEYS, read_rows

SMALL = """
[sweep]
name = "small"
bases = ["circle", "obstacle"]
draws = 2
seed = 7
duration_s = 3.0
[sweep.random]
"truth.gain_factor" = { dist = "uniform", low = 0.6, high = 1.4 }
"truth.tau_s" = { dist = "uniform", low = 0.6, high = 1.4, scale = "model.tau_s" }
"truth.noise.pos_m" = { dist = "log-uniform", low = 0.001, high = 0.02 }
"truth.gusts" = { dist = "choice", values = [
  [], [{ axis = "y", start_s = 1.0, duration_s = 1.0, peak_m_s = 0.3 }]] }
[[sweep.variants]]
name = "NMPC"
[[sweep.variants]]
name = "LBSC"
run = { controller = "lbsc" }
"""


def _mavguide(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mavguide", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


def _comparable(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["case"], r["variant"]): {k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows}


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``dask scheduler`` and two ``dask worker`` processes (one thread each) on 127.0.0.1."""
    pytest.importorskip("distributed")
    from distributed import Client

    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(sched_file)],
        stdout=subprocess.DEVNULL, stderr=(d / "scheduler.log").open("wb"))]
    try:
        deadline = time.monotonic() + 60.0
        while not sched_file.exists() or not sched_file.read_text().strip():
            assert procs[0].poll() is None, (d / "scheduler.log").read_text()
            assert time.monotonic() < deadline, "the Dask scheduler did not start"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--name", f"w{i}", "--local-directory", str(d / f"w{i}")],
                stdout=subprocess.DEVNULL, stderr=(d / f"worker{i}.log").open("wb")))
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)


def test_local_pool_and_dask_cluster_give_identical_rows(tmp_path: Path, dask_cluster: str) -> None:
    sweep = tmp_path / "small.toml"
    sweep.write_text(SMALL)
    local = _mavguide("sweep", str(sweep), "--out", str(tmp_path / "local"), "--workers", "2", "--no-plots")
    assert local.returncode == 0, local.stderr
    assert "2 local worker(s)" in local.stderr
    remote = _mavguide("sweep", str(sweep), "--out", str(tmp_path / "dask"), "--scheduler", dask_cluster,
                       "--no-plots")
    assert remote.returncode == 0, remote.stderr
    assert "Dask at" in remote.stderr
    a, b = read_rows(tmp_path / "local"), read_rows(tmp_path / "dask")
    assert len(a) == len(b) == 2 * 2 * 2
    assert _comparable(a) == _comparable(b)
    assert all(r["status"] == "ok" for r in a)
    assert len({r["worker"] for r in b}) == 2  # both Dask worker processes (up before it) flew runs
    # (not asserted for the local pool: its processes start with the sweep, and on a loaded machine
    # the first one up may fly all 8 short runs before the second is; "2 local worker(s)" is above)
    # the other outputs: one CSV line and one Parquet row per run, the aggregate per variant
    import pyarrow.parquet as pq

    assert len((tmp_path / "dask" / "rows.csv").read_text().splitlines()) == 1 + 8
    assert pq.read_table(tmp_path / "dask" / "rows.parquet").num_rows == 8
    agg = json.loads((tmp_path / "dask" / "summary.json").read_text())["aggregate"]
    assert [r["variant"] for r in agg] == ["NMPC", "LBSC"]
    assert "| NMPC | 4 |" in remote.stdout


def test_tune_on_the_dask_cluster_runs_the_same_trials_as_in_process(tmp_path: Path,
                                                                     dask_cluster: str) -> None:
    sweep = tmp_path / "tune.toml"
    sweep.write_text("""
[sweep]
base = "circle"
draws = 2
seed = 1
duration_s = 3.0
[sweep.random]
"truth.gain_factor" = { dist = "uniform", low = 0.8, high = 1.2 }
[tune]
trials = 3
[tune.params]
"controller.alpha1" = { low = 0.1, high = 2.0, log = true }
""")
    remote = _mavguide("tune", str(sweep), "--out", str(tmp_path / "dask"), "--scheduler", dask_cluster)
    assert remote.returncode == 0, remote.stderr
    local = _mavguide("tune", str(sweep), "--out", str(tmp_path / "local"), "--workers", "0")
    assert local.returncode == 0, local.stderr

    def trials(d: str) -> list[dict[str, str]]:
        with (tmp_path / d / "trials.csv").open() as fh:
            return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(fh)]

    assert trials("dask") == trials("local")
    assert len(trials("dask")) == 3
    best = [(tmp_path / d / "best-circle.toml").read_text() for d in ("dask", "local")]
    assert best[0] == best[1]


DRAWS = 16


def _long_sweep(tmp_path: Path) -> tuple[Path, Path]:
    """(sweep file, out dir): DRAWS draws of a 3 s circle with a random gain error, long enough for
    a signal to land mid-sweep."""
    sweep = tmp_path / "long.toml"
    sweep.write_text(f"""
[sweep]
base = "circle"
draws = {DRAWS}
seed = 3
duration_s = 3.0
[sweep.random]
"truth.gain_factor" = {{ dist = "uniform", low = 0.7, high = 1.3 }}
""")
    return sweep, tmp_path / "out"


def _start_sweep(sweep: Path, out: Path, *, workers: int) -> subprocess.Popen[str]:
    """``python -m mavguide sweep`` of ``sweep`` into ``out`` on ``workers`` local workers, piped."""
    return subprocess.Popen([sys.executable, "-m", "mavguide", "sweep", str(sweep), "--out", str(out),
                             "--workers", str(workers), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_interrupted_sweep_keeps_its_rows_and_resumes(tmp_path: Path) -> None:
    """Ctrl-C after the third row: the rows so far are kept, a plain re-run refuses, ``--resume``
    flies only the rest, and the result equals an uninterrupted sweep (16 draws of 3 s: enough
    left after the third row for the signal to land mid-sweep; with 8, now that a run costs about
    0.6 s, an uninterrupted sweep finished before the signal once, in a two-worker suite; 20 of
    6 s cost 139 s loaded)."""
    sweep, out = _long_sweep(tmp_path)
    p = _start_sweep(sweep, out, workers=1)
    try:
        deadline = time.monotonic() + 60.0
        while len(read_rows(out)) < 3:
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    assert "interrupted" in stderr
    kept = read_rows(out)
    assert 3 <= len(kept) < DRAWS
    assert (out / "rows.csv").exists()  # the outputs of what finished are written
    again = _mavguide("sweep", str(sweep), "--out", str(out), "--workers", "1", "--no-plots")
    assert again.returncode == 2
    assert "--resume" in again.stderr
    resumed = _mavguide("sweep", str(sweep), "--out", str(out), "--workers", "1", "--no-plots", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    rows = read_rows(out)
    assert len(rows) == DRAWS  # each run exactly once
    assert {r["case"] for r in rows} == {f"circle-d{i:04d}" for i in range(DRAWS)}
    assert rows[: len(kept)] == kept  # what finished before Ctrl-C was not redone
    # the resumed sweep equals an uninterrupted one (two of its draws, in this process)
    from mavguide.app import sweep as sw

    spec = sw.load_sweep(sweep)
    ends = (0, DRAWS - 1)
    fresh = list(sw.InlineExecutor().run([t for t in sw.tasks_of(spec) if t.draw in ends]))
    assert _comparable(fresh) == {k: v for k, v in _comparable(rows).items()
                                  if k[0] in {f"circle-d{i:04d}" for i in ends}}


def _children(pid: int) -> set[int]:
    """The live processes whose parent is ``pid`` (from /proc)."""
    out: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def test_sigterm_stops_a_sweep_and_its_workers(tmp_path: Path) -> None:
    """A SIGTERM (a job manager's, ``timeout``'s) takes the Ctrl-C path: the rows so far are kept,
    the sweep says it was interrupted, and the pool's worker processes end with it (before, the
    parent died alone and its two workers flew on, orphaned)."""
    sweep, out = _long_sweep(tmp_path)
    p = _start_sweep(sweep, out, workers=2)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 90.0
        while len(read_rows(out)) < 2:
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        workers = _children(p.pid)
        assert len(workers) >= 2  # the pool's two (and multiprocessing's resource tracker)
        p.send_signal(signal.SIGTERM)
        _, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    assert "interrupted" in stderr
    kept = read_rows(out)
    assert 2 <= len(kept) < DRAWS
    deadline = time.monotonic() + 30.0  # a hang guard: the workers finish the flight they are in
    while {w for w in workers if Path(f"/proc/{w}").exists()} and time.monotonic() < deadline:
        time.sleep(0.1)
    left = {w for w in workers if Path(f"/proc/{w}").exists()
            and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"}
    assert not left, f"worker processes left running after the SIGTERM: {sorted(left)}"
