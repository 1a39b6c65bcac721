"""Configuration: every bad file fails at load with a ConfigError naming file, dotted key and range."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from mavguide.config import (
    Config,
    ConfigError,
    ControllerConfig,
    ObstacleConfig,
    ReferenceConfig,
    describe,
    from_dict,
    load,
)
from mavguide.control.reference import validate_config
from mavguide.errors import MavguideError

SRC = "configs/bad.toml"
REPO = Path(__file__).resolve().parents[2]


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as exc:
        from_dict(data, source=SRC)
    msg = str(exc.value)
    assert SRC in msg
    return msg


def _flight_error(data: dict[str, Any]) -> str:
    """Assumption 3.1 is checked where a configuration is about to fly (``validate_config``)."""
    cfg = from_dict(data, source=SRC)
    with pytest.raises(ConfigError) as exc:
        validate_config(cfg)
    msg = str(exc.value)
    assert SRC in msg
    return msg


def test_config_error_hierarchy() -> None:
    assert issubclass(ConfigError, MavguideError)
    assert issubclass(ConfigError, ValueError)


def test_defaults_are_the_paper_section_5_1() -> None:
    cfg = from_dict({})
    c = cfg.controller
    assert c.dt_s == 0.1
    assert c.horizon == 7
    assert c.u_max == 1.0
    assert c.q_diag == (500.0, 500.0, 1e3, 1e3, 100.0, 100.0, 100.0, 100.0)  # the paper's x, y: 1e3
    paper_q = from_dict({"profile": "paper"}).controller.q_diag
    assert paper_q == (1e3, 1e3, 1e3, 1e3, 100.0, 100.0, 100.0, 100.0)
    assert c.r_diag == (1.0, 1.0, 1.0, 1.0)
    assert (c.alpha1, c.alpha2) == (0.45, 1.0)
    assert c.stability == "discrete"
    assert cfg.source == "<dict>"
    assert isinstance(cfg, Config)


def test_code_defaults_are_the_daemons_safe_ones() -> None:
    """A config that names only its [reference] gets the daemon's defaults for a real vehicle: the
    telemetry filter and the delay prediction on, the input-rate weights, N in 3..20.  They are what
    configs/default.toml sets: that file differs from the code's defaults in its [reference] alone."""
    from mavguide.config import non_default_keys

    cfg = from_dict({"reference": {"path": "circle", "radius_m": [1.0, 1.0], "speed": 0.2}})
    assert cfg.profile == "default"
    assert cfg.compensation.filter
    assert cfg.compensation.predict
    assert cfg.controller.r_rate_diag == (50.0, 50.0, 500.0, 500.0)
    assert (cfg.horizon.n_min, cfg.horizon.n_max) == (3, 20)
    shipped = load(REPO / "configs" / "default.toml")
    assert {key.split(".")[0] for key, _v, _d in non_default_keys(shipped)} == {"reference"}


def test_profile_paper_sets_the_defaults_the_files_keys_override() -> None:
    """profile = "paper": the paper's section-5 settings become the defaults (no filter, no
    prediction, no rate weights, N in 2..50); a key the file sets still wins; the section-5
    configs select it, the daemon's and the noise-delay config do not."""
    from mavguide.config import PROFILES, non_default_keys

    paper = from_dict({"profile": "paper"})
    assert not paper.compensation.filter
    assert not paper.compensation.predict
    assert paper.controller.r_rate_diag == (0.0, 0.0, 0.0, 0.0)
    assert (paper.horizon.n_min, paper.horizon.n_max) == (2, 50)
    assert {k for k, _v, _d in non_default_keys(paper)} == {"profile", *PROFILES["paper"]}
    mixed = from_dict({"profile": "paper", "compensation": {"filter": True}, "horizon": {"n_max": 12}})
    assert mixed.compensation.filter
    assert not mixed.compensation.predict
    assert (mixed.horizon.n_min, mixed.horizon.n_max) == (2, 12)
    for name in ("circle", "sinusoid-wind", "obstacle", "gap"):
        assert load(REPO / "configs" / f"{name}.toml").profile == "paper", name
    for name in ("default", "figure8-noise-delay"):
        assert load(REPO / "configs" / f"{name}.toml").profile == "default", name
    for bad in ("fast", ["paper"]):
        msg = _error({"profile": bad})
        assert "'profile'" in msg
        assert "'paper'" in msg


def test_check_prints_the_profile_and_the_non_default_keys(tmp_path: Path) -> None:
    from mavguide.app.check import check_report

    out = check_report(REPO / "configs" / "circle.toml")
    assert "profile: paper" in out
    assert "compensation.filter" in out
    assert "(from profile paper; daemon default true)" in out
    assert "horizon.adaptive       = false   (from the file; daemon default true)" in out
    mine = tmp_path / "mine.toml"
    mine.write_text('[reference]\npath = "circle"\nspeed = 0.2\n')
    out = check_report(mine)
    assert "profile: default (the daemon's defaults, for a real vehicle)" in out
    assert "reference.speed = 0.2   (from the file; daemon default 0.15708)" in out
    assert "compensation" not in out.split("NMPC:")[0]


def test_values_are_typed_and_frozen() -> None:
    cfg = from_dict({
        "controller": {"dt_s": 1, "q_diag": [1, 2, 3, 4, 5, 6, 7, 8]},
        "obstacles": [{"center_m": [1, 2, 3], "shape": "cylinder"}],
        "reference": {"path": "spline", "waypoints_m": [[0, 0, 1], [1, 0, 1], [2, 1, 1]]},
    }, source="x.toml")
    assert cfg.controller.dt_s == 1.0
    assert isinstance(cfg.controller.dt_s, float)
    assert cfg.controller.q_diag == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    assert cfg.obstacles == (ObstacleConfig(center_m=(1.0, 2.0, 3.0), shape="cylinder"),)
    assert cfg.reference.waypoints_m[2] == (2.0, 1.0, 1.0)
    assert cfg.source == "x.toml"
    with pytest.raises(AttributeError):
        cfg.controller.dt_s = 0.2  # type: ignore[misc]


def test_unknown_key_names_key_and_allowed_keys() -> None:
    msg = _error({"controller": {"horizn": 7}})
    assert "'controller.horizn'" in msg
    assert "unknown key" in msg
    assert "horizon," in msg  # the allowed keys are listed
    assert "u_max" in msg


def test_test_faults_are_no_part_of_a_flight_config() -> None:
    """Fault injection left the schema (tests wrap the worker's controller): an old
    [service.test_faults] table is refused with a message saying so, and no key of the schema,
    which the README's table lists, is a test switch."""
    msg = _error({"service": {"test_faults": {"solve": "fail"}}})
    assert "'service.test_faults'" in msg
    assert "removed" in msg
    assert "tests/faults.py" in msg
    rows = describe()
    assert not [key for key, _t, _d, doc in rows if "fault" in key or "TEST" in doc]


def test_unknown_top_level_section() -> None:
    msg = _error({"controlers": {}})
    assert "'controlers'" in msg
    assert "controller" in msg


def test_unknown_key_in_array_of_tables() -> None:
    msg = _error({"obstacles": [{"center_m": [0, 0, 0]}, {"center_m": [0, 0, 0], "radius": 1.0}]})
    assert "'obstacles[1].radius'" in msg


@pytest.mark.parametrize(
    ("data", "key", "expected"),
    [
        ({"controller": {"dt_s": "fast"}}, "controller.dt_s", "expected a number"),
        ({"controller": {"horizon": 7.5}}, "controller.horizon", "expected an integer"),
        ({"controller": {"horizon": True}}, "controller.horizon", "expected an integer"),
        ({"controller": {"stability": True}}, "controller.stability", "'discrete'"),
        ({"controller": {"u_max": True}}, "controller.u_max", "expected a number"),
        ({"model": {"tau_s": [0.5, 0.5, 0.3]}}, "model.tau_s", "array of 4"),
        ({"model": {"tau_s": 0.5}}, "model.tau_s", "expected an array"),
        ({"controller": "fast"}, "controller", "expected a table"),
        ({"reference": {"path": "square"}}, "reference.path", "'circle'"),
        ({"controller": {"solver": "osqp"}}, "controller.solver", "'rti', 'fastrti', 'sqp', 'ipopt'"),
    ],
)
def test_wrong_type(data: dict[str, Any], key: str, expected: str) -> None:
    msg = _error(data)
    assert f"'{key}'" in msg
    assert expected in msg


def test_wrong_type_also_names_range() -> None:
    """Regression (fixed in 084a8d6): a wrong type also states the allowed range (issue 2)."""
    msg = _error({"controller": {"dt_s": "fast"}})
    assert "> 0 and <= 1" in msg


@pytest.mark.parametrize(
    ("data", "key", "allowed"),
    [
        ({"model": {"tau_s": [0.5, -0.5, 0.337, 0.2]}}, "model.tau_s[1]", "> 0 and <= 100"),
        ({"model": {"tau_s": [0.5, 0.5, 0.337, 0.0]}}, "model.tau_s[3]", "> 0 and <= 100"),
        ({"model": {"gain": [1.0, 1.0, -1.0, 1.0]}}, "model.gain[2]", "> 0 and <= 100"),
        ({"obstacles": [{"center_m": [0, 0, 0], "safe_radius_m": 0.0}]}, "obstacles[0].safe_radius_m",
         "> 0 and <= 100"),
        ({"obstacles": [{"center_m": [0, 0, 0], "safe_radius_m": -0.25}]}, "obstacles[0].safe_radius_m",
         "> 0 and <= 100"),
        ({"horizon": {"omega": 1.0}}, "horizon.omega", "> 0 and < 1"),
        ({"horizon": {"omega": 0.0}}, "horizon.omega", "> 0 and < 1"),
        ({"controller": {"dt_s": math.nan}}, "controller.dt_s", "> 0 and <= 1"),
        ({"controller": {"dt_s": math.inf}}, "controller.dt_s", "> 0 and <= 1"),
        ({"controller": {"horizon": 0}}, "controller.horizon", ">= 1 and <= 200"),
        ({"controller": {"r_diag": [1, 0, 1, 1]}}, "controller.r_diag[1]", "> 0"),
        ({"truth": {"gusts": [{"start_s": -1.0}]}}, "truth.gusts[0].start_s", ">= 0"),
        ({"reference": {"z_cos_m": math.inf}}, "reference.z_cos_m", "a finite number"),
    ],
)
def test_out_of_range_names_key_and_range(data: dict[str, Any], key: str, allowed: str) -> None:
    msg = _error(data)
    assert f"'{key}'" in msg
    assert "out of range" in msg
    assert f"allowed: {allowed}" in msg


def test_missing_required_key() -> None:
    msg = _error({"obstacles": [{"safe_radius_m": 0.3}]})
    assert "'obstacles[0].center_m'" in msg
    assert "required" in msg


def test_n_min_above_n_max() -> None:
    msg = _error({"horizon": {"n_min": 10, "n_max": 5}, "controller": {"horizon": 7}})
    assert "'horizon.n_min'" in msg
    assert "<= horizon.n_max = 5" in msg


def test_start_horizon_outside_bounds() -> None:
    msg = _error({"horizon": {"n_min": 2, "n_max": 20}, "controller": {"horizon": 30}})
    assert "'controller.horizon'" in msg
    assert "2 ..= 20" in msg


def test_singular_path_vertical_line() -> None:
    """A vertical line has zero horizontal speed: ψ_r undefined (Assumption 3.1)."""
    msg = _flight_error({"reference": {"path": "line", "direction": [0.0, 0.0, 1.0]}})
    assert "'reference.direction'" in msg
    assert "Assumption 3.1" in msg
    assert "allowed: speed >= 0.001 m/s" in msg


def test_spline_needs_two_waypoints() -> None:
    msg = _error({"reference": {"path": "spline", "waypoints_m": [[0.0, 0.0, 1.0]]}})
    assert "'reference.waypoints_m'" in msg


def test_spline_repeated_waypoint() -> None:
    msg = _flight_error({"reference": {"path": "spline", "waypoints_m": [[0, 0, 1], [0, 0, 1], [1, 0, 1]]}})
    assert "'reference.waypoints_m'" in msg


def test_obstacle_sharpness_overflow() -> None:
    msg = _error({"obstacles": [{"center_m": [0, 0, 0], "sharpness": 1e4, "safe_radius_m": 1.0}]})
    assert "'obstacles[0].sharpness'" in msg
    assert "<= 700" in msg


# ----------------------------------------------------------------------------- files


def test_load_file(tmp_path: Path) -> None:
    p = tmp_path / "ok.toml"
    p.write_text('[controller]\nhorizon = 9\n\n[reference]\npath = "sinusoid"\nspeed = 0.2\n',
                 encoding="utf-8")
    cfg = load(p)
    assert cfg.controller.horizon == 9
    assert cfg.reference == ReferenceConfig(path="sinusoid", speed=0.2)
    assert cfg.source == str(p)


def test_load_bad_key_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "bad_key.toml"
    p.write_text("[model]\ntau_s = [0.5, 0.5, -0.3, 0.2]\n", encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert "'model.tau_s[2]'" in msg
    assert "allowed: > 0 and <= 100" in msg


def test_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as exc:
        load(p)
    assert str(p) in str(exc.value)
    assert "not found" in str(exc.value)


def test_invalid_toml(tmp_path: Path) -> None:
    p = tmp_path / "broken.toml"
    p.write_text("[controller\nhorizon = 7\n", encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load(p)
    assert str(p) in str(exc.value)
    assert "not valid TOML" in str(exc.value)
    assert "line 1" in str(exc.value)  # tomllib's position is passed on


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_load(path: Path) -> None:
    cfg = load(path)
    assert cfg.source == str(path)


def test_describe_documents_every_key_with_range() -> None:
    rows = {key: (tp, default, doc) for key, tp, default, doc in describe()}
    assert "controller.dt_s" in rows
    assert "(> 0 and <= 1)" in rows["controller.dt_s"][2]
    assert "obstacles[].safe_radius_m" in rows
    assert rows["obstacles[].center_m"][1] == "required"
    n_controller = len([f for f in ControllerConfig.__dataclass_fields__ if not f.startswith("_")])
    assert len([k for k in rows if k.startswith("controller.")]) == n_controller


def test_config_is_a_leaf_module() -> None:
    """The schema imports nothing of the package but its errors (no config <-> reference cycle)."""
    import subprocess
    import sys

    code = "import sys, mavguide.config; print(sorted(m for m in sys.modules if m.startswith('mavguide')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['mavguide', 'mavguide.config', 'mavguide.errors']"
