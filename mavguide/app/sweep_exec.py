"""Running the tasks of a sweep: the worker function, local / Dask / inline executors, progress.

Each task is one in-process scenario run (:func:`mavguide_sim.scenarios.run_config`: the one
loop); a worker keeps its guidance laws (built CasADi solvers) and reuses them for every run
with the same controller side.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mavguide import config as cfgmod
from mavguide.app.sweep_spec import Task
from mavguide.errors import ConfigError, MavguideError

__all__ = [
    "TIMING_KEYS", "DaskExecutor", "Executor", "InlineExecutor", "LocalExecutor", "Progress", "execute",
    "json_default", "make_executor", "read_rows", "run_task", "usable_cores",
]

#: what differs between two runs of one task on different machines: the wall time and the worker
#: (the solve times are the virtual clock's, ``[virtual] solve_time``: reproducible unless "measured")
TIMING_KEYS = ("wall_s", "worker")


# --------------------------------------------------------------------------- the worker


_LOCAL = threading.local()
#: guidance laws kept per worker thread (a sweep that varies controller keys builds one per draw)
CACHE_SIZE = 16


class _LruCache(OrderedDict[Any, Any]):
    """A mapping that keeps the ``CACHE_SIZE`` most recently used entries."""

    def __getitem__(self, key: Any) -> Any:
        value = super().__getitem__(key)
        self.move_to_end(key)
        return value

    def get(self, key: Any, default: Any = None) -> Any:
        """The value (now most recent) or ``default``."""
        return self[key] if key in self else default

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > CACHE_SIZE:
            self.popitem(last=False)


def _cache() -> _LruCache:
    """This worker thread's guidance laws (built CasADi solvers), reused across runs."""
    c = getattr(_LOCAL, "cache", None)
    if c is None:
        c = _LOCAL.cache = _LruCache()
    return c


def run_task(task: Task) -> dict[str, Any]:
    """Fly one task in this process and return its row (never raises for a bad draw)."""
    from mavguide_sim.scenarios import run_config, summarize

    row: dict[str, Any] = {"case": task.case, "variant": task.variant, "base": task.base, "draw": task.draw,
                           "grid": task.grid, "seed": task.seed, **task.varied}
    t0 = time.perf_counter()
    try:
        if "__error__" in task.data:
            raise ConfigError(str(task.data["__error__"]))
        cfg = cfgmod.from_dict(task.data, source=task.source)
        run = cfg.scenario.runs[0]
        s = summarize(run_config(cfg, run, cache=_cache()))
    except ConfigError as exc:
        row.update({"status": "config_error", "success": False, "collision": False, "diverged": False,
                    "reason": str(exc)})
        row["wall_s"] = time.perf_counter() - t0
        return row
    except Exception as exc:  # a run that raises is a result of the sweep, reported per row
        row.update({"status": "error", "success": False, "collision": False, "diverged": False,
                    "reason": f"{type(exc).__name__}: {exc}".splitlines()[0]})
        row["wall_s"] = time.perf_counter() - t0
        return row
    s.pop("label", None)
    worst = s.get("max_pos_err_second_half_m")
    diverged = not all(isinstance(s[k], int | float) and math.isfinite(s[k])
                       for k in ("rmse_pos_m", "final_pos_err_m", "max_pos_err_second_half_m"))
    diverged = diverged or (worst is not None and worst > task.divergence_m)
    collision = bool(s.get("entered_safety_region"))
    reasons = []
    if collision:
        reasons.append(f"collision: min clearance {s['min_obstacle_clearance_m']:.3f} m < 0")
    if diverged:
        reasons.append(f"diverged: max position error in the second half {worst:.3g} m "
                       f"> sweep.divergence_m = {task.divergence_m:g} m")
    extra: dict[str, Any] = {}
    failed = collision or diverged
    if task.converged_m is not None:
        final = s.get("final_pos_err_m")
        converged = isinstance(final, int | float) and math.isfinite(final) and final < task.converged_m
        extra["converged"] = converged
        failed = failed or not converged
        if not converged:
            shown = f"{final:.3g}" if isinstance(final, int | float) else repr(final)
            reasons.append(f"not converged: final position error {shown} m "
                           f">= sweep.converged_m = {task.converged_m:g} m")
    row.update({"status": "ok", "success": not failed, "collision": collision,
                "diverged": diverged, **extra, "reason": "; ".join(reasons), **s})
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = os.getpid()
    return row


def _worker_init() -> None:
    """Local pool workers leave Ctrl-C to the parent (which stops submitting and keeps results)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# --------------------------------------------------------------------------- execution


class Executor(Protocol):
    """Runs tasks somewhere; yields rows as they finish."""

    @property
    def workers(self) -> int:
        """How many tasks run at once."""
        ...

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Rows in completion order; on KeyboardInterrupt pending tasks are cancelled."""
        ...

    def close(self) -> None:
        """Release workers."""


class InlineExecutor:
    """Every task in this process, one after the other (``--workers 0``: debugging, tests)."""

    workers = 1

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Rows in task order."""
        for t in tasks:
            yield run_task(t)

    def close(self) -> None:
        """Nothing to release."""


class LocalExecutor:
    """A process pool of ``workers`` processes (spawned; each builds its solvers once)."""

    def __init__(self, workers: int) -> None:
        self._workers = workers
        self._pool = cf.ProcessPoolExecutor(max_workers=workers,
                                            mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_worker_init)

    @property
    def workers(self) -> int:
        """Worker processes."""
        return self._workers

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Submit everything, yield rows as they complete."""
        futs = [self._pool.submit(run_task, t) for t in tasks]
        try:
            for f in cf.as_completed(futs):
                yield f.result()
        except cf.process.BrokenProcessPool as exc:
            raise MavguideError(f"a worker process died ({exc}); the finished runs are kept: "
                                "rerun with --resume") from None
        except BaseException:
            for f in futs:
                f.cancel()
            raise

    def close(self) -> None:
        """Shut the pool down (cancels what has not started)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """A Dask distributed cluster at ``address`` (``dask scheduler``, ``dask worker`` started by the user)."""

    def __init__(self, address: str, *, timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise MavguideError("--scheduler needs Dask distributed: "
                                "pip install 'mavguide[cluster]'") from None
        try:
            self._client = Client(address, timeout=f"{timeout_s}s")
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
            raise MavguideError(f"cannot reach the Dask scheduler at {address!r}: {exc} "
                                "(expected tcp://HOST:PORT of a running `dask scheduler`)") from None
        self.address = address

    @property
    def workers(self) -> int:
        """Worker threads the scheduler knows of."""
        return int(sum(self._client.nthreads().values()))

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        """Submit everything (pure=False: every task runs), yield rows as they complete."""
        from distributed import as_completed

        futs = [self._client.submit(run_task, t, pure=False) for t in tasks]
        try:
            for f in as_completed(futs):
                yield f.result()
        except BaseException:
            self._client.cancel(futs)
            raise

    def close(self) -> None:
        """Disconnect (the cluster keeps running)."""
        self._client.close()


def usable_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def make_executor(workers: int | None, scheduler: str | None) -> Executor:
    """Dask with ``scheduler``, else a local pool of ``workers`` (default: usable cores; 0: inline)."""
    if scheduler:
        return DaskExecutor(scheduler)
    if workers == 0:
        return InlineExecutor()
    return LocalExecutor(workers or usable_cores())


class Progress:
    """A one-line progress bar with rate and ETA on ``stream`` (a line per 10 % if not a terminal)."""

    def __init__(self, total: int, done: int = 0, *, stream: Any = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.stream = stream or sys.stderr
        self._clock = clock
        self._t0 = clock()
        self._last = -1.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._next_pct = 10

    def line(self) -> str:
        """``[#####.....]  37/400 ( 9 %)  2.1 runs/s  ETA 2m53s``."""
        el = max(self._clock() - self._t0, 1e-9)
        rate = (self.done - self.start_done) / el
        left = self.total - self.done
        eta = f"{int(left / rate) // 60}m{int(left / rate) % 60:02d}s" if rate > 0 else "?"
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        return f"[{bar}] {self.done:>5}/{self.total} ({100 * frac:3.0f} %)  {rate:.2f} runs/s  ETA {eta}"

    def update(self, n: int = 1) -> None:
        """Count ``n`` finished runs and redraw (at most every 0.2 s)."""
        self.done += n
        now = self._clock()
        if self._tty:
            if now - self._last >= 0.2 or self.done == self.total:
                self._last = now
                self.stream.write("\r" + self.line())
                self.stream.flush()
        elif self.total and 100 * self.done >= self._next_pct * self.total:
            self._next_pct = 10 * (100 * self.done // self.total // 10 + 1)
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def finish(self) -> None:
        """End the line."""
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def read_rows(out: Path) -> list[dict[str, Any]]:
    """The rows of ``out/rows.jsonl`` (a half-written last line from a kill is ignored)."""
    p = out / "rows.jsonl"
    if not p.exists():
        return []
    rows = []
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def execute(tasks: Sequence[Task], executor: Executor, rows_path: Path, *, progress: Progress | None = None,
            on_row: Callable[[dict[str, Any]], None] | None = None) -> tuple[list[dict[str, Any]], bool]:
    """Run ``tasks``, appending each row to ``rows_path`` (JSON lines) as it finishes.

    ``on_row`` sees each row first (it may add columns).  Returns (new rows, interrupted).  Ctrl-C
    cancels what has not started and keeps every row already written; so does a SIGTERM (a job
    manager's, ``timeout``'s, a script's ``kill``), which without this killed the parent alone and
    left the pool's workers flying on, orphaned.
    """
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    interrupted = False
    restore = _term_as_interrupt()
    with rows_path.open("a") as fh:
        try:
            for row in executor.run(tasks):
                if on_row:
                    on_row(row)  # may add columns before the row is written
                fh.write(json.dumps(row, default=json_default) + "\n")
                fh.flush()
                rows.append(row)
                if progress:
                    progress.update()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            restore()
    if progress:
        progress.finish()
    return rows, interrupted


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _term_as_interrupt() -> Callable[[], None]:
    """SIGTERM raises KeyboardInterrupt (the Ctrl-C path) until the returned call puts the
    previous handler back; nothing off the main thread (where Python lets no handler be set)."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _raise_interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)

    return restore


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
