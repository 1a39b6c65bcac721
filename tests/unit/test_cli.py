"""The command line of the guidance core: scenario, check, bench (behaviour, never speed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mavguide.app.cli import find_config, main
from mavguide.config import load
from mavguide.errors import ConfigError, MavguideError

ROOT = Path(__file__).resolve().parents[2]


def test_scenario_by_name_writes_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["scenario", "obstacle", "--out", str(tmp_path), "--duration", "2", "--no-plots"])
    assert rc == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenario"] == "obstacle"
    assert len(summary["runs"]) == 4
    assert all(r["steps"] == 20 for r in summary["runs"])  # guided ticks over the 2 s reference
    out = capsys.readouterr().out
    assert "v_t = 0.6, penalty" in out


def test_check_reports_the_bound(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--config", "circle"]) == 0
    out = capsys.readouterr().out
    assert "valid" in out
    assert "Theorem 4.3 bound (23)" in out
    assert "does NOT hold" in out  # the circle's start is far outside the conservative bound


def test_bad_config_is_a_clear_error_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\ndt_s = -0.1\n")
    assert main(["check", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err
    assert "controller.dt_s" in err
    assert "> 0" in err


def test_unknown_scenario_lists_the_known_ones() -> None:
    with pytest.raises(MavguideError, match=r"known: .*circle"):
        find_config("no-such-scenario")


def test_bench_runs_through_the_cli(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench", "--steps", "20", "--horizons", "7", "--solvers", "rti"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "p50_ms" in out
    assert "rti" in out


def test_config_name_is_not_confused_with_a_directory_of_that_name(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A folder ``circle`` (e.g. an earlier ``--out circle``) must not shadow the shipped config."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "circle").mkdir()
    assert find_config("circle").name == "circle.toml"
    assert find_config("circle").is_file()


def test_directory_given_as_config_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read as a config file"):
        load(tmp_path)


def test_mistyped_subcommand_is_an_error_not_daemon_flags(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenaro", "circle"]) == 2
    err = capsys.readouterr().err
    assert "unknown subcommand 'scenaro'" in err
    assert "did you mean 'scenario'" in err


def test_demo_progress_line_shows_no_horizon_under_lbsc() -> None:
    """The demo's progress line: N under the NMPC, ``N   -`` under controller.law = "lbsc"
    (the baseline has no horizon; its records log N = 0)."""
    from mavguide.app.cli import progress_line
    from mavguide.link.loop import TickStatus

    st = TickStatus(t_wall_s=12.3, t_ref_s=4.5, phase="guiding", action="guide", horizon=0,
                    solve_ms=float("nan"), pos_err_m=0.0123, fallback=False)
    lbsc = progress_line(st, "lbsc")
    assert "N   -" in lbsc
    assert "N   0" not in lbsc
    assert "err  0.012 m" in lbsc
    assert "t_ref    4.5 s" in lbsc
    assert "N  14" in progress_line(TickStatus(**{**{f: getattr(st, f) for f in st.__dataclass_fields__},
                                                  "horizon": 14}), "nmpc")
