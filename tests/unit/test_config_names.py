"""mavguide's own filter and the vehicle's estimator have different names (``[compensation]`` vs the
vehicle's EKF), in the schema and in the logs."""

from __future__ import annotations

import pytest

from mavguide.config import ConfigError, from_dict, load


def test_the_old_estimator_table_names_its_new_name() -> None:
    with pytest.raises(ConfigError, match=r"key 'estimator': renamed \[compensation\]"):
        from_dict({"estimator": {"filter": True}}, source="old.toml")
    cfg = from_dict({"compensation": {"filter": True, "predict": True, "actuation_delay_s": 0.03}})
    assert cfg.compensation.filter
    assert cfg.compensation.actuation_delay_s == 0.03


def test_shipped_configs_use_the_new_name() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "configs"
    for p in sorted(root.glob("*.toml")):
        assert "[estimator]" not in p.read_text(), p
        load(p)  # every shipped config still loads
