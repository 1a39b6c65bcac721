"""``solver = "fastrti"`` on a machine without a C compiler flies ``rti`` (CasADi + hpipm).

Not in ``test_fastrti.py``: that module is skipped without a compiler, which is exactly the machine
this test is about.  The compiler is taken away here by ``CC`` pointing nowhere and ``PATH``
holding no ``gcc``/``cc``, so the test runs (and means the same) with or without one installed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import pytest

from mavguide.config import from_dict
from mavguide.control import fastrti
from mavguide.control.nmpc import Nmpc
from mavguide.control.reference import build_reference


def test_without_a_compiler_rti_flies(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc, no cc
    monkeypatch.setenv("MAVGUIDE_CACHE_DIR", str(tmp_path))
    assert fastrti.compiler() is None
    cfg = from_dict({"profile": "paper", "reference": {"path": "circle", "center_m": [0.0, 0.0, 3.0],
                                                       "radius_m": [0.5, 0.5], "z_cos_m": -2.0}})
    ref = build_reference(cfg.reference)
    nm = Nmpc(cfg.model, dataclasses.replace(cfg.controller, solver="fastrti"), ref, ())
    assert isinstance(nm.built(7).fast, ca.Function)
    xr, _ = ref.at(1.0)
    plan = nm.solve(xr, 1.0, horizon=7)
    assert plan.success
    assert plan.status == "rti"
