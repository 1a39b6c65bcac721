"""A normal (non-editable) install works: build the wheel, install it in a fresh venv, and run
the README's commands from a directory outside the checkout.

The fresh venv gets the wheel only (``--no-deps``); its dependencies (casadi, numpy, pymavlink,
matplotlib) come from the test environment's site-packages through a ``.pth`` line, so no
download is needed. The editable install of the test environment is *not* visible there: a
``.pth`` line adds a directory, and ``.pth`` files inside an added directory are not processed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """(venv bin directory) of a fresh venv with only the built wheel of this checkout installed."""
    tmp = tmp_path_factory.mktemp("wheel")
    dist = tmp / "dist"
    # build from a copy of the tracked files: setuptools' in-tree build/ keeps modules that were
    # deleted since, and would ship them; the checkout also stays clean
    src = tmp / "src"
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True,
                             text=True).stdout.split("\0")
    for rel in filter(None, tracked):
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(dist), str(src)], check=True, cwd=tmp)
    wheels = list(dist.glob("mavguide-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    (Path(site) / "test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheels[0])],
                   check=True)
    return venv / "bin"


def _run(bindir: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(bindir / args[0]), *args[1:]], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_wheel_contents_have_unique_top_level_names(wheel_venv: Path) -> None:
    wheel = next((wheel_venv.parent.parent / "dist").glob("mavguide-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"mavguide", "mavguide_sim"}
    assert "mavguide/configs/circle.toml" in names
    assert "mavguide/configs/default.toml" in names
    assert "mavguide/configs/sweeps/section5.toml" in names
    assert "mavguide/configs/sweeps/random.toml" in names
    assert "mavguide/control/fastrti_qp.c" in names  # fastrti's QP, compiled on first use
    assert "mavguide/control/ekf.c" in names  # the Kalman filter's step, compiled on first use


def test_installed_wheel_runs_scenario_check_and_sim_outside_checkout(wheel_venv: Path,
                                                                       tmp_path: Path) -> None:
    where = _run(wheel_venv, "python", "-c", "import mavguide, mavguide_sim; "
                 "print(mavguide.__file__); print(mavguide_sim.__file__)", cwd=tmp_path)
    assert where.returncode == 0, where.stderr
    assert str(REPO) not in where.stdout  # the wheel, not the checkout
    out = tmp_path / "circle"
    r = _run(wheel_venv, "mavguide", "scenario", "circle", "--duration", "3", "--no-plots", "--out",
             str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    runs = json.loads((out / "summary.json").read_text())["runs"]
    assert runs
    assert all(run["steps"] > 0 for run in runs)
    r = _run(wheel_venv, "mavguide", "check", "--config", "circle", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Theorem 4.3" in r.stdout
    r = _run(wheel_venv, "mavguide-sim", "--help", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # the shipped sweep is found by name after a normal install (one draw, in this process)
    r = _run(wheel_venv, "mavguide", "sweep", "section5", "--draws", "1", "--workers", "0", "--no-plots",
             "--out", str(tmp_path / "sweep"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert len((tmp_path / "sweep" / "rows.jsonl").read_text().splitlines()) == 4 * 2
    r = _run(wheel_venv, "mavguide", "scenario", "no-such-thing", cwd=tmp_path)
    assert r.returncode == 2
    assert "circle" in r.stderr  # the shipped names are listed
