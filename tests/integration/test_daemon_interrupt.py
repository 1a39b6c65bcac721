"""Ctrl-C in every phase of the daemon's start (issue 17 item 7), against the real simulator.

SIGINT while the solver thread compiles fastrti's C (a slow compiler: a Raspberry Pi takes tens of
seconds) and while it builds the solvers of every horizon (rti, N = 2..120): the daemon exits
(code 0) promptly and no compiler is left running.  ``--engage auto`` waits for the solvers before
it engages, so the daemon never guided (no non-zero setpoint went out).  The exit time goes to
measured.json; the bound asserted is generous (the target is 1 s).  SIGINT in flight (exit code 0
as promptly, the final setpoint zero velocity) ends the fuzzed flight of test_daemon_failsafe.py,
one flight for both.
"""

from __future__ import annotations

import json
import signal
import stat
import time
from pathlib import Path

import pytest
from daemon_helpers import flight, is_zero

from mavguide.control import fastrti

pytestmark = pytest.mark.skipif(fastrti.compiler() is None, reason="the compile phase needs a C compiler")


def _slow_cc(tmp_path: Path) -> tuple[Path, Path]:
    """A compiler that answers -dump* at once and compiles after 60 s (writing its pid first)."""
    gcc = fastrti.compiler()
    marker = tmp_path / "cc.pid"
    cc = tmp_path / "slowcc"
    cc.write_text(f'#!/bin/sh\ncase "$1" in -dump*) exec "{gcc}" "$@";; esac\n'
                  f'echo $$ > "{marker}"\nsleep 60\nexec "{gcc}" "$@"\n')
    cc.chmod(cc.stat().st_mode | stat.S_IEXEC)
    return cc, marker


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("phase", ["compile", "prebuild"])
def test_sigint_exits_promptly_in_every_phase(phase: str, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAVGUIDE_CACHE_DIR", str(tmp_path / "cache"))  # nothing compiled yet
    over: dict = {"reference": {"duration_s": 60.0}}
    marker = None
    if phase == "compile":
        cc, marker = _slow_cc(tmp_path)
        monkeypatch.setenv("CC", str(cc))
        over["controller"] = {"solver": "fastrti"}
    elif phase == "prebuild":
        over["controller"] = {"solver": "rti"}
        over["horizon"] = {"n_min": 2, "n_max": 120}
    with flight(tmp_path, over) as fl:
        deadline = time.monotonic() + 20.0
        while "waiting until the solvers are built" not in fl.daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.05)
        err = fl.daemon.stderr()
        assert "building the solvers" in err
        assert "waiting until the solvers are built" in err, err
        if phase == "compile":
            assert marker is not None
            deadline = time.monotonic() + 20.0
            while not marker.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert marker.exists(), "the compiler never started"
            cc_pid = int(marker.read_text())
        time.sleep(0.5)
        in_phase = "solvers built" not in fl.daemon.stderr()
        rc = fl.daemon.stop(signal.SIGINT, timeout_s=20.0)
        exit_s = fl.daemon.exited_at - fl.daemon.signalled_at
        time.sleep(0.3)
    (tmp_path / "measured.json").write_text(json.dumps({"phase": phase, "sigint_exit_s": exit_s,
                                                        "still_in_phase_at_signal": in_phase}))
    print(f"{phase}: exit {exit_s:.2f} s after SIGINT")
    assert in_phase, "the signal did not land in the phase under test"
    assert rc == 0, fl.daemon.stderr()
    assert exit_s <= 5.0, f"exit took {exit_s:.2f} s"  # the target is 1 s: measured.json has it
    assert "guidance engaged" not in fl.daemon.stderr()
    assert all(is_zero(s.msg) for s in fl.setpoints())  # never guided on unbuilt solvers
    summary = fl.daemon.summary()
    assert summary["exit_reason"] == "signal"
    if phase == "compile":
        deadline = time.monotonic() + 2.0
        while _alive(cc_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(cc_pid), "the compiler outlived the daemon"
        assert not list((tmp_path / "cache" / "fastrti").glob("*.so"))  # nothing half-written


def test_the_solver_thread_does_not_hold_the_exit() -> None:
    from mavguide.app.service import SolverThread

    t = SolverThread()
    assert t._thread.daemon
    assert t.submit(lambda a, b: a + b, 2, 3).result(timeout=5.0) == 5
    t.shutdown()
    with pytest.raises(RuntimeError):
        t.submit(lambda: None)
