"""Recorder: .tlog readable by pymavlink with both directions, CSV rows, summary keys, PNG."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from mavguide.app.recorder import (
    CSV_HEADER,
    SUMMARY_KEYS,
    FlightRecorder,
    TickRecord,
    read_csv,
    read_ticks,
    summarize,
)
from mavguide.app.recorder import main as recorder_main
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.messages import heartbeat_message, hold_setpoint, setpoint_message


def _rec(t: float, err: float, *, action: str = "guide", fallback: bool = False, horizon: int = 7,
         wait_ms: float = 5.0) -> TickRecord:
    xr = np.array([t, 0.0, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    x = xr + np.array([err, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    return TickRecord(t_wall_s=t + 3.0, t_ref_s=t, phase="guiding", action=action, x=x, x_ref=xr,
                      u=np.array([0.5, -0.2, 0.0, 0.1]), horizon=horizon, solve_wait_ms=wait_ms,
                      t_p_ms=wait_ms - 0.5, status="ok", fallback=fallback, slack=0.0, lyapunov=1.0)


def test_tlog_opens_with_mavutil_and_holds_both_directions(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path)
    vehicle = MavlinkCodec(1, 1)
    companion = MavlinkCodec(1, 191)
    t0 = 1_700_000_000.0
    for i in range(5):
        rec.frame(vehicle.encode(mavlink2.MAVLink_local_position_ned_message(
            i * 33, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)), t0 + 0.1 * i)
        rec.frame(companion.encode(setpoint_message(hold_setpoint("body_ned"), target_system=1,
                                                    time_boot_ms=i * 100)), t0 + 0.1 * i + 0.01)
    rec.frame(companion.encode(heartbeat_message()), t0 + 1.0)
    rec.close(plot="none")
    mlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen: list[tuple[str, int, float]] = []
    while (m := mlog.recv_match()) is not None:
        seen.append((m.get_type(), m.get_srcComponent(), m._timestamp))
    types = [s[0] for s in seen]
    assert types.count("LOCAL_POSITION_NED") == 5
    assert types.count("SET_POSITION_TARGET_LOCAL_NED") == 5
    assert types.count("HEARTBEAT") == 1
    assert {s[1] for s in seen} == {1, 191}
    assert seen[0][2] == pytest.approx(t0, abs=1e-3)
    assert seen[-1][2] == pytest.approx(t0 + 1.0, abs=1e-3)


def test_summary_keys_and_values(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path, label="px4-circle")
    rec.tick(_rec(-1.0, 9.0, action="hold"))  # not guided: excluded
    for i in range(10):
        rec.tick(_rec(0.1 * i, 1.0 if i < 5 else 0.2, fallback=(i == 3), horizon=5 + i,
                      wait_ms=float(i + 1)))
    summary = rec.close({"link": {"bad": 0}})
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    run = on_disk["runs"][0]
    assert run["label"] == "px4-circle"
    assert set(SUMMARY_KEYS) <= set(run)
    assert run["steps"] == 10
    assert run["fallback_steps"] == 1
    assert run["rmse_pos_m"] == pytest.approx(0.2)      # second half only
    assert run["final_pos_err_m"] == pytest.approx(0.2)
    assert run["rmse_yaw_rad"] == pytest.approx(0.1)
    assert run["max_abs_u"] == pytest.approx(0.5)
    assert run["horizon_min"] == 5
    assert run["horizon_max"] == 14
    assert run["solve_ms_p50"] == pytest.approx(5.5)
    assert run["min_obstacle_clearance_m"] is None
    assert on_disk["link"] == {"bad": 0}
    rows = list(csv.reader((tmp_path / "guidance.csv").open()))
    assert rows[0] == CSV_HEADER
    assert len(rows) == 12
    png = (tmp_path / "flight.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_csv_reads_back_for_the_detached_plot(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path)
    sent = [_rec(0.1 * i, 0.3, fallback=(i == 2)) for i in range(4)]
    for r in sent:
        rec.tick(r)
    rec.close(plot="none")
    back = read_csv(tmp_path / "guidance.csv")
    assert [r.fallback for r in back] == [False, False, True, False]
    np.testing.assert_allclose(back[3].x, sent[3].x, rtol=1e-5)
    assert summarize(back)["rmse_pos_m"] == pytest.approx(summarize(sent)["rmse_pos_m"], rel=1e-5)
    ticks = read_ticks(tmp_path / "guidance.csv")  # what the detached renderer reads
    assert ticks.size == 4
    assert ticks["fallback"].tolist() == [False, False, True, False]
    np.testing.assert_allclose(ticks["x"][3], sent[3].x, rtol=1e-5)
    assert recorder_main([str(tmp_path)]) == 0
    assert (tmp_path / "flight.png").read_bytes()[:4] == b"\x89PNG"


def test_summary_without_guidance_is_empty_not_a_crash() -> None:
    s = summarize([_rec(0.0, 1.0, action="hold")])
    assert s["steps"] == 0
    assert s["rmse_pos_m"] is None
    assert not any(isinstance(v, float) and math.isnan(v) for v in s.values())


def test_flight_png_with_obstacles_and_certificate_renders_from_the_files(tmp_path: Path) -> None:
    """The obstacles reach summary.json (so the detached renderer draws their r_s too), the
    certificate columns survive the CSV, and flight.png renders both ways."""
    from mavguide.app.recorder import read_obstacles
    from mavguide.config import ObstacleConfig

    obs = (ObstacleConfig(shape="cylinder", center_m=(2.0, 1.0, 0.0), safe_radius_m=0.5),
           ObstacleConfig(center_m=(1.0, -1.0, 1.0), safe_radius_m=0.3, weight=100.0, sharpness=3.0))
    rec = FlightRecorder(tmp_path, obstacles=obs)
    for i in range(50):
        r = _rec(0.1 * i, 0.05)
        rec.tick(TickRecord(**{**{f: getattr(r, f) for f in r.__dataclass_fields__},
                               "cert_bound": 1.0 + i, "cert_scale": 0.5 if i % 7 == 0 else 1.0,
                               "clearance_m": 0.4}))
    rec.close(plot="inline")
    assert (tmp_path / "flight.png").stat().st_size > 10_000
    assert read_obstacles(tmp_path / "summary.json") == obs
    back = read_csv(tmp_path / "guidance.csv")
    assert [r.cert_bound for r in back] == [1.0 + i for i in range(50)]
    assert sum(r.cert_scale < 1.0 for r in back) == 8
    (tmp_path / "flight.png").unlink()
    assert recorder_main([str(tmp_path)]) == 0
    assert (tmp_path / "flight.png").exists()
    assert read_obstacles(tmp_path / "missing.json") == ()



def test_the_state_and_law_times_read_back_from_the_csv(tmp_path: Path) -> None:
    """``t_x_s`` (the reference time the logged state describes) and ``t_law_s`` (the one the
    command was computed for) survive guidance.csv, next to ``t_ref_s`` (the tick's)."""
    recs = [TickRecord(**{**{f: getattr(r, f) for f in r.__dataclass_fields__},
                          "t_x_s": r.t_ref_s - 0.05, "t_law_s": r.t_ref_s + 0.07})
            for r in (_rec(0.1 * i, 0.05) for i in range(20))]
    rec = FlightRecorder(tmp_path)
    for r in recs:
        rec.tick(r)
    rec.close(plot="none")
    assert CSV_HEADER[:4] == ["t_wall_s", "t_ref_s", "t_x_s", "t_law_s"]
    back = read_csv(tmp_path / "guidance.csv")
    assert [r.t_ref_s for r in back] == pytest.approx([r.t_ref_s for r in recs], abs=1e-4)
    assert [r.t_x_s for r in back] == pytest.approx([r.t_ref_s - 0.05 for r in recs], abs=1e-4)
    assert [r.t_law_s for r in back] == pytest.approx([r.t_ref_s + 0.07 for r in recs], abs=1e-4)


def test_lbsc_flight_png_has_no_horizon_axis(tmp_path: Path) -> None:
    """Under controller.law = "lbsc" (summary.json's ``law``) the error panel has no N axis
    (the baseline has no horizon) and says so; the NMPC's figure has it; the detached renderer
    reads the law back."""
    from mavguide.app.recorder import flight_figure, read_law

    recs = [TickRecord(**{**{f: getattr(r, f) for f in r.__dataclass_fields__}, "horizon": 0,
                          "status": "lbsc"}) for r in (_rec(0.1 * i, 0.05) for i in range(20))]

    def titles(law: str) -> tuple[int, list[str]]:
        fig = flight_figure(recs, law=law)
        return len(fig.axes), [ax.get_title() for ax in fig.axes]

    n_nmpc, t_nmpc = titles("nmpc")
    n_lbsc, t_lbsc = titles("lbsc")
    # 8 panels, the progress panel's twin dθ/dt axis, and the twin N axis only under the NMPC
    assert (n_nmpc, n_lbsc) == (10, 9)
    assert "progress along the path" in t_nmpc
    assert "progress along the path" in t_lbsc
    assert "error and horizon N" in t_nmpc
    assert "error (LBSC: no horizon)" in t_lbsc
    assert not any("horizon N" in t for t in t_lbsc)
    rec = FlightRecorder(tmp_path)
    for r in recs:
        rec.tick(r)
    rec.close({"law": "lbsc"}, plot="none")
    assert read_law(tmp_path / "summary.json") == "lbsc"
    assert read_law(tmp_path / "missing.json") == "nmpc"
    assert recorder_main([str(tmp_path)]) == 0
    assert (tmp_path / "flight.png").read_bytes()[:4] == b"\x89PNG"


def _summary_from_records(records: list[TickRecord], label: str, theta_end: float) -> dict[str, object]:
    """The in-memory computation summary.json used while the recorder kept every record."""
    from mavguide.control.metrics import progress_summary
    from mavguide.control.metrics import summarize as summarize_arrays

    g = [r for r in records if r.action == "guide"]
    out = summarize_arrays(
        [r.t_ref_s for r in g], [r.x for r in g], [r.x_ref for r in g], [r.u for r in g],
        fallback=[r.fallback for r in g], slack=[r.slack for r in g],
        clearance_m=[math.nan if r.clearance_m is None else r.clearance_m for r in g],
        solve_ms=[r.solve_wait_ms for r in g], horizon=[r.horizon for r in g], label=label)
    out["guided_s"] = float(g[-1].t_wall_s - g[0].t_wall_s)
    k0 = next(k for k, r in enumerate(records) if r.action == "guide")
    rest = records[k0:]
    out.update(progress_summary(
        [r.t_wall_s for r in rest], [r.contouring_m if r.action == "guide" else math.nan for r in rest],
        [r.lag_m if r.action == "guide" else math.nan for r in rest], [r.theta for r in rest], theta_end))
    return out


def test_a_flights_summary_is_the_in_memory_one_exactly(tmp_path: Path) -> None:
    """A short virtual flight (the daemon's loop against the simulator, obstacles so clearance is
    summarised): summary.json, from the recorder's scratch file, equals bit for bit the old
    computation over the records kept in memory; so does the summary of a flight without logs."""
    import dataclasses

    from mavguide import config
    from mavguide_sim.flight import VirtualFlight

    cfg = config.load(Path(__file__).resolve().parents[2] / "configs" / "circle.toml")
    ob = config.ObstacleConfig(shape="cylinder", center_m=(3.0, 3.0, 0.0), safe_radius_m=0.3)
    cfg = dataclasses.replace(cfg, obstacles=(ob,),
                              reference=dataclasses.replace(cfg.reference, duration_s=6.0, origin="engage"))
    theta_end = cfg.reference.speed * cfg.reference.duration_s
    res = VirtualFlight(cfg, label="x", out_dir=tmp_path / "x", plot=True).run()
    assert sum(r.action == "guide" for r in res.records) > 20
    want = _summary_from_records(res.records, "x", theta_end)
    assert want["min_obstacle_clearance_m"] is not None
    on_disk = json.loads((tmp_path / "x" / "summary.json").read_text())["runs"][0]
    assert json.dumps(on_disk, sort_keys=True) == json.dumps(want, sort_keys=True)
    assert (tmp_path / "x" / "flight.png").stat().st_size > 10_000
    # no logs, no records kept: the same numbers from the temporary spool
    bare = VirtualFlight(cfg, label="x", keep_records=False).run()
    assert bare.records == []
    assert json.dumps(bare.run, sort_keys=True) == json.dumps(want, sort_keys=True)


def test_the_recorder_holds_no_tick_in_memory(tmp_path: Path) -> None:
    """Python memory after 4 000 more ticks is what it was after 1 000 (each record, ~1.3 kB, is
    written and let go); summary.json still counts all 5 000."""
    import gc
    import tracemalloc

    rec = FlightRecorder(tmp_path)
    tracemalloc.start()
    try:
        for i in range(1000):
            rec.tick(_rec(0.01 * i, 0.1))
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        for i in range(1000, 5000):
            rec.tick(_rec(0.01 * i, 0.1))
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 50_000, grown  # kept records: 4 000 × ~1.3 kB ≈ 5 MB
    assert rec.close(plot="none")["runs"][0]["steps"] == 5000


def _records_with_edge_values() -> list[TickRecord]:
    rng = np.random.default_rng(5)
    out = []
    specials = [math.nan, math.inf, -math.inf, -0.0, 0.0, 1e-300, 123456789.0, 1e-7, -2.5]
    for k in range(200):
        def v() -> float:
            if rng.random() < 0.3:
                return float(rng.choice(specials))
            return float(rng.normal() * 10.0 ** int(rng.integers(-6, 7)))

        def arr(n: int) -> np.ndarray:
            return np.array([v() for _ in range(n)])

        out.append(TickRecord(
            t_wall_s=v(), t_ref_s=v(), phase="guiding", action=("guide", "hold")[k % 2], x=arr(8),
            x_ref=arr(8), u=arr(4), horizon=int(rng.integers(0, 60)), solve_wait_ms=v(), t_p_ms=v(),
            status="ok, or not", fallback=bool(k % 3 == 0), slack=v(), lyapunov=v(),
            clearance_m=None if k % 4 == 0 else v(), reason="solver raised: a, b" if k % 5 == 0 else "",
            cert_bound=v(), cert_scale=v(), t_x_s=v(), t_law_s=v(), theta=v(), v_theta=v(),
            contouring_m=v(), lag_m=v(), cert_v1=v(), t_horizon_ms=v()))
    return out


def test_the_csv_row_and_the_spool_row_are_the_per_field_forms() -> None:
    """guidance.csv's row (one %-format) is the f"{v:.6g}" per field it replaced; the spool's packed
    row is the TICK_DTYPE structured row's bytes."""
    from mavguide.app.recorder import TICK_DTYPE, _tick_bytes, _tick_tuple

    def f(v: float) -> str:
        return f"{v:.6g}"

    for r in _records_with_edge_values():
        want = ([f"{r.t_wall_s:.4f}", f"{r.t_ref_s:.4f}", f"{r.t_x_s:.4f}", f"{r.t_law_s:.4f}", r.phase,
                 r.action] + [f(v) for v in r.x.tolist()] + [f(v) for v in r.x_ref.tolist()]
                + [f(v) for v in r.u.tolist()]
                + [r.horizon, f(r.solve_wait_ms), f(r.t_p_ms), r.status, int(r.fallback), f(r.slack),
                   f(r.lyapunov), "" if r.clearance_m is None else f(r.clearance_m), r.reason,
                   f(r.cert_bound), f(r.cert_scale), f(r.theta), f(r.v_theta), f(r.contouring_m),
                   f(r.lag_m), f(r.cert_v1), f(r.t_horizon_ms)])
        assert r.row() == want
        row = np.zeros(1, dtype=TICK_DTYPE)
        row[0] = _tick_tuple(r)
        assert _tick_bytes(r) == row.tobytes()


def test_ctrl_c_while_drawing_hands_the_figure_to_a_process(tmp_path: Path) -> None:
    """A real SIGINT delivered inside the inline drawing (the daemon's finish: the signal handlers
    are gone by then, so Python raises KeyboardInterrupt there) does not escape the close: the
    summary and the logs are written, the scratch spool is gone, and a separate process renders
    flight.png, whole (no torn file and no leftover ``.part``)."""
    import signal
    import sys
    import threading
    import time
    import types

    if threading.current_thread() is not threading.main_thread():
        pytest.fail("signals reach the main thread only; this test must run there")
    rec = FlightRecorder(tmp_path)
    for i in range(40):
        rec.tick(_rec(0.1 * i, 0.05))
    fired: list[str] = []

    def hook(frame: types.FrameType, event: str, arg: object) -> None:
        if event == "call" and not fired and frame.f_code.co_name == "savefig":
            fired.append(frame.f_code.co_filename)
            signal.raise_signal(signal.SIGINT)

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.setprofile(hook)
    try:
        summary = rec.close({"law": "nmpc"}, plot="inline")
    except KeyboardInterrupt:
        pytest.fail("the Ctrl-C escaped the recorder's close")
    finally:
        sys.setprofile(None)
        signal.signal(signal.SIGINT, previous)
    assert fired, "the drawing never reached savefig"
    assert summary["runs"][0]["steps"] == 40
    assert json.loads((tmp_path / "summary.json").read_text())["runs"][0]["steps"] == 40
    assert len(read_csv(tmp_path / "guidance.csv")) == 40
    png = tmp_path / "flight.png"
    deadline = time.monotonic() + 120.0  # a hang guard for the renderer process, not a speed bound
    while not png.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[-8:-4] == b"IEND"  # the last chunk: the file is whole
    assert not (tmp_path / "flight.png.part").exists()
