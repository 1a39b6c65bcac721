"""The companion's parameter protocol, STATUSTEXT, NAMED_VALUE_FLOAT and heartbeat, through the
daemon's real loop on a virtual clock: a ground station's frames (system 255) come in from the
vehicle's address (a router such as MAVProxy forwards them), every answer is decoded."""

from __future__ import annotations

import dataclasses
import math
import struct
import tomllib
from typing import Any

import numpy as np
import pytest

from mavguide.config import ControllerConfig, ObstacleConfig, ReferenceConfig, from_dict
from mavguide.control.runtime import RuntimeParams
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.loop import run_job
from mavguide.link.params import COMPONENT_ID, SEND_BURST, SEND_RATE_HZ, param_table
from mavguide.link.statustext import STATUSTEXT_LEN, StatusText
from tests.unit.test_loop import ARMED, BASE, PX4_POSCTL, VEH_ADDR, Bench, config, setpoints

GCS = MavlinkCodec(255, 190)
WITH_OBSTACLE = {"obstacles": [{"shape": "cylinder", "center_m": [3.0, 3.0, 0.0], "safe_radius_m": 0.3,
                                "weight": 2000.0, "sharpness": 20.0},
                               {"center_m": [9.0, 9.0, 9.0], "weight": 0.0}]}


class GcsBench(Bench):
    """The loop's bench with a ground station on the same address."""

    def gcs(self, msg: Any) -> list[Any]:
        return self.take(self.loop.datagram_received(GCS.encode(msg), VEH_ADDR, self.t))

    def param_set(self, name: str, value: float, ptype: int = mavlink2.MAV_PARAM_TYPE_REAL32,
                  comp: int = COMPONENT_ID) -> list[Any]:
        return self.gcs(mavlink2.MAVLink_param_set_message(1, comp, name.encode(), value, ptype))


def _bench(**over: Any) -> GcsBench:
    data = {k: dict(v) for k, v in BASE.items()}
    data.update(WITH_OBSTACLE)
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    b = GcsBench(from_dict(data))
    b.heartbeat()  # the vehicle is known: our answers have an address and its system id
    return b


def _of(msgs: list[Any], mtype: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == mtype]


def _joined(msgs: list[Any]) -> list[tuple[int, str]]:
    """STATUSTEXTs with their chunks (same non-zero id) joined, in order of the first chunk."""
    out: list[list[Any]] = []
    open_ids: dict[int, list[Any]] = {}
    for m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            out.append([m.severity, m.text])
        elif m.chunk_seq == 0 or m.id not in open_ids:
            open_ids[m.id] = [m.severity, m.text]
            out.append(open_ids[m.id])
        else:
            open_ids[m.id][1] += m.text
    return [(int(sev), str(text)) for sev, text in out]


def _texts(b: Bench) -> list[tuple[int, str]]:
    return _joined([m for _t, m, _a in b.sent])


def test_table_names_keys_and_ranges_come_from_the_config() -> None:
    cfg = from_dict({**WITH_OBSTACLE})
    table = param_table(cfg)
    names = [r.name for r in table]
    assert len(set(names)) == len(names)
    assert all(len(n) <= 16 for n in names)
    assert names[:8] == ["MG_Q_X", "MG_Q_Y", "MG_Q_Z", "MG_Q_YAW", "MG_Q_U", "MG_Q_V", "MG_Q_W", "MG_Q_R"]
    assert "MG_OB1_LAM" in names
    assert "MG_OB2_LAM" not in names  # configured with weight 0: not in the problem
    md = {f.name: f.metadata for f in dataclasses.fields(ControllerConfig)}
    q = next(r for r in table if r.name == "MG_Q_X")
    assert (q.key, q.bounds) == ("controller.q_diag[0]", {"ge": md["q_diag"]["ge"], "le": md["q_diag"]["le"]})
    r = next(r for r in table if r.name == "MG_R_YAW")
    assert (r.key, r.bounds["gt"]) == ("controller.r_diag[3]", 0.0)
    k = next(r for r in table if r.name == "MG_OB1_K")
    omd = {f.name: f.metadata for f in dataclasses.fields(ObstacleConfig)}
    assert (k.key, k.bounds) == ("obstacles[0].sharpness", {"gt": omd["sharpness"]["gt"],
                                                            "le": omd["sharpness"]["le"]})
    sp = next(r for r in table if r.name == "MG_SPEED")
    rmd = {f.name: f.metadata for f in dataclasses.fields(ReferenceConfig)}
    assert sp.bounds == {"gt": rmd["speed"]["gt"], "le": 2.0 * cfg.reference.speed}
    assert table[-1].name == "MG_SAVE"
    assert table[-1].kind == "INT32"


def test_list_sends_every_value_with_count_and_index_paced_over_ticks() -> None:
    b = _bench()
    first = _of(b.gcs(mavlink2.MAVLink_param_request_list_message(1, 0)), "PARAM_VALUE")  # broadcast
    n = len(b.loop.gcs.params.table)
    assert 0 < len(first) <= 10 < n  # a burst of at most 10, the rest over the next ticks
    values = list(first)
    for _ in range(5):
        values += _of(b.step()[0], "PARAM_VALUE")
    assert [m.param_index for m in values] == list(range(n))
    assert {m.param_count for m in values} == {n}
    assert all(m.get_srcComponent() == COMPONENT_ID and m.get_srcSystem() == 1 for m in values)
    got = {m.param_id: m.param_value for m in values}
    c = b.cfg.controller
    assert got["MG_Q_X"] == pytest.approx(c.q_diag[0])
    assert got["MG_R_Z"] == pytest.approx(c.r_diag[2])
    assert got["MG_SPEED"] == pytest.approx(b.cfg.reference.speed)
    assert got["MG_OB1_K"] == pytest.approx(20.0)
    assert {m.param_type for m in values if m.param_id != "MG_SAVE"} == {mavlink2.MAV_PARAM_TYPE_REAL32}


@pytest.mark.parametrize("rate_hz", [10.0, 50.0, 100.0])
def test_a_list_is_paced_in_time_whatever_the_control_rate(rate_hz: float) -> None:
    """A list request's PARAM_VALUEs go out at SEND_RATE_HZ after a burst of SEND_BURST at every
    control rate (10 per tick was 100/s at 10 Hz, but at 50 or 100 Hz the whole table within one
    tick of the request: the burst a radio link cannot carry)."""
    dt = 1.0 / rate_hz
    b = _bench(controller={"dt_s": dt})
    n = len(b.loop.gcs.params.table)
    t0 = b.t
    sent = [(b.t, m) for m in _of(b.gcs(mavlink2.MAVLink_param_request_list_message(1, 0)), "PARAM_VALUE")]
    while len(sent) < n and b.t < t0 + 2.0:
        b.t += dt
        b.telemetry()
        sent += [(b.t, m) for m in _of(b.tick()[0], "PARAM_VALUE")]
    assert [m.param_index for _t, m in sent] == list(range(n))
    for k, (t, _m) in enumerate(sent, 1):
        assert k <= SEND_BURST + SEND_RATE_HZ * (t - t0) + 1e-6, (k, t - t0)
    assert sent[-1][0] - t0 <= (n - SEND_BURST) / SEND_RATE_HZ + dt + 1e-9  # and no slower


def test_read_by_name_and_by_index_and_unknown_is_ignored() -> None:
    b = _bench()
    by_name = _of(b.gcs(mavlink2.MAVLink_param_request_read_message(1, COMPONENT_ID, b"MG_R_Y", -1)),
                  "PARAM_VALUE")
    assert [(m.param_id, m.param_index) for m in by_name] == [("MG_R_Y", 9)]
    by_index = _of(b.gcs(mavlink2.MAVLink_param_request_read_message(1, COMPONENT_ID, b"", 3)), "PARAM_VALUE")
    assert [m.param_id for m in by_index] == ["MG_Q_YAW"]
    assert b.gcs(mavlink2.MAVLink_param_request_read_message(1, COMPONENT_ID, b"NOPE", -1)) == []
    # addressed to the autopilot: not ours
    assert b.gcs(mavlink2.MAVLink_param_request_read_message(1, 1, b"MG_R_Y", -1)) == []
    assert b.gcs(mavlink2.MAVLink_param_request_list_message(2, 0)) == []  # another system


def test_accepted_set_echoes_and_applies_from_the_next_tick_without_a_rebuild() -> None:
    b = _bench(horizon={"adaptive": False})
    b.engage()
    b.step()
    builds = b.worker.nmpc.builds if b.worker.nmpc else -1
    start = b.loop.tick(b.t)  # a tick in progress when the set arrives
    b.take(start.transmits)
    echo = _of(b.param_set("MG_Q_X", 250.0), "PARAM_VALUE")
    assert [(m.param_id, m.param_value) for m in echo] == [("MG_Q_X", 250.0)]
    assert start.job is not None
    assert start.job.params is not None
    assert start.job.params.q_diag[0] == b.cfg.controller.q_diag[0]
    b.loop.solve_finished(start.job.job_id, run_job(start.job, b.worker), 0.01, "", b.t + 0.01)
    b.loop.finish_tick(b.t + 0.01)
    b.t += 0.1
    _msgs, _end, job = b.step()
    assert job is not None
    assert job.params is not None
    assert job.params.q_diag[0] == 250.0
    assert (b.worker.nmpc.builds if b.worker.nmpc else -1) == builds
    said = f"MG_Q_X {b.cfg.controller.q_diag[0]:g} -> 250"  # the old value is the configured one
    assert any(sev == mavlink2.MAV_SEVERITY_INFO and said in t for sev, t in _texts(b))


@pytest.mark.parametrize(("name", "value", "why"), [
    ("MG_R_X", 0.0, "> 0"), ("MG_Q_Z", -1.0, ">= 0"), ("MG_Q_Z", 2e7, "<= 1e+07"),
    ("MG_SPEED", 0.61, "<= 0.6"), ("MG_OB1_K", 8000.0, "700"), ("MG_Q_U", math.nan, ">= 0"),
])
def test_refused_set_echoes_the_old_value_and_names_the_range(name: str, value: float, why: str) -> None:
    b = _bench()
    before = b.loop.params
    old = next(m.param_value for m in _of(b.gcs(mavlink2.MAVLink_param_request_read_message(
        1, COMPONENT_ID, name.encode(), -1)), "PARAM_VALUE"))
    msgs = b.param_set(name, value)
    echo = _of(msgs, "PARAM_VALUE")
    assert [(m.param_id, m.param_value) for m in echo] == [(name, old)]
    assert b.loop.params is before
    ((sev, text),) = _joined(msgs)
    assert sev == mavlink2.MAV_SEVERITY_WARNING
    assert name in text
    assert why in text


def test_speed_change_in_flight_keeps_the_reference_continuous_and_the_path_end() -> None:
    b = _bench(horizon={"adaptive": False})
    b.engage()
    for _ in range(10):
        b.step()
    t_ref = b.loop.reference_time_s(b.t)
    v0 = b.cfg.reference.speed
    b.param_set("MG_SPEED", 2.0 * v0)
    p = b.loop.params
    assert p.speed == 2.0 * v0
    assert p.theta(t_ref) == pytest.approx(v0 * t_ref, abs=1e-12)
    theta_end = v0 * b.cfg.reference.duration_s
    assert b.loop.companion.duration_s == pytest.approx(t_ref + (theta_end - v0 * t_ref) / (2.0 * v0))
    ref = b.loop.lbsc.reference
    before = ref.at(t_ref, timing=(v0, 0.0))[0]
    after = ref.at(t_ref, timing=p.timing())[0]
    np.testing.assert_allclose(after[0:3], before[0:3], atol=1e-12)


def test_int32_either_encoding_in_c_cast_out_and_save_writes_a_mergeable_overlay() -> None:
    for bytewise in (True, False):  # a set in either encoding; our values go out C-cast
        b = _bench()
        b.param_set("MG_Q_Y", 321.0)
        b.param_set("MG_OB1_LAM", 50.0)
        one = struct.unpack("<f", struct.pack("<i", 1))[0] if bytewise else 1.0
        msgs = b.param_set("MG_SAVE", one, mavlink2.MAV_PARAM_TYPE_INT32)
        (echo,) = _of(msgs, "PARAM_VALUE")
        assert echo.param_type == mavlink2.MAV_PARAM_TYPE_INT32
        assert echo.param_value == 1.0  # the set took
        req = b.loop.take_param_save()
        assert req is not None
        assert b.loop.take_param_save() is None  # once
        overlay = tomllib.loads(req.text)
        assert overlay["controller"]["q_diag"][1] == 321.0
        assert [o["weight"] for o in overlay["obstacles"]] == [50.0, 0.0]
        merged = {**WITH_OBSTACLE, **overlay}
        cfg = from_dict(merged)
        assert RuntimeParams.from_config(cfg).q_diag[1] == 321.0
        assert cfg.obstacles[1] == from_dict(WITH_OBSTACLE).obstacles[1]  # the other obstacle as it was
        done = b.take(b.loop.param_file_written(req, True, "/tmp/x/params.toml", b.t))
        assert any("saved 2 changed parameter(s) to /tmp/x/params.toml" in t for _s, t in _joined(done))
        assert [(m.param_id, m.param_value) for m in _of(done, "PARAM_VALUE")] == [("MG_SAVE", 0.0)]
        # a value of 2 is refused
        two = struct.unpack("<f", struct.pack("<i", 2))[0] if bytewise else 2.0
        refused = b.param_set("MG_SAVE", two, mavlink2.MAV_PARAM_TYPE_INT32)
        assert b.loop.take_param_save() is None
        assert any("MG_SAVE 2 refused" in t for _s, t in _joined(refused))


def test_preflight_storage_to_our_component_saves_and_acks_after_the_write() -> None:
    b = _bench()
    b.param_set("MG_Q_X", 10.0)
    msgs = b.gcs(mavlink2.MAVLink_command_long_message(1, COMPONENT_ID, mavlink2.MAV_CMD_PREFLIGHT_STORAGE,
                                                       0, 1, 0, 0, 0, 0, 0, 0))
    assert _of(msgs, "COMMAND_ACK") == []  # the ACK follows the write
    req = b.loop.take_param_save()
    assert req is not None
    failed = b.take(b.loop.param_file_written(req, False, "no parameter file", b.t))
    (ack,) = _of(failed, "COMMAND_ACK")
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        mavlink2.MAV_CMD_PREFLIGHT_STORAGE, mavlink2.MAV_RESULT_FAILED, 255, 190)
    assert any(sev == mavlink2.MAV_SEVERITY_WARNING and "not saved" in t for sev, t in _joined(failed))
    other = b.gcs(mavlink2.MAVLink_command_long_message(1, COMPONENT_ID, mavlink2.MAV_CMD_DO_SET_MODE,
                                                        0, 1, 6, 0, 0, 0, 0, 0))
    assert [(a.command, a.result) for a in _of(other, "COMMAND_ACK")] == [
        (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_UNSUPPORTED)]
    # a command to the autopilot (or to everyone) is not ours to answer
    assert b.gcs(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    assert b.gcs(mavlink2.MAVLink_command_long_message(1, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0)) == []


def test_statustext_chunks_long_texts_per_mavlink2() -> None:
    st = StatusText(prefix="")
    short = st.messages(mavlink2.MAV_SEVERITY_INFO, "x" * STATUSTEXT_LEN)
    assert [(m.id, m.chunk_seq) for m in short] == [(0, 0)]
    long = st.messages(mavlink2.MAV_SEVERITY_WARNING, "k·r_s² ≤ 700: λ" + "y" * 110)
    assert len(long) == 3
    assert {m.id for m in long} == {1}
    assert [m.chunk_seq for m in long] == [0, 1, 2]
    rx = MavlinkCodec(1, 1)
    tx = MavlinkCodec(1, 191)
    decoded = [m for msg in long for m in rx.feed(tx.encode(msg))]
    # ASCII on the wire (the field is char[]): the maths symbols spelled out
    assert "".join(m.text for m in decoded) == "k*r_s^2 <= 700: lambda" + "y" * 110
    cut = st.messages(mavlink2.MAV_SEVERITY_WARNING, "é " + "w" * 400)  # past 6 chunks: cut, still ASCII
    assert len(cut) == 6
    text = "".join(m.text for msg in cut for m in rx.feed(tx.encode(msg)))
    assert text.endswith("w...")
    assert text.startswith("? w")
    exact = st.messages(mavlink2.MAV_SEVERITY_WARNING, "z" * (2 * STATUSTEXT_LEN))
    assert [len(m.text) for m in exact] == [50, 50, 0]  # the NUL of an exact multiple in its own chunk


def test_failsafes_engage_and_heartbeat_status_reach_the_ground_station() -> None:
    b = Bench(config())
    b.heartbeat()
    hb0 = _of(b.take(b.loop.heartbeat(b.t)), "HEARTBEAT")
    assert [(h.type, h.autopilot, h.base_mode, h.custom_mode, h.system_status) for h in hb0] == [
        (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
         mavlink2.MAV_STATE_STANDBY)]
    b.engage()
    for _ in range(5):
        b.step()
    assert _of(b.take(b.loop.heartbeat(b.t)), "HEARTBEAT")[0].system_status == mavlink2.MAV_STATE_ACTIVE
    for _ in range(5):  # telemetry stops: stale, zero velocity
        b.step(telemetry=False)
    assert _of(b.take(b.loop.heartbeat(b.t)), "HEARTBEAT")[0].system_status == mavlink2.MAV_STATE_CRITICAL
    for _ in range(15):
        b.step(telemetry=False)
    texts = _texts(b)
    assert any(sev == mavlink2.MAV_SEVERITY_INFO and "guidance engaged" in t for sev, t in texts)
    assert any(sev == mavlink2.MAV_SEVERITY_WARNING and "state older than" in t for sev, t in texts)
    lost = [sev for sev, t in texts if "stopped sending" in t]
    assert lost == [mavlink2.MAV_SEVERITY_CRITICAL]
    assert str(b.loop.companion.phase) == "lost"


def test_pilot_takeover_is_a_notice_and_a_fallback_episode_is_announced_once() -> None:
    b = Bench(config())
    b.engage()
    b.step()
    for _ in range(4):
        b.step(solve=False)  # late solves: h(x) flies; one warning for the episode
        b.loop.solve_finished(b.loop._in_flight or 0, None, 0.5, "late", b.t)
    b.step()
    b.mode = PX4_POSCTL  # the pilot switches to Position mode
    b.heartbeat()
    b.step()
    texts = _texts(b)
    fb = [(sev, t) for sev, t in texts if "NMPC fallback" in t]
    assert len(fb) == 1
    assert fb[0][0] == mavlink2.MAV_SEVERITY_WARNING
    assert any("NMPC solves again" in t for _sev, t in texts)
    takeover = [sev for sev, t in texts if "takeover" in t]
    assert takeover == [mavlink2.MAV_SEVERITY_NOTICE]
    assert b.base == ARMED


def test_named_values_at_a_low_rate_while_guiding() -> None:
    b = Bench(config())
    b.engage()
    for _ in range(20):  # 2 s of ticks at 10 Hz
        b.step()
    nv = [m for _t, m, _a in b.sent if m.get_type() == "NAMED_VALUE_FLOAT"]
    names = {m.name for m in nv}
    assert {"MG_TP_MS", "MG_N", "MG_ERR_M", "MG_PROG", "MG_FB"} <= names
    per_name = [m for m in nv if m.name == "MG_N"]
    assert 3 <= len(per_name) <= 5  # 2 Hz over 2 s
    assert all(m.value == round(m.value) and 3 <= m.value <= 20 for m in per_name)  # horizon.n_min/n_max
    prog = [m.value for m in nv if m.name == "MG_PROG"]
    assert prog == sorted(prog)
    assert 0.0 < prog[-1] < 0.25
    assert setpoints([m for _t, m, _a in b.sent])


def test_docs_parameter_table_is_the_generated_one() -> None:
    """docs/ground-station.md's table is :func:`markdown_table` (``python docs/generate.py``)."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    spec = importlib.util.spec_from_file_location("_gen", root / "docs" / "generate.py")
    assert spec is not None
    assert spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (root / "docs" / "ground-station.md").read_text()
    assert gen.params_page(text) == text, "run python docs/generate.py"
    for row in param_table(from_dict({})):
        assert f"`{row.name}`" in text
