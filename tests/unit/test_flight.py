"""The one closed loop (mavguide_sim.flight.VirtualFlight): the daemon's GuidanceLoop against the
simulator's Simulation exchanging bytes over the [sim] link model on one virtual clock, scheduled
by mavguide.link.schedule (the daemon's own rules)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
from sim_pair import FLIGHT_BASE, assert_same_logs, merged

from mavguide import config
from mavguide.config import RunConfig, solve_timing
from mavguide.link.codec import MavlinkCodec
from mavguide.link.schedule import Deadlines
from mavguide_sim.bandwidth import frame_bytes_of
from mavguide_sim.flight import VirtualFlight
from mavguide_sim.scenarios import run_config, summarize

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

#: the integration tests' circle (sim_pair.FLIGHT_BASE), 4 s, N up to 12, over a lossy jittery link
#: and with the simulator's default EKF error
BASE: dict[str, Any] = merged(FLIGHT_BASE, {
    "horizon": {"n_max": 12}, "reference": {"duration_s": 4.0},
    "sim": {"uplink_delay_s": 0.02, "downlink_delay_s": 0.02, "uplink_jitter_s": 0.005,
            "downlink_jitter_s": 0.005, "downlink_loss": 0.05, "seed": 3}})
del BASE["sim"]["ekf_noise_pos_m"]


def _cfg(**over: dict[str, Any]) -> config.Config:
    return config.from_dict(merged(BASE, over))


def test_deadlines_skip_late_ticks_never_bunch() -> None:
    """The daemon's tick rule: next += δ; more than a period late skips the missed deadlines."""
    d = Deadlines(0.1, start_s=0.0)
    assert d.next(0.0) == (0.1, 0)
    assert d.next(0.25) == (0.2, 0)  # 0.05 s late: run it now (late, not skipped)
    t, skipped = d.next(0.75)        # 0.45 s past 0.3: 0.3..0.6 are skipped
    assert skipped == 4
    assert t == pytest.approx(0.7)
    assert d.next(0.7)[0] == pytest.approx(0.8)


@pytest.mark.parametrize("mode", ["fixed", "drawn"])
def test_a_modelled_solve_time_flies_bit_for_bit_the_same(tmp_path: Path, mode: str) -> None:
    """Same config and seeds, modelled solve time: the same guidance.csv and tlog, byte for byte,
    over a lossy jittery link (a drawn solve time moves the setpoints' send times: it shows)."""
    cfg = _cfg(virtual={"solve_time": mode, "seed": 5})
    a = VirtualFlight(cfg, out_dir=tmp_path / "a").run()
    b = VirtualFlight(cfg, out_dir=tmp_path / "b").run()
    assert a.exit_reason == b.exit_reason == "flight finished"
    assert a.run["steps"] > 30  # it engaged and guided
    assert_same_logs(tmp_path / "a", tmp_path / "b", ("guidance.csv", "flight.tlog", "truth.csv"))
    waits = [r.solve_wait_ms for r in a.records if r.action == "guide" and math.isfinite(r.solve_wait_ms)]
    if mode == "fixed":
        assert all(w == pytest.approx(5.0) for w in waits)
    else:
        assert len({round(w, 6) for w in waits}) > len(waits) // 2


def test_a_late_modelled_solve_flies_h_of_x_as_in_the_daemon() -> None:
    """A solve longer than the tick's wait: the tick flies h(x) at the end of its wait (the
    overran-cap reason, counted late), the result comes later; longer than δ, the next tick finds
    the worker busy and flies h(x) too (no job).  N shrinks (Algorithm 1 sees the late t_p)."""
    cfg = _cfg(virtual={"solve_time": "fixed", "solve_time_s": 0.15})
    _budget, wait_s = solve_timing(cfg)
    r = VirtualFlight(cfg).run()
    guided = [x for x in r.records if x.action == "guide"]
    assert len(guided) > 30
    assert all(x.fallback for x in guided)
    overran = [x for x in guided if "overran" in x.reason]
    busy = [x for x in guided if "busy" in x.reason]
    assert overran
    assert busy
    assert len(overran) + len(busy) == len(guided)
    assert all(x.solve_wait_ms == pytest.approx(wait_s * 1e3) for x in overran)
    assert r.summary["link"]["late_solves"] == len(overran)
    assert r.summary["link"]["busy_ticks"] == len(busy)
    assert min(x.horizon for x in guided) == cfg.horizon.n_min
    # every guided tick still sent its setpoint at most one wait after the tick: no gap
    assert r.summary["link"]["guided_setpoint_gap_s_max"] <= cfg.controller.dt_s + wait_s + 1e-9


def test_a_40_s_flight_in_seconds_of_cpu(tmp_path: Path) -> None:
    """A 40 s figure-8 through the one loop (the CPU it cost goes to measured.json, not asserted)."""
    cfg = _cfg(reference={"path": "figure8", "center_m": [0.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                          "speed": 0.3, "duration_s": 40.0})
    r = VirtualFlight(cfg).run()
    assert r.exit_reason == "flight finished"
    assert r.run["steps"] == pytest.approx(400, abs=2)
    assert r.run["fallback_steps"] == 0
    (tmp_path / "measured.json").write_text(json.dumps({
        "virtual_s": r.virtual_s, "cpu_s": r.cpu_s, "solves": r.extra["virtual"]["solves"],
        "solve_wall_s": r.extra["virtual"]["solve_wall_s"], "rmse_pos_m": r.run["rmse_pos_m"]}))


def test_cached_guidance_flies_exactly_like_a_fresh_one(tmp_path: Path) -> None:
    """A guidance law reused from the cache (a sweep worker's built solvers) flies the same
    guidance.csv, byte for byte, as a fresh one, also after flying another vehicle."""
    cfg = config.load(CONFIGS / "obstacle.toml")
    run = RunConfig(label="nmpc")
    cache: dict[Any, Any] = {}
    run_config(cfg, run, 4.0, cache=cache, out_dir=tmp_path / "first")
    other = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, gain_factor=0.8))
    run_config(other, run, 4.0, cache=cache)
    run_config(cfg, run, 4.0, cache=cache, out_dir=tmp_path / "again")
    run_config(cfg, run, 4.0, out_dir=tmp_path / "fresh")
    assert len(cache) == 1
    assert_same_logs(tmp_path / "first", tmp_path / "again")
    assert_same_logs(tmp_path / "first", tmp_path / "fresh")


def test_a_scenario_and_a_sweep_draw_fly_the_same_guidance_csv(tmp_path: Path) -> None:
    """A sweep's draw (its task config, through the sweep worker's run_task) and `mavguide
    scenario` on that draw's draws/ID.toml fly the same guidance.csv, byte for byte: one loop."""
    from mavguide.app import sweep as sw
    from mavguide.app.sweep_exec import run_task
    from mavguide_sim.scenarios import run_loaded

    text = """
[sweep]
name = "same"
base = "circle"
draws = 1
seed = 4
duration_s = 3.0
[sweep.random]
"truth.gain_factor" = { dist = "uniform", low = 0.8, high = 1.2 }
"sim.downlink_loss" = { dist = "uniform", low = 0.0, high = 0.1 }
[[sweep.variants]]
name = "NMPC"
run = { controller = "nmpc" }
"""
    path = tmp_path / "same.toml"
    path.write_text(text)
    (task,) = sw.tasks_of(sw.load_sweep(path))
    row = run_task(task)
    assert row["status"] == "ok", row
    cfg = config.from_dict(task.data, source="draw")
    run = cfg.scenario.runs[0]
    run_config(cfg, run, out_dir=tmp_path / "sweep")  # what run_task flew, with its logs written
    one = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, runs=(run,)))
    summary = run_loaded(one, tmp_path / "scenario", plots=False)
    assert summary["runs"][0]["rmse_pos_m"] == row["rmse_pos_m"]
    folder = next(p for p in (tmp_path / "scenario").iterdir() if p.is_dir())
    assert_same_logs(folder, tmp_path / "sweep")


def test_flight_summary_is_the_recorders_of_its_records(tmp_path: Path) -> None:
    """A scenario run's metrics are the daemon recorder's summary of the same records (the file
    it wrote, read back), not a second definition."""
    from mavguide.app.recorder import read_csv
    from mavguide.app.recorder import summarize as summarize_flight

    cfg = config.load(CONFIGS / "circle.toml")
    tr = run_config(cfg, RunConfig(label="x"), 6.0, out_dir=tmp_path / "x")
    back = summarize_flight(read_csv(tmp_path / "x" / "guidance.csv"), "x",
                            theta_end=cfg.reference.speed * 6.0)
    s = summarize(tr)
    for k in ("rmse_pos_m", "final_pos_err_m", "max_abs_u", "u_total_variation", "steps", "fallback_steps"):
        assert s[k] == pytest.approx(back[k], rel=1e-3, abs=1e-5), k  # the CSV keeps 6 digits
    assert s["steps"] == pytest.approx(60, abs=1)


def test_the_old_truth_link_key_names_the_new_ones() -> None:
    with pytest.raises(config.ConfigError, match=r"truth.link.*sim\] uplink_delay_s"):
        config.from_dict({"truth": {"link": {"enabled": True}}})


def test_a_serial_link_delays_each_frame_by_its_queue_and_bytes_on_the_virtual_clock() -> None:
    """``sim.baud``: a telemetry frame reaches the daemon at least its own bytes' time (baud / 10
    bytes/s, the vehicle's SerialTx) after the instant its time_boot_ms states, and a command's
    COMMAND_ACK at least the command's and the ACK's bytes after the command left (the uplink's
    line, as the simulator's server schedules both).  The link itself adds no delay here."""
    baud = 57600
    cfg = _cfg(sim={"baud": baud, "uplink_delay_s": 0.0, "downlink_delay_s": 0.0, "uplink_jitter_s": 0.0,
                    "downlink_jitter_s": 0.0, "downlink_loss": 0.0},
               reference={"duration_s": 2.0})
    codec_down, codec_up = MavlinkCodec(0, 0), MavlinkCodec(0, 0)
    lateness: list[float] = []  # arrival − (boot + time_boot_ms) − own bytes' time, s
    commands: dict[int, tuple[float, int]] = {}  # command id -> (sent at s, frame bytes)
    ack_margin: list[float] = []  # ACK arrival − command sent − both frames' bytes' time, s

    def down(data: bytes, t: float, _addr: object) -> None:
        for m in codec_down.feed(data):
            own_s = frame_bytes_of(m) / (baud / 10.0)
            if m.get_type() == "ATTITUDE":
                stamp = flight.sim.autopilot.t_boot + m.time_boot_ms / 1000.0
                lateness.append(t - stamp - own_s)
            elif m.get_type() == "COMMAND_ACK" and m.command in commands:
                sent, n = commands.pop(m.command)
                ack_margin.append(t - sent - (n / (baud / 10.0) + own_s))

    def up(data: bytes, t: float, _addr: object) -> None:
        for m in codec_up.feed(data):
            if m.get_type() == "COMMAND_LONG":
                commands.setdefault(m.command, (t, len(data)))

    flight = VirtualFlight(cfg, on_down=down, on_up=up)
    res = flight.run()
    assert res.run["steps"] > 5  # it engaged over the serial link
    assert len(lateness) > 50
    assert len(ack_margin) >= 2
    # time_boot_ms is floored to the ms: the stamp is at most 1 ms before the instant it was sent
    assert min(lateness) >= -1e-9, min(lateness)
    assert max(lateness) > 0.005  # frames queue behind each other (50 Hz ATTITUDE + LOCAL_POSITION_NED ...)
    assert min(ack_margin) >= -1e-9, ack_margin
