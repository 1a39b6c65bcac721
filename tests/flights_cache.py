"""In-process flights flown once per test process and shared (test helper).

A virtual flight (:func:`mavguide_sim.scenarios.run_config`: the one loop on the virtual clock) is
deterministic: the same configuration flies the same trace, byte for byte
(``tests/unit/test_flight.py``).  So a run that several test modules fly with the same
configuration is flown here once; every caller gets the same :class:`RunTrace`, its arrays made
read-only (a test that changes one fails instead of changing another test's data).

A module that imports this one is put in the ``xdist_group`` ``"flights-cache"``
(``tests/conftest.py``), so that its flights are shared on one pytest-xdist worker.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from mavguide.config import Config, RunConfig
from mavguide_sim.scenarios import RunTrace, run_config

__all__ = ["GROUP", "fly"]

#: the xdist_group of the modules that import this one
GROUP = "flights-cache"


@functools.cache
def fly(cfg: Config, run: RunConfig, duration_s: float | None = None) -> RunTrace:
    """:func:`run_config` ``(cfg, run, duration_s)``, flown once per process; read-only arrays."""
    tr = run_config(cfg, run, duration_s)
    for f in dataclasses.fields(tr):
        value = getattr(tr, f.name)
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return tr
