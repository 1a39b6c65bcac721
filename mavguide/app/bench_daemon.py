"""What the daemon costs a companion computer: ``mavguide bench --daemon-cpu SECONDS``.

Each case flies the real daemon (``mavguide --udp … --engage auto --exit-after-finish 1
--log-dir …``, its own process) against the bundled simulator (``mavguide-sim``, another process)
over loopback UDP, the shipped default's circle for SECONDS of reference time, and reads:

- the daemon process's **CPU time** (user + system, all threads) from the kernel (``os.wait4``'s
  rusage of that child: imports, solver builds and the final plot included) and, from its
  ``summary.json`` ``cpu``, over the guided part of the flight alone (``time.process_time`` at the
  first and last guided tick) with its share of one core; the peak RSS (``ru_maxrss``);
- the event-loop thread's **profile** per guided control period (``summary.json`` ``profile``,
  :mod:`mavguide.link.tick_profile`: wall time, so preemption on a loaded machine is in it);
- the **telemetry-to-setpoint latency** (``telemetry_to_setpoint_ms``);
- what Algorithm 1 did (N per guided tick from ``guidance.csv``), the solver's t_p, fallbacks,
  late solves (over the tick's cap: h(x) flew instead, on time), skipped ticks (the timer a
  whole period late: no setpoint for it), **late setpoints**: consecutive guided setpoints
  (tick + its wait) more than 1.5 δ apart, and each guided setpoint's time after the deadline its
  tick was due at (``loop_events.csv``; the tick waits for its solve until that deadline + the
  solve budget + the margin, 0.7 δ by default, so a larger value is the event loop not getting
  to run).

Cases: ``50hz`` is the shipped default (``configs/default.toml``) with δ = 0.02 s, N = 50
(``controller.horizon`` and ``horizon.n_max``; Algorithm 1 on) and telemetry requested at 100 Hz
(``service.telemetry_rate_hz``); ``10hz`` is the shipped default as it is (δ = 0.1 s, N 3–20,
50 Hz telemetry); ``50hz-rti`` is ``50hz`` with ``controller.solver = "rti"`` (CasADi: what a
computer without a C compiler flies; its solve is ~10x fastrti's, so a CPU quota moves N).
``--cpu-quota Q`` flies each case again with the daemon's process in a CPU cgroup limited to Q of
one core (``cpu.max`` on cgroup v2, ``cpu.cfs_quota_us`` on v1; a period of 1 ms / Q, 4 ms at a
quarter core, so the quota slows the process evenly, as a slower core would, instead of stalling it
for most of a 100 ms period); the simulator is never limited.  Needs write access to the cgroup
file system (root in this sandbox); without it the quota rows say so and are skipped.

Nothing is typed in: every number comes from the run.  Say the machine's load with them.
"""

from __future__ import annotations

import bisect
import contextlib
import csv
import json
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mavguide.config import load, shipped_configs

__all__ = ["CASES", "case_config_text", "format_daemon_cpu", "run_case", "run_daemon_cpu"]

#: case -> the keys set on the shipped default (regex on its lines: the file keeps its comments)
CASES: dict[str, dict[str, str]] = {
    "50hz": {"dt_s": "0.02", "horizon": "50", "n_max": "50", "telemetry_rate_hz": "100.0"},
    "10hz": {},
    # the 50 Hz case on the solver a computer without a C compiler gets (CasADi's rti)
    "50hz-rti": {"dt_s": "0.02", "horizon": "50", "n_max": "50", "telemetry_rate_hz": "100.0",
                 "solver": '"rti"'},
    # the 50 Hz case on each event loop (the others: service.event_loop's default, asyncio)
    "50hz-asyncio": {"dt_s": "0.02", "horizon": "50", "n_max": "50", "telemetry_rate_hz": "100.0",
                     "event_loop": '"asyncio"'},
    "50hz-uvloop": {"dt_s": "0.02", "horizon": "50", "n_max": "50", "telemetry_rate_hz": "100.0",
                    "event_loop": '"uvloop"'},
}
QUOTA_PERIOD_US = 2000
SYSTEM_ID = 43  # a distinctive id: another simulator on the shared machine may use a reused port


#: keys configs/default.toml does not state (so that a --daemon-code tree older than the key still
#: reads the other cases' files), inserted under their table when a case sets them
INSERTED = {"event_loop": "service"}


def case_config_text(case: str, duration_s: float) -> str:
    """``configs/default.toml`` with the case's keys and ``reference.duration_s`` set."""
    text = (shipped_configs() / "default.toml").read_text()
    for key, value in {**CASES[case], "duration_s": f"{duration_s!r}"}.items():
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value}  ", text, count=1)
        if n != 1 and key in INSERTED:
            table = INSERTED[key]
            text, n = re.subn(rf"(?m)^\[{table}\]\n", f"[{table}]\n{key} = {value}\n", text, count=1)
        if n != 1:
            raise RuntimeError(f"configs/default.toml: no line '{key} = …' to set")
    return text


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class CpuQuota:
    """A CPU cgroup of its own limited to ``share`` of one core; :meth:`enter` moves the calling
    process into it (``preexec_fn`` of the daemon's Popen: its threads follow)."""

    V2 = Path("/sys/fs/cgroup")
    V1 = Path("/sys/fs/cgroup/cpu")

    def __init__(self, share: float, period_us: int = QUOTA_PERIOD_US) -> None:
        self.share, self.period_us = share, period_us
        quota = max(1000, round(share * period_us))  # the kernel's smallest quota is 1 ms
        self.period_us = max(period_us, round(quota / share))
        name = f"mavguide-bench-{os.getpid()}"
        v2 = self.V2 / "cgroup.controllers"
        if v2.exists() and "cpu" in v2.read_text().split():
            self.path = self.V2 / name
            self.path.mkdir()
            (self.path / "cpu.max").write_text(f"{quota} {self.period_us}\n")
            self.kind = "cgroup v2 cpu.max"
        elif (self.V1 / "cpu.cfs_quota_us").exists():
            self.path = self.V1 / name
            self.path.mkdir()
            (self.path / "cpu.cfs_period_us").write_text(f"{self.period_us}\n")
            (self.path / "cpu.cfs_quota_us").write_text(f"{quota}\n")
            self.kind = "cgroup v1 cpu.cfs_quota_us"
        else:
            raise OSError("no CPU cgroup controller mounted")
        self.quota_us = quota

    def describe(self) -> str:
        """How the limit is set, e.g. ``cgroup v1 cpu.cfs_quota_us 1000/4000 µs``."""
        return f"{self.kind} {self.quota_us}/{self.period_us} µs"

    def enter(self) -> None:
        """Move this process into the group (call in the child before exec)."""
        (self.path / "cgroup.procs").write_text(f"{os.getpid()}\n")

    def throttled(self) -> dict[str, int]:
        """The group's cpu.stat (periods, throttled periods, throttled time)."""
        out: dict[str, int] = {}
        with contextlib.suppress(OSError):
            for line in (self.path / "cpu.stat").read_text().splitlines():
                k, _, v = line.partition(" ")
                out[k] = int(v)
        return out

    def remove(self) -> None:
        """Delete the (empty) group."""
        with contextlib.suppress(OSError):
            self.path.rmdir()


def _percentile(values: Sequence[float], q: float) -> float | None:
    v = [x for x in values if math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def deadline_to_setpoint_ms(log_dir: Path, rows: Sequence[dict[str, str]]) -> list[float]:
    """For each guided tick of ``rows`` (guidance.csv) that sent a setpoint: its tick's end (the
    setpoint leaves then) minus the deadline its timer aimed at (ms), from ``loop_events.csv``
    (a tick row's ``n`` is its lateness behind the deadline, µs; a daemon before it logged none:
    its ticks count from their start)."""
    path = log_dir / "loop_events.csv"
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        events = list(csv.DictReader(fh))
    if not events or events[0]["event"] != "start":
        return []
    t0_us = int(json.loads(events[0]["text"])["t0_us"])
    ends: dict[int, float] = {}  # tick start (µs) -> its end minus its deadline (ms)
    tick: tuple[int, int] | None = None
    for e in events[1:]:
        if e["event"] == "tick":
            tick = (int(e["t_us"]), int(e["n"] or 0))
        elif e["event"] == "finish" and tick is not None:
            ends[tick[0]] = (int(e["t_us"]) - tick[0] + tick[1]) / 1e3
            tick = None
    starts = sorted(ends)
    out = []
    for r in rows:
        if r["u_x"] == "nan":
            continue
        t_us = t0_us + round(float(r["t_wall_s"]) * 1e6)  # guidance.csv: 0.1 ms resolution
        k = bisect.bisect_left(starts, t_us - 100)
        if k < len(starts) and abs(starts[k] - t_us) <= 100:
            out.append(ends[starts[k]])
    return out


def read_flight(log_dir: Path, dt_s: float) -> dict[str, Any]:
    """The numbers of one flight's ``guidance.csv`` and ``summary.json``."""
    summary = json.loads((log_dir / "summary.json").read_text())
    with (log_dir / "guidance.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["action"] == "guide"]
    n = [int(r["horizon"]) for r in rows]
    fb = [r["fallback"] == "1" for r in rows]
    t_p = [float(r["t_p_ms"]) for r in rows]
    # a guided setpoint leaves at the tick plus its wait for the worker
    sent = [float(r["t_wall_s"]) + (float(r["solve_wait_ms"]) / 1e3 if r["solve_wait_ms"] != "nan" else 0.0)
            for r, nan_u in zip(rows, (r["u_x"] == "nan" for r in rows), strict=True) if not nan_u]
    gaps = np.diff(sent) if len(sent) > 1 else np.zeros(0)
    run = summary["runs"][0]
    link = summary["link"]
    late = deadline_to_setpoint_ms(log_dir, rows)
    return {
        "deadline_to_setpoint_ms": {"p50": _percentile(late, 50), "p99": _percentile(late, 99),
                                    "max": max(late) if late else None},
        "guided_ticks": len(rows),
        "fallbacks": int(sum(fb)),
        "n_min": min(n) if n else None, "n_median": float(np.median(n)) if n else None,
        "n_max": max(n) if n else None,
        "t_p_p50_ms": _percentile(t_p, 50), "t_p_p99_ms": _percentile(t_p, 99),
        "late_setpoints": int(np.sum(gaps > 1.5 * dt_s)),
        "setpoint_gap_max_ms": float(gaps.max() * 1e3) if gaps.size else None,
        "setpoint_rate_hz": float((len(sent) - 1) / (sent[-1] - sent[0])) if len(sent) > 2 else None,
        "late_solves": link["late_solves"], "busy_ticks": link["busy_ticks"],
        "skipped_ticks": link["skipped_ticks"],
        "rmse_pos_m": run.get("rmse_pos_m"),
        "cpu": summary.get("cpu"),
        "latency_ms": summary.get("telemetry_to_setpoint_ms"),
        "profile": summary.get("profile"),
        "codec_messages": summary.get("codec", {}).get("messages"),
        "event_loop": summary.get("event_loop"),  # None: a daemon before service.event_loop (asyncio)
    }


def run_case(case: str, duration_s: float, *, quota: float | None = None, keep: Path | None = None,
             code: Path | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Fly one case; returns its numbers (``error`` when the flight did not complete).

    ``code``: run the daemon from this source tree instead (its ``mavguide`` package first on
    ``PYTHONPATH``; the simulator stays this one): a before/after comparison on one machine.  An
    older daemon's summary.json lacks the newer keys: those numbers read None."""
    out: dict[str, Any] = {"case": case, "quota": quota, "duration_s": duration_s,
                           "code": None if code is None else str(code)}
    with tempfile.TemporaryDirectory() as tmp:
        root = keep / f"{case}-{'full' if quota is None else f'q{quota:g}'}" if keep else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        root = root.resolve()
        cfg_path = root / f"default-{case}.toml"
        cfg_path.write_text(case_config_text(case, duration_s))
        cfg = load(cfg_path)
        out["dt_s"], out["telemetry_rate_hz"] = cfg.controller.dt_s, cfg.service.telemetry_rate_hz
        out["n_range"] = [cfg.horizon.n_min, cfg.horizon.n_max]
        port = _free_port()
        log_dir = root / "log"
        udp, ids = f"127.0.0.1:{port}", ["--system-id", str(SYSTEM_ID)]
        cmd = [sys.executable, "-m", "mavguide", "--udp", udp, "--config", str(cfg_path), *ids,
               "--engage", "auto", "--exit-after-finish", "1", "--log-dir", str(log_dir)]
        sim_cmd = [sys.executable, "-m", "mavguide_sim", "--udp", udp, "--config", str(cfg_path), *ids]
        load0 = os.getloadavg()[0]
        try:
            q = CpuQuota(quota) if quota is not None else None
        except OSError as exc:
            out["error"] = f"no CPU quota here ({exc})"
            return out
        try:
            out["limit"] = q.describe() if q is not None else "none"
            t0 = time.monotonic()
            with (root / "daemon.log").open("w") as dlog, (root / "sim.log").open("w") as slog:
                # from the other tree's folder: ``-m`` puts the working directory first on sys.path
                env = None if code is None else {**os.environ, "PYTHONPATH": str(Path(code).resolve())}
                daemon = subprocess.Popen(cmd, stdout=dlog, env=env, cwd=None if code is None else code,
                                          stderr=subprocess.STDOUT,
                                          preexec_fn=q.enter if q is not None else None)
                time.sleep(0.5)  # the daemon listens before the vehicle talks
                sim = subprocess.Popen(sim_cmd, stdout=slog, stderr=subprocess.STDOUT)
                try:
                    deadline = t0 + duration_s + 180.0
                    status, rusage = 0, None
                    while time.monotonic() < deadline:
                        pid, status, rusage = os.wait4(daemon.pid, os.WNOHANG)
                        if pid:
                            break
                        time.sleep(0.2)
                    else:
                        daemon.kill()
                        _, status, rusage = os.wait4(daemon.pid, 0)
                        out["error"] = "daemon did not exit in time (killed)"
                    daemon.returncode = os.waitstatus_to_exitcode(status)
                finally:
                    sim.terminate()
                    try:
                        sim.wait(10)
                    except subprocess.TimeoutExpired:
                        sim.kill()
            out["wall_s"] = time.monotonic() - t0
            if q is not None:
                out["throttled"] = q.throttled()
        finally:
            if q is not None:
                q.remove()
        out["load_start"], out["load_end"] = load0, os.getloadavg()[0]
        assert rusage is not None
        out["process_cpu_s"] = rusage.ru_utime + rusage.ru_stime
        out["max_rss_mb"] = rusage.ru_maxrss / 1024.0
        out["exit_code"] = daemon.returncode
        if not (log_dir / "summary.json").exists():
            out.setdefault("error", f"no summary.json (daemon exit {daemon.returncode}); see daemon.log")
            return out
        out.update(read_flight(log_dir, cfg.controller.dt_s))
    share = (out.get("cpu") or {}).get("guided_core_share")
    log(f"  daemon {case} ({'full speed' if quota is None else f'quota {quota:g} core'}): "
        f"{'' if share is None else f'{100 * share:.1f} % of a core guided, '}"
        f"N {out.get('n_min')}..{out.get('n_max')}, late setpoints {out.get('late_setpoints')}")
    return out


def run_daemon_cpu(duration_s: float, cases: Sequence[str] = ("50hz", "10hz"),
                   quotas: Sequence[float | None] = (None,), keep: Path | None = None,
                   code: Path | None = None, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Every case at every quota (``None``: full speed), one flight each (``code``: as :func:`run_case`)."""
    return [run_case(c, duration_s, quota=q, keep=keep, code=code, log=log) for c in cases for q in quotas]


def _f(v: Any, fmt: str = ".2f") -> str:
    return "–" if v is None else format(v, fmt)


def format_daemon_cpu(rows: Sequence[dict[str, Any]]) -> str:
    """The table of :func:`run_daemon_cpu`'s rows, and the profile of each."""
    head = ("| case | CPU limit | guided CPU, % of a core | process CPU s (wall s) | RSS MB "
            "| loop-thread CPU per tick p50 / p99 ms | latency p50 / p99 ms | N min / median / max "
            "| t_p p50 / p99 ms | fallbacks / guided | deadline to setpoint p50 / p99 / max ms "
            "| late setpoints (gap max ms) "
            "| late solves, skipped ticks "
            "| load |")
    cols = head.count("|") - 1
    lines = [head, "|" + "---|" * cols]
    for r in rows:
        limit = "full speed" if r["quota"] is None else f"{r['quota']:g} core"
        if "error" in r:
            lines.append(f"| {r['case']} | {limit} | {r['error']} |" + " |" * (cols - 3))
            continue
        cpu = r.get("cpu") or {}
        share = cpu.get("guided_core_share")
        tot = (r.get("profile") or {}).get("thread_cpu") or {}
        lat = r.get("latency_ms") or {}
        dl = r.get("deadline_to_setpoint_ms") or {}
        lines.append(
            f"| {r['case']} | {limit} | {_f(None if share is None else 100 * share, '.1f')} "
            f"| {r['process_cpu_s']:.2f} ({r['wall_s']:.0f}) | {r['max_rss_mb']:.0f} "
            f"| {_f(tot.get('p50'), '.3f')} / {_f(tot.get('p99'), '.3f')} "
            f"| {_f(lat.get('p50'), '.1f')} / {_f(lat.get('p99'), '.1f')} "
            f"| {r['n_min']} / {_f(r['n_median'], '.0f')} / {r['n_max']} "
            f"| {_f(r['t_p_p50_ms'])} / {_f(r['t_p_p99_ms'])} | {r['fallbacks']} / {r['guided_ticks']} "
            f"| {_f(dl.get('p50'), '.1f')} / {_f(dl.get('p99'), '.1f')} / {_f(dl.get('max'), '.1f')} "
            f"| {r['late_setpoints']} ({_f(r['setpoint_gap_max_ms'], '.0f')}) "
            f"| {r['late_solves']}, {r['skipped_ticks']} | {r['load_start']:.1f} → {r['load_end']:.1f} |")
    for r in rows:
        prof = r.get("profile")
        if not prof:
            continue
        limit = "full speed" if r["quota"] is None else f"quota {r['quota']:g} core ({r.get('limit')})"
        lines += ["", f"profile {r['case']}, {limit}: ms per guided control period "
                      f"({prof['guided_periods']} periods; event-loop thread, wall), p50 / p99 / max"]
        if prof.get("thread_cpu"):
            c = prof["thread_cpu"]
            lines.append(f"  {'thread CPU':<11} {c['p50']:8.3f} {c['p99']:8.3f} {c['max']:8.3f}  (CPU time)")
        for name, h in [("total", prof["total"]), *prof["sections"].items()]:
            if h["count"]:
                lines.append(f"  {name:<11} {h['p50']:8.3f} {h['p99']:8.3f} {h['max']:8.3f}")
        if r.get("throttled"):
            lines.append(f"  cgroup cpu.stat: {r['throttled']}")
    return "\n".join(lines)
