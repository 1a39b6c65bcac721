"""Progress timing before a passage between safety regions (the one loop): a known stall.

The randomised evaluation's draw d0040 (configs/sweeps/random.toml), its geometry without the
draw's noise, gust and gain errors: a figure-8 at 0.17 m/s whose right lobe passes between three
spheres (r_s 0.3 m, the default soft penalty λ = 2000, k = 5), a 0.45 m passage between the safety
regions, the path itself at least 0.1 m outside every r_s.  The daemon default flies it
(configs/default.toml: fastrti, rate weights, filter and prediction) through
:class:`mavguide_sim.flight.VirtualFlight`.

With the default reward q_v = 1000 and hold q_l = 1e4 the vehicle stops 0.42 m outside the path
before the passage and the reference waits for it for good (τ held at 11.68 s for the 21.6 s until
the time limit): there the soft penalty's push back along the path outweighs the pull of a
reference held within d + q_v/(2·q_l) = 0.15 m ahead (the barrier pulls the vehicle on with q_v
per metre).  Three times the reward (q_v = 3000: held within 0.25 m) goes through without waiting
(the path's end 20.9 s after engage); q_v = 2000 with q_l = 2e4 (the same held lag, twice the
pull) hesitates about 3 s and goes on (23.7 s).  But neither waits any more for an obstacle
standing on the path (tests/unit/test_progress_blocker.py fails with either: the reference goes on
beside it at rate 1), nor does 3000 with 3e4; 1500 with 1e4 does neither.  No pair of these
weights does both: the default keeps the wait, and the stall stays a known failure (``xfail``,
strict: it fails once fixed).
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import pytest

from mavguide import config
from mavguide.config import shipped_configs
from mavguide_sim.flight import VirtualFlight

DURATION_S = 20.0
TIME_LIMIT_S = 35.0


def _passage_config(**controller: Any) -> config.Config:
    data = tomllib.loads((shipped_configs() / "default.toml").read_text())
    data["controller"].update(controller)
    data["reference"] = {"path": "figure8", "center_m": [0.0, 0.0, 1.5], "radius_m": [1.5, 1.5],
                         "speed": 0.166667, "origin": "absolute", "duration_s": DURATION_S,
                         "timing": "progress", "time_limit_s": TIME_LIMIT_S}
    data["obstacles"] = [{"shape": "sphere", "center_m": c, "safe_radius_m": 0.3} for c in
                         ([0.912, -0.168, 1.5], [1.173, -1.206, 1.5], [1.036, -0.146, 1.5])]
    # airborne on S(0), heading along the path; the simulated EKF's origin at the truth's
    data["truth"] = {"initial_state": [0.0, 0.0, 1.5, math.pi / 2, 0.0, 0.0, 0.0, 0.0]}
    data["sim"] = {"start_on_ground": False, "origin_offset_m": [0.0, 0.0], "ground_z_m": 0.0}
    return config.from_dict(data, source="test_progress_passage")


def _goes_through(cfg: config.Config) -> None:
    """The flight completes the path without waiting and stays outside every r_s."""
    result = VirtualFlight(cfg).run()
    guided = [r for r in result.records if r.action == "guide"]
    taus = np.array([r.t_ref_s for r in guided])
    ticks = np.array([r.t_wall_s for r in guided])
    assert taus[-1] > DURATION_S - 0.2, f"τ stopped at {taus[-1]:.2f} s of {DURATION_S} s"
    complete = result.run["path_complete_s"]  # θ reached the path's end (the daemon's summary)
    assert complete is not None
    assert complete < DURATION_S + 5.0
    # never waited: τ advanced at ≥ 0.1 v_t over every 2 s of the flight before the end
    window = round(2.0 / cfg.controller.dt_s)
    moved = taus[window:] - taus[:-window]
    before_end = taus[window:] < DURATION_S - 0.2
    assert np.all(moved[before_end] >= 0.1 * (ticks[window:] - ticks[:-window])[before_end])
    clearances = [r.clearance_m for r in guided if r.clearance_m is not None]
    assert min(clearances) > 0.0


@pytest.mark.xfail(strict=True, reason="known: the default progress reward stalls before this passage "
                   "(the reference waits for good; see the module docstring)")
def test_default_progress_goes_through_the_passage_without_a_stall() -> None:
    _goes_through(_passage_config())


def test_three_times_the_reward_goes_through() -> None:
    """The cause: with three times the pull the vehicle goes through (and the blocker's wait is
    lost, see the module docstring)."""
    _goes_through(_passage_config(progress_weight=3000.0))
