"""The section-5 scenarios, in-process: each summary shows what the paper claims, or the test
documents where this implementation diverges from it.

The runs are the shipped configs (``configs/*.toml``), full length (each takes a few seconds).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from flights_cache import fly

from mavguide import config
from mavguide.config import RunConfig
from mavguide_sim.scenarios import SUMMARY_KEYS, RunTrace, run_config, run_scenario, summarize

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _runs(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {r["label"]: r for r in summary["runs"]}


@pytest.fixture(scope="module")
def circle(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("circle")
    return run_scenario(CONFIGS / "circle.toml", out), out


def test_circle_writes_summary_trace_and_figures(circle: tuple[dict[str, Any], Path]) -> None:
    summary, out = circle
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for run in on_disk["runs"]:
        assert set(SUMMARY_KEYS) <= set(run), set(SUMMARY_KEYS) - set(run)
        assert run["steps"] == 400  # guided ticks over the 40 s reference (δ = 0.1 s)
        assert (out / run["label"].replace(" ", "_").replace("(", "").replace(")", "").replace("=", "_")
                ).exists() or any(p.is_dir() for p in out.iterdir())
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 400
    for name in ("trajectory.png", "states.png", "inputs.png", "errors.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(data) > 10_000


def test_circle_nmpc_tracks_better_than_lbsc_and_uses_the_box(circle: tuple[dict[str, Any], Path]) -> None:
    """Section 5.2: both converge; NMPC outperforms LBSC and uses the allowed input (Figs 2–4)."""
    runs = _runs(circle[0])
    nmpc, lbsc = runs["NMPC (N = 7)"], runs["LBSC"]
    assert nmpc["final_pos_err_m"] < 0.02
    assert lbsc["final_pos_err_m"] < 0.1
    assert nmpc["rmse_pos_m"] < 0.2 * lbsc["rmse_pos_m"]
    assert nmpc["max_abs_u"] <= 1.0 + 1e-9
    assert lbsc["max_abs_u"] <= 1.0 + 1e-9
    assert nmpc["fallback_steps"] == 0
    assert nmpc["slack_max"] < 1e-6


def test_circle_lbsc_does_not_use_the_full_translational_box() -> None:
    """Fig. 4: 'the LBSC cannot fully take advantage of the allowed control input'."""
    cfg = config.load(CONFIGS / "circle.toml")
    nmpc = run_config(cfg, RunConfig(label="nmpc"), duration_s=5.0)
    lbsc = run_config(cfg, RunConfig(label="lbsc", controller="lbsc"), duration_s=5.0)
    assert np.max(np.abs(nmpc.command[:, 0:3])) == pytest.approx(1.0)
    assert np.max(np.abs(lbsc.command[:, 0:3])) < 0.8


@pytest.fixture(scope="module")
def sinusoid() -> dict[str, Any]:
    """run_loaded's summary of configs/sinusoid-wind.toml, its runs flown through the flights cache
    (test_nmpc flies its N = 1 run too)."""
    cfg = config.load(CONFIGS / "sinusoid-wind.toml")
    return {"scenario": cfg.scenario.name, "runs": [summarize(fly(cfg, run)) for run in cfg.scenario.runs]}


def test_sinusoid_nmpc_rejects_gusts_better_than_lbsc_and_short_horizons(sinusoid: dict[str, Any]) -> None:
    """Fig. 5: NMPC (N = 7) converges under gusts + 30 % gain error; LBSC and N = 2 show more error."""
    runs = _runs(sinusoid)
    n7, n2, lbsc = runs["NMPC (N = 7)"], runs["NMPC (N = 2)"], runs["LBSC"]
    assert n7["rmse_pos_m"] < n2["rmse_pos_m"] < lbsc["rmse_pos_m"]
    assert n7["rmse_pos_m"] < 0.6 * lbsc["rmse_pos_m"]
    assert n7["final_pos_err_m"] < 0.02


def test_sinusoid_stability_constraint_rescues_a_short_horizon(sinusoid: dict[str, Any]) -> None:
    """Fig. 5's claim, reproduced at N = 1 (not N = 2): without (7e) the loop diverges.

    Divergence from the paper, documented: with the terminal state cost of (8a) (its sum
    runs to i = N) our N = 2 is stable with or without (7e) — the constraint never binds
    there — so the two N = 2 runs coincide.  At N = 1 the unconstrained NMPC diverges and
    (7e) keeps the error bounded, which is the paper's qualitative point.
    """
    runs = _runs(sinusoid)
    with_c, without = runs["NMPC (N = 1)"], runs["NMPC (N = 1), no stability constraint"]
    assert without["rmse_pos_m"] > 1.0
    assert with_c["rmse_pos_m"] < 0.3
    n2c, n2 = runs["NMPC (N = 2)"], runs["NMPC (N = 2), no stability constraint"]
    assert n2["rmse_pos_m"] == pytest.approx(n2c["rmse_pos_m"], rel=1e-3)


def _shipped_traces(name: str) -> tuple[config.Config, list[RunTrace]]:
    """``configs/NAME.toml`` and the traces of its runs, flown through the flights cache (a second
    call, from this module or another, flies nothing)."""
    cfg = config.load(CONFIGS / f"{name}.toml")
    return cfg, [fly(cfg, run) for run in cfg.scenario.runs]


def _shipped_summary(name: str) -> dict[str, Any]:
    """run_loaded's summary of ``configs/NAME.toml`` (no files), from :func:`_shipped_traces`."""
    cfg, traces = _shipped_traces(name)
    return {"scenario": cfg.scenario.name, "runs": [summarize(tr) for tr in traces]}


@pytest.fixture(scope="module")
def obstacle() -> dict[str, Any]:
    return _shipped_summary("obstacle")


def test_obstacle_penalty_keeps_the_vehicle_out_of_r_s(obstacle: dict[str, Any]) -> None:
    """Section 5.3 / Fig. 7: at v_t = 0.6 the vehicle enters r_s without the penalty, not with it."""
    runs = _runs(obstacle)
    assert runs["v_t = 0.6, no penalty"]["min_obstacle_clearance_m"] < 0.0
    assert runs["v_t = 0.6, penalty"]["min_obstacle_clearance_m"] > 0.0
    assert runs["v_t = 0.3, penalty"]["min_obstacle_clearance_m"] > 0.0
    assert runs["v_t = 0.3, no penalty"]["min_obstacle_clearance_m"] > 0.0
    for r in obstacle["runs"]:
        assert r["final_pos_err_m"] < 0.05, r["label"]
        assert r["fallback_steps"] == 0


def test_obstacle_clearances_keep_the_papers_ordering(obstacle: dict[str, Any]) -> None:
    """Figs 7-8's ordering of the four runs' clearances: the penalty raises the clearance at each
    speed, the faster run without it passes closer than the slower one and is the only run inside r_s."""
    clr = {label: r["min_obstacle_clearance_m"] for label, r in _runs(obstacle).items()}
    for v in ("0.3", "0.6"):
        assert clr[f"v_t = {v}, penalty"] > clr[f"v_t = {v}, no penalty"], v
    assert clr["v_t = 0.6, no penalty"] < 0.0 < clr["v_t = 0.3, no penalty"]
    assert clr["v_t = 0.6, no penalty"] == min(clr.values())


@pytest.mark.parametrize("name", ["obstacle", "gap"])
def test_section5_runs_start_where_the_config_puts_the_vehicle(name: str) -> None:
    """The obstacle and gap runs start off the origin ((0.3, 0) and (0, 0.6), ``truth.initial_state``)
    and their paths and obstacles are absolute: every run's first guided tick measures the vehicle
    at that start, so the daemon flies the paper's start, not the start shifted by itself.  When the
    simulated EKF's origin was put at the start (sim.origin_offset_m = (0, 0)), the daemon measured
    (0, 0) there and both scenarios' rows moved (the obstacle at v_t = 0.6 without the penalty
    entered r_s by 0.038 m instead of 0.107 m); this fails on that tree."""
    cfg, traces = _shipped_traces(name)
    start = np.asarray(cfg.truth.initial_state[0:3], dtype=float)
    assert np.hypot(start[0], start[1]) > 0.25   # the scenario starts off the origin
    for tr in traces:
        np.testing.assert_allclose(tr.state[0, 0:3], start, atol=0.01, err_msg=tr.label)


@pytest.fixture(scope="module")
def gap() -> dict[str, Any]:
    return _shipped_summary("gap")


def test_gap_nmpc_avoids_the_post_and_returns_to_the_line(gap: dict[str, Any]) -> None:
    """Section 5.4 in simulation: the offset line runs inside a post's r_s; NMPC keeps out of it."""
    runs = _runs(gap)
    for label in ("NMPC, penalty", "NMPC, penalty, no (7e)"):
        assert runs[label]["min_obstacle_clearance_m"] > 0.0, label
        assert runs[label]["final_pos_err_m"] < 0.05, label
    assert runs["NMPC, no penalty"]["min_obstacle_clearance_m"] < 0.0
    assert runs["LBSC"]["min_obstacle_clearance_m"] < 0.0


def test_gap_contraction_constraint_makes_the_first_input_chatter(gap: dict[str, Any]) -> None:
    """Finding, not in the paper: while the penalty pushes the vehicle off the line, (7e) binds
    at every tick and û₀ alternates; without (7e) the same avoidance is smooth, and so it is
    with the default discrete certificate, which the (7e) commands violate."""
    runs = _runs(gap)
    paper, free = runs["NMPC, penalty, paper (7e)"], runs["NMPC, penalty, no (7e)"]
    default = runs["NMPC, penalty"]
    assert paper["u_total_variation"] > 20.0 * free["u_total_variation"]
    assert paper["max_abs_u"] == pytest.approx(1.0)
    assert paper["certificate_model_violations"] > 10
    assert default["u_total_variation"] < 0.1 * paper["u_total_variation"]
    assert default["certificate_model_violations"] == 0


def test_default_certificate_smooth_and_certified_in_every_scenario(
        circle: tuple[dict[str, Any], Path], sinusoid: dict[str, Any], obstacle: dict[str, Any],
        gap: dict[str, Any]) -> None:
    """Default stability mode: no run's command violates its certificate; every run, N = 1
    included (this project's degenerate horizon, README), has input total variation ≤ 10 (issue 11)."""
    for summary in (circle[0], sinusoid, obstacle, gap):
        for r in summary["runs"]:
            if r["controller"] != "nmpc" or "no (7e)" in r["label"] or "no stability" in r["label"]:
                continue
            if "paper" in r["label"]:
                continue
            assert r["certificate_model_violations"] == 0, r["label"]
            assert r["u_total_variation"] <= 10.0, r["label"]


def test_summary_rmse_is_over_the_second_half() -> None:
    cfg = config.load(CONFIGS / "obstacle.toml")
    tr = run_config(cfg, RunConfig(label="x"), duration_s=4.0)
    tr.state[: len(tr.t_s) // 2, 0] += 100.0  # a huge error in the first half only
    s = summarize(tr)
    assert s["rmse_pos_m"] < 1.0
    tr.state[-1, 0] += 3.0
    assert summarize(tr)["rmse_pos_m"] > s["rmse_pos_m"]


def test_true_rmse_reads_the_truth_at_the_instant_the_logged_reference_describes() -> None:
    """A record's ``x_ref`` is the reference at ``t_x_s`` (the instant its measured state
    describes, a telemetry age before the tick): a vehicle exactly on the reference has a true RMSE
    of 0, not speed x age (0.5 m/s x 80 ms = 4 cm of along-track error read at the tick)."""
    from mavguide.link.loop import TickRecord
    from mavguide_sim.scenarios import _true_rmse
    from mavguide_sim.simulation import TruthRow

    cfg = config.from_dict({"reference": {"origin": "absolute"}})
    v, age, engaged = 0.5, 0.08, 2.0

    def on_path(t_s: float) -> np.ndarray:  # the reference and the vehicle: x = v (t - engaged)
        return np.array([v * (t_s - engaged), 0.0, 1.5, 0.0, v, 0.0, 0.0, 0.0])

    truth = [TruthRow(t_s=0.02 * k, state=on_path(0.02 * k), command=np.zeros(4), wind_enu_m_s=np.zeros(3),
                      mode="OFFBOARD", armed=True) for k in range(1, 1000)]
    recs = [TickRecord(t_wall_s=engaged + 0.1 * k, t_ref_s=0.1 * k, t_x_s=0.1 * k - age, phase="path",
                       action="guide", x=on_path(engaged + 0.1 * k - age),
                       x_ref=on_path(engaged + 0.1 * k - age), u=np.zeros(4)) for k in range(1, 100)]
    assert _true_rmse(recs, truth, cfg) == pytest.approx(0.0, abs=1e-9)
    late = [dataclasses.replace(r, x_ref=on_path(engaged + r.t_x_s - 0.1)) for r in recs]  # 0.1 s behind
    assert _true_rmse(late, truth, cfg) == pytest.approx(v * 0.1, rel=1e-6)


def test_the_estimate_floor_is_the_daemons_own_estimate_not_the_measured_sample() -> None:
    """``rmse_estimate_pos_m`` (the quality grid's estimator-error floor) is the error of the
    position the daemon believes (the filter's, ``est_pos_m`` at ``t_est_s``), not of the measured
    sample (``x`` at ``t_x_s``, white noise included: ``rmse_telemetry_pos_m``).  Here the samples
    are 3 cm off and the estimate 1 cm, at its own (later) instant."""
    from mavguide.link.loop import TickRecord
    from mavguide_sim.scenarios import _estimate_floor
    from mavguide_sim.simulation import TruthRow

    cfg = config.from_dict({"reference": {"origin": "absolute"}})
    v, age, engaged = 0.5, 0.08, 2.0

    def on_path(t_s: float) -> np.ndarray:
        return np.array([v * (t_s - engaged), 0.0, 1.5, 0.0, v, 0.0, 0.0, 0.0])

    truth = [TruthRow(t_s=0.02 * k, state=on_path(0.02 * k), command=np.zeros(4), wind_enu_m_s=np.zeros(3),
                      mode="OFFBOARD", armed=True) for k in range(1, 1000)]
    est_off, x_off = np.array([0.0, 0.01, 0.0]), np.array([0.0, 0.03, 0, 0, 0, 0, 0, 0])
    recs = []
    for k in range(1, 100):
        t_x, t_est = 0.1 * k - age, 0.1 * k - age + 0.01  # the filter's time: a later ATTITUDE's
        est = on_path(engaged + t_est)[0:3] + est_off
        recs.append(TickRecord(t_wall_s=engaged + 0.1 * k, t_ref_s=0.1 * k, t_x_s=t_x, phase="path",
                               action="guide", x=on_path(engaged + t_x) + x_off,
                               x_ref=on_path(engaged + t_x), u=np.zeros(4),
                               est_pos_m=(float(est[0]), float(est[1]), float(est[2])), t_est_s=t_est))
    assert _estimate_floor(recs, truth, cfg, engaged) == pytest.approx(0.01, rel=1e-6)
    assert _estimate_floor(recs, truth, cfg, engaged, measured=True) == pytest.approx(0.03, rel=1e-6)
