"""An in-process run's frames: with ``reference.origin = "absolute"`` the simulated EKF's local
frame is the truth frame, wherever the vehicle starts (sim/scenarios.py ``flight_config``)."""

from __future__ import annotations

import numpy as np
import pytest

from mavguide import config
from mavguide_sim.estimator import Estimator
from mavguide_sim.scenarios import flight_config


@pytest.mark.parametrize("start", [(0.0, 0.6, 1.0), (-1.2, 0.35, 1.5), (0.0, 0.0, 0.0)])
def test_the_local_frame_is_the_truth_frame_for_an_absolute_path(start: tuple[float, float, float]) -> None:
    cfg = flight_config(config.from_dict({
        "reference": {"path": "line", "start_m": [0.0, 0.6, 1.0], "direction": [1.0, 0.0, 0.0], "speed": 0.1,
                      "origin": "absolute"},
        "truth": {"initial_state": [*start, 0.0, 0.0, 0.0, 0.0, 0.0]},
    }))
    est = Estimator(cfg.sim, np.array(start))
    # truth -> local translation: none (the gap scenario starts at y = 0.6: it flew 0.6 m off)
    np.testing.assert_allclose(est.offset_enu_m, np.zeros(3), atol=1e-12)
