"""``mavguide evaluate grid``: the shipped grid's cells, the per-cell goal, and a small grid flown
through the sweep (the real runner over the simulated link) into its table and heat map."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from sim_pair import NMPC_LBSC_VARIANTS

from mavguide.app import evaluate
from mavguide.app.evaluate_grid import cells, judge, split
from mavguide.app.sweep_exec import read_rows
from mavguide.app.sweep_spec import find_sweep, load_sweep, tasks_of


def test_the_shipped_grid_is_every_combination_of_the_issue() -> None:
    spec = load_sweep(find_sweep("grid"))
    table = cells(spec, [], holdout=True)
    assert len(table) == 81
    assert {(c["path"], c["speed_m_s"]) for c in table} == {
        (p, v) for p in ("circle", "figure8", "polyline") for v in (0.2, 0.5, 0.8)}
    assert {c["noise_pos_cm"] for c in table} == {0.5, 1.0, 2.0}
    assert {c["link_ms"] for c in table} == {0.0, 30.0, 60.0}
    assert sum(c["clean"] for c in table) == 9  # σ 0.5 cm, no link latency: one per path and speed
    assert all(c["fails"] == ["missing"] for c in table)  # nothing flown yet
    assert [t.variant for t in tasks_of(spec)[:3]] == ["NMPC", "LBSC", "paper"]
    data = {t.variant: t.data for t in tasks_of(spec)[:3]}
    assert data["paper"]["compensation"] == {"filter": False, "predict": False}
    assert "compensation" not in data["NMPC"]  # the daemon's defaults: the base names only its path
    assert data["NMPC"]["sim"] == {"uplink_delay_s": 0.0, "downlink_delay_s": 0.0, "uplink_jitter_s": 0.005,
                                   "downlink_jitter_s": 0.005, "local_position_rate_hz": 50.0}
    sets = split(table)
    assert sets.count("holdout") == 15
    held = {(c["path"], c["link_ms"], c["noise_pos_cm"]) for c, s in zip(table, sets, strict=True)
            if s == "holdout"}
    assert all(c["speed_m_s"] == 0.5 for c, s in zip(table, sets, strict=True) if s == "holdout")
    assert {p for p, _, _ in held} == {"circle", "figure8", "polyline"}


def _row(rmse: float, tv: float, *, floor: float = math.nan, fb: int = 0) -> dict[str, float]:
    return {"rmse_pos_m": rmse, "u_total_variation": tv, "rmse_estimate_pos_m": floor, "fallback_steps": fb}


def test_the_goal_of_a_cell() -> None:
    lbsc = _row(0.10, 10.0)
    assert judge(_row(0.030, 15.0, floor=0.005), lbsc, None, clean=False)["ok"]
    assert judge(_row(0.031, 15.0, floor=0.005), lbsc, None, clean=False)["fails"] == ["rmse"]
    assert judge(_row(0.030, 15.1, floor=0.005), lbsc, None, clean=False)["fails"] == ["tv"]
    assert judge(_row(0.030, 15.0, floor=0.005, fb=1), lbsc, None, clean=False)["fails"] == ["fallbacks"]
    # LBSC near the estimator-error floor: 1.2 x the floor is the allowance, not 0.3 x LBSC
    near = judge(_row(0.047, 9.0, floor=0.04), _row(0.05, 10.0), None, clean=False)
    assert near["allowed_rmse_m"] == pytest.approx(0.048)
    assert near["ok"]
    # clean cells: within 1.1 x the paper's settings' RMSE as well
    assert judge(_row(0.030, 15.0, floor=0.005), lbsc, _row(0.0275, 99.0), clean=True)["fails"] == []
    assert judge(_row(0.030, 15.0, floor=0.005), lbsc, _row(0.0270, 99.0), clean=True)["fails"] == ["clean"]
    assert judge(None, lbsc, None, clean=True)["fails"] == ["missing"]


def test_lbsc_near_the_floor_is_defined_where_the_two_clauses_meet() -> None:
    """LBSC is near the floor up to rmse_vs_floor / rmse_vs_lbsc = 4 floors: there the floor clause
    applies (1.2 x floor), beyond it 0.3 x LBSC; the allowance is continuous across the border and
    never below 0.3 x LBSC (a controller is never asked for less than the floor's 1.2 x near it)."""
    from mavguide.app.evaluate_grid import GOALS

    assert GOALS.near_floor == pytest.approx(4.0)
    floor = 0.01
    below = judge(_row(0.0, 1.0, floor=floor), _row(0.0399, 1.0), None, clean=False)
    above = judge(_row(0.0, 1.0, floor=floor), _row(0.0401, 1.0), None, clean=False)
    assert below["lbsc_near_floor"]
    assert not above["lbsc_near_floor"]
    assert below["allowed_rmse_m"] == pytest.approx(0.012)
    assert above["allowed_rmse_m"] == pytest.approx(0.01203)
    for lbsc_rmse in (0.005, 0.02, 0.039, 0.041, 0.2):
        j = judge(_row(0.0, 1.0, floor=floor), _row(lbsc_rmse, 1.0), None, clean=False)
        assert j["allowed_rmse_m"] >= 0.3 * lbsc_rmse - 1e-12
        assert j["allowed_rmse_m"] == pytest.approx(max(0.3 * lbsc_rmse, 1.2 * floor))
    # no floor known (a run without truth): 0.3 x LBSC alone
    assert judge(_row(0.0, 1.0), _row(0.05, 1.0), None, clean=False)["allowed_rmse_m"] == pytest.approx(0.015)


#: the [sim] link of a cell: ``d`` s each way, up to 5 ms jitter, 50 Hz telemetry
LINK = ("uplink_delay_s = {d}, downlink_delay_s = {d}, uplink_jitter_s = 0.005, downlink_jitter_s = 0.005, "
        "local_position_rate_hz = 50.0")


def test_a_small_grid_through_the_sweep_into_its_report(tmp_path: Path) -> None:
    """Two cells (no link, 60 ms each way) of a 1 m circle at 0.5 m/s, 6 s, the three variants
    through the sweep's runner; each cell's numbers are its rows' and the report is written."""
    sweep = tmp_path / "mini.toml"
    sweep.write_text(("""
[sweep]
name = "mini"
base = "default"
draws = 1
seed = 3
[sweep.set]
"truth.initial_state" = [0.0, 0.0, 1.5, 1.5708, 0.0, 0.0, 0.0, 0.0]
"truth.noise" = { pos_m = 0.01, vel_m_s = 0.02, yaw_rad = 0.01, yaw_rate_rad_s = 0.02 }
[sweep.grid]
"reference" = [{ CIRCLE }]
"sim" = [{ LINK0 }, { LINK60 }]
""" + NMPC_LBSC_VARIANTS + """[[sweep.variants]]
name = "paper"
set = { PAPER }
""").replace("CIRCLE", 'path = "circle", center_m = [-1.0, 0.0, 1.5], radius_m = [1.0, 1.0], speed = 0.5, '
            'duration_s = 6.0, origin = "absolute"')
       .replace("LINK0", LINK.format(d=0.0)).replace("LINK60", LINK.format(d=0.06))
       .replace("PAPER", '"controller.r_rate_diag" = [0.0, 0.0, 0.0, 0.0], "compensation.filter" = false, '
                '"compensation.predict" = false'))
    out = tmp_path / "out"
    assert evaluate.main(["grid", "--out", str(out), "--sweep", str(sweep), "--workers", "0"]) == 0
    rows = {(r["grid"], r["variant"]): r for r in read_rows(out)}
    assert len(rows) == 6
    table = json.loads((out / "grid.json").read_text())
    assert [(c["path"], c["speed_m_s"], c["link_ms"], c["clean"]) for c in table] == [
        ("circle", 0.5, 0.0, True), ("circle", 0.5, 60.0, False)]
    for c in table:
        nmpc = rows[(c["cell"], "NMPC")]
        assert c["rmse_m"] == nmpc["rmse_true_pos_m"]  # the truth's error, not the recorded one
        assert nmpc["rmse_true_pos_m"] != nmpc["rmse_pos_m"]
        assert c["lbsc_tv"] == rows[(c["cell"], "LBSC")]["u_total_variation"]
        assert c["floor_m"] == rows[(c["cell"], "NMPC")]["rmse_estimate_pos_m"]
        assert 0.0 < c["floor_m"] < c["rmse_m"]
        # the floor is the filter's estimate error: below the samples' own (the filter averages the
        # white 1 cm down; the simulated EKF's correlated error stays in both)
        assert c["floor_m"] < 0.9 * nmpc["rmse_telemetry_pos_m"]
        assert "missing" not in c["fails"]
    assert (out / "grid.png").stat().st_size > 10_000
    assert "| circle | 0.5 | 1 | 60 |" in (out / "grid.md").read_text()
