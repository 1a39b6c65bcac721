"""A real MAVProxy as the ground station of a test: commands on its stdin, its console on stdout.

``MavProxy`` starts ``mavproxy.py --master=udpout:SIM`` (MAVProxy speaks first, so the simulator
takes it as a peer and routes between it and the daemon as an autopilot routes between its
links), types commands as a user would (``param fetch``, ``wp load``, ``fence load``) and waits
for what MAVProxy prints.  MAVProxy's state goes to the test's folder.
"""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import stop_process

Addr = tuple[str, int]


def mavproxy_path() -> str:
    """``mavproxy.py`` of this environment; a missing MAVProxy fails (the README installs it)."""
    path = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    if not Path(path).exists():
        pytest.fail("MAVProxy is not installed: the README's test command installs it "
                    "(pip install --no-deps mavproxy)")
    return path


class MavProxy:
    """An interactive ``mavproxy.py`` whose master is the simulator at ``sim`` (UDP)."""

    def __init__(self, workdir: Path, sim: Addr, *extra: str) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        self.workdir = workdir
        self.proc = subprocess.Popen(
            [sys.executable, mavproxy_path(), f"--master=udpout:{sim[0]}:{sim[1]}", "--nowait",
             f"--state-basedir={workdir}", "--cmd=set moddebug 0", *extra],
            cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            self._q.put(line)

    def command(self, text: str) -> None:
        """Type one command line."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def mark(self) -> int:
        """The console position now (for :meth:`wait_for` ``since``)."""
        return len(self.lines)

    def wait_for(self, needle: str, timeout_s: float, since: int = 0) -> str:
        """The first console line from ``since`` on that contains ``needle``."""
        deadline = time.monotonic() + timeout_s
        while True:
            for line in self.lines[since:]:
                if needle in line:
                    return line
            if time.monotonic() > deadline:
                tail = "\n".join(self.lines[-40:])
                raise AssertionError(f"MAVProxy did not print {needle!r} within {timeout_s} s:\n{tail}")
            try:
                self._q.get(timeout=0.1)
            except queue.Empty:
                pass

    def output(self, since: int = 0) -> str:
        """The console from ``since`` on."""
        return "\n".join(self.lines[since:])

    def close(self) -> None:
        """Quit MAVProxy (SIGTERM if it does not)."""
        if self.proc.poll() is None:
            try:
                self.command("exit")
            except (BrokenPipeError, OSError):
                pass
            try:
                self.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                stop_process(self.proc, signal.SIGTERM, 5.0)
