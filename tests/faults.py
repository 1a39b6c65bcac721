"""Fault injection for the tests: a wrapper around the worker's controller, never a config key.

:class:`FaultyController` is what ``serve(controller=...)`` (or any driver of the daemon's loop)
hands the worker instead of the real :class:`~mavguide.control.guidance.Guidance`: inside a window
of reference time its solves fail, return a non-finite command or take longer (a real sleep in the
worker thread, which releases the GIL like a long CasADi solve); outside it they are the real
controller's.  The daemon's own code has no fault path.

Run as a program it is the daemon (``mavguide``'s own argument parser, options and logging) with
the wrapper as its worker's controller, for the subprocess integration tests::

    python tests/faults.py --fault fail --window 3 5 --udp 127.0.0.1:14540 --config daemon.toml ...

``--fault`` and ``--window`` may be repeated, one window per fault in order (``--fault delay
--window 3 5 --fault fail --window 7 9``): the wrappers nest, each faulting its own window.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from mavguide.control.guidance import StepResult
from mavguide.control.nmpc import Plan
from mavguide.control.runtime import RuntimeParams
from mavguide.link.loop import Controller

Fault = Literal["fail", "nonfinite", "delay"]

__all__ = ["Fault", "FaultyController", "main"]


class FaultyController:
    """The worker's controller with a fault on solves whose reference time is in [start, end) (s).

    ``fail``: the solve fails (h(x) of the inner controller, flagged as a fallback with the status
    ``injected_failure`` and a reason naming the fault injection); ``nonfinite``: the inner
    controller's result with a NaN command; ``delay``: ``delay_s`` (s) of wall time before the inner
    controller's solve.  ``calls`` records (t_s, faulted) of every solve."""

    def __init__(self, inner: Controller, fault: Fault, window_s: tuple[float, float] = (0.0, 1e9),
                 delay_s: float = 0.0) -> None:
        self.inner = inner
        self.fault = fault
        self.window_s = window_s
        self.delay_s = delay_s
        self.reference = inner.reference
        self.calls: list[tuple[float, bool]] = []

    @property
    def nmpc(self) -> Any:
        """The inner controller's NMPC (the service prebuilds its solvers)."""
        return getattr(self.inner, "nmpc", None)

    def step(self, x: ArrayLike, t_s: float, previous: Plan | None = None, *,
             horizon: int | None = None, u_prev: ArrayLike | None = None,
             params: RuntimeParams | None = None) -> StepResult:
        on = self.window_s[0] <= t_s < self.window_s[1]
        self.calls.append((t_s, on))
        if on and self.fault == "fail":
            res = self.inner.fallback(x, t_s, status="injected_failure", horizon=horizon or 0,
                                      reason="fault injection (tests/faults.py): the solve fails",
                                      params=params)
            return dataclasses.replace(res, diag=dataclasses.replace(res.diag, fallback=True))
        if on and self.fault == "delay":
            time.sleep(self.delay_s)
        res = self.inner.step(x, t_s, previous, horizon=horizon, u_prev=u_prev, params=params)
        if on and self.fault == "nonfinite":
            res = dataclasses.replace(res, command=np.full(4, np.nan))
        return res

    def fallback(self, x: ArrayLike, t_s: float, *, status: str = "lbsc", reason: str = "",
                 horizon: int = 0, params: RuntimeParams | None = None) -> StepResult:
        return self.inner.fallback(x, t_s, status=status, reason=reason, horizon=horizon, params=params)


def main(argv: Sequence[str] | None = None) -> int:
    """The daemon with a :class:`FaultyController` as its worker's controller."""
    from mavguide.app import cli
    from mavguide.app.service import run_on_loop, serve
    from mavguide.config import find_config, load
    from mavguide.control.guidance import Guidance

    fp = argparse.ArgumentParser(add_help=False)
    fp.add_argument("--fault", choices=("fail", "nonfinite", "delay"), action="append", required=True)
    fp.add_argument("--window", type=float, nargs=2, action="append", metavar=("START", "END"),
                    help="the window of reference time (s) of each --fault, in order (default: always)")
    fp.add_argument("--delay", type=float, default=0.0, help="delay: wall time added to each solve (s)")
    fa, rest = fp.parse_known_args(argv)
    windows = fa.window or [(0.0, 1e9)]
    if len(windows) != len(fa.fault):
        fp.error("one --window per --fault")
    a = cli._daemon_parser("faults.py").parse_args(rest)
    cli._setup_logging(a.verbose)
    cfg = load(find_config(a.config))
    controller: Controller = Guidance(cfg, controller=cfg.controller.law)
    for fault, (start, end) in zip(fa.fault, windows, strict=True):
        controller = FaultyController(controller, fault, (start, end), fa.delay)
    extra = run_on_loop(cfg, serve(cfg, cli._service_options(a), controller=controller))
    return 3 if str(extra.get("exit_reason", "")).startswith("flight ended") else 0


if __name__ == "__main__":
    sys.exit(main())
