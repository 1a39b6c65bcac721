"""Progress timing before a passage between safety regions (the one loop): the stall, and the
patience that ends it.

The randomised evaluation's draw d0040 (configs/sweeps/random.toml), its geometry without the
draw's noise, gust and gain errors: a figure-8 at 0.17 m/s whose right lobe passes between three
spheres (r_s 0.3 m, the default soft penalty λ = 2000, k = 5), a 0.45 m passage between the safety
regions, the path itself at least 0.1 m outside every r_s.  The daemon default flies it
(configs/default.toml: fastrti, rate weights, filter and prediction) through
:class:`mavguide_sim.flight.VirtualFlight`.

With the default reward q_v = 1000 the NMPC's rate drops to 0 before the passage (τ at 11.7 s)
with the vehicle pushed about 0.4 m off the path: the soft penalty's push outweighs the reward's
pull (at most q_v per metre), and without the patience the reference waits for good (for the 21.6
s until the time limit).  The path ahead is clear of every r_s, so after
``controller.progress_patience_s`` (1 s) the reference moves on at the path's speed
(:class:`~mavguide.control.progress.Patience`) and the lag barrier pulls the vehicle through:
the path's end 22.2 s after engage, once moved on.  Three times the reward (q_v = 3000) goes
through without waiting, but no longer waits for an obstacle standing on the path
(tests/unit/test_progress_blocker.py fails with it: the reference goes on beside it at rate 1).
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np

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


def test_default_progress_goes_through_the_passage_without_a_stall() -> None:
    _goes_through(_passage_config())


def test_without_the_patience_the_reference_waits_for_good() -> None:
    """The cause: a patience longer than the flight is the reference that waits for the vehicle
    whatever holds it back, and here it stalls."""
    result = VirtualFlight(_passage_config(progress_patience_s=1e3)).run()
    assert result.run["path_complete_s"] is None
    taus = [r.t_ref_s for r in result.records if r.action == "guide"]
    assert taus[-1] < DURATION_S - 5.0


def test_three_times_the_reward_goes_through() -> None:
    """The cause: with three times the pull the vehicle goes through (and the blocker's wait is
    lost, see the module docstring)."""
    _goes_through(_passage_config(progress_weight=3000.0))
