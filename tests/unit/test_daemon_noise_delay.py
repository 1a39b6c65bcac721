"""benchmarks/daemon_noise_delay.py --virtual: the one loop flies the daemon flight's own two files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import daemon_noise_delay as bench  # noqa: E402


def test_virtual_config_is_the_daemon_file_plus_the_simulators(tmp_path: Path) -> None:
    out = tmp_path / "out"
    # a 3 s figure-8 without the delay prediction, 40 ms each way (not the defaults: carried over)
    rc = bench.main(["--out", str(out), "--virtual", "--paths", "figure8", "--variants", "no-predict",
                     "--duration", "3", "--link", "0.04", "0.04", "--seed", "2",
                     "--config-dir", str(ROOT / "configs")])
    assert rc == 1  # no LBSC flight: no verdict
    cfg = bench.virtual_config(out / "figure8-no-predict.toml", out / "sim-figure8.toml")
    assert (cfg.sim.uplink_delay_s, cfg.sim.downlink_delay_s) == (0.04, 0.04)
    assert cfg.sim.uplink_jitter_s == cfg.sim.downlink_jitter_s == 0.001  # the simulator's default
    assert cfg.sim.ekf_noise_pos_m == 0.0
    assert cfg.sim.seed == cfg.truth.seed == 2
    assert (cfg.truth.gain_factor, cfg.truth.noise.pos_m, cfg.truth.noise.vel_m_s) == (1.3, 0.01, 0.02)
    assert cfg.compensation.filter
    assert not cfg.compensation.predict
    assert cfg.virtual.solve_time == "measured"
    assert cfg.reference.duration_s == 3.0
    assert cfg.reference.origin == "engage"
    assert cfg.service.telemetry_rate_hz == 50.0
    res = json.loads((out / "result.json").read_text())
    assert res["setup"]["loop"] == "virtual"
    f = res["flights"]["figure8"]["no-predict"]
    assert f["rc"] == 0
    assert f["final_phase"] == "stopped"
    assert f["guided_ticks"] >= 30
    assert f["tv"] > 0.0
    assert f["simulator_stalls"] == 0
    assert f["timesync"]["answers"] > 0  # the daemon's TIMESYNC measured the link, as over UDP:
    assert f["timesync"]["one_way_ms"] == pytest.approx(40.5, abs=1.0)  # 40 ms + up to 1 ms jitter
    assert (out / "figure8-no-predict" / "guidance.csv").exists()


def test_virtual_config_refuses_a_simulator_file_of_another_model(tmp_path: Path) -> None:
    (tmp_path / "d.toml").write_text("[model]\ngain = [1.0, 1.0, 1.0, 1.0]\n")
    (tmp_path / "s.toml").write_text("[model]\ngain = [2.0, 1.0, 1.0, 1.0]\n[truth]\ngain_factor = 1.3\n")
    with pytest.raises(ValueError, match="model"):
        bench.virtual_config(tmp_path / "d.toml", tmp_path / "s.toml")
