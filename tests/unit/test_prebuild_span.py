"""The daemon's prebuild at 50 Hz (issue 22): every horizon Algorithm 1 can pick gets its compiled
fastrti step; fastrti's rti retry solver (a tick whose active set does not settle) only the
horizons near the starting N, the rest on their first need: for N = 3..50 all of them were 81 MB of
RSS and 5-10 s of start-up on this machine."""

from __future__ import annotations

import time

import numpy as np

from mavguide.app.service import RETRY_PREBUILD_SPAN, ServiceOptions, _Service
from mavguide.config import from_dict


def test_retry_solvers_are_prebuilt_near_the_starting_horizon_only() -> None:
    cfg = from_dict({"reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0], "radius_m": [0.5, 0.5]},
                     "controller": {"solver": "fastrti", "horizon": 12, "fastrti_max_iter": 1},
                     "horizon": {"adaptive": True, "n_min": 3, "n_max": 20}})
    svc = _Service(cfg, ServiceOptions(listen=("127.0.0.1", 0)), None, time.monotonic, None)
    try:
        assert svc.prebuild() == 18
        nm = svc.controller.nmpc  # type: ignore[attr-defined]
        near = set(range(12 - RETRY_PREBUILD_SPAN, 12 + RETRY_PREBUILD_SPAN + 1))
        assert {-n for n in nm._cache if n < 0} == near
        assert {n for n in nm._cache if n > 0} == set(range(3, 21))
        # another N builds its retry on the tick that needs it, and solves (rti), once
        x = np.array([1.5, -1.0, 0.5, 2.0, 0.8, -0.5, 0.3, 0.5])
        plan = nm.solve(x, 3.0, horizon=4)
        assert plan.status == "rti"
        assert -4 in nm._cache
        builds = nm.builds
        nm.solve(x, 3.0, horizon=4)
        assert nm.builds == builds
    finally:
        svc.executor.shutdown(wait=False)
