"""The tests' common daemon flight, one definition for both directories.

tests/integration/daemon_helpers.py flies it over real loopback UDP (``BASE_CONFIG``) and
tests/unit/sim_pair.py through :class:`~mavguide_sim.flight.VirtualFlight` (``FLIGHT_BASE``).
"""

from __future__ import annotations

from typing import Any

#: A short, slow circle starting 1.5 m above the engage point (like configs/default.toml), flown
#: from the measured state without rate weights (the paper's NMPC, so that a flight compares with
#: the in-process closed loop and h(x) can be recomputed from the logged state; the daemon's own
#: defaults fly in test_daemon_defaults.py), over the [sim] link's default delays.  Merge into a
#: copy (``merged``), never change it in place.
FLIGHT_BASE: dict[str, Any] = {
    "controller": {"dt_s": 0.1, "horizon": 7, "u_max": 1.0, "solver": "rti", "r_rate_diag": [0.0] * 4},
    "compensation": {"filter": False, "predict": False},
    "horizon": {"adaptive": True, "n_min": 3, "n_max": 20, "delta_n": 1, "omega": 0.5},
    "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                  "speed": 0.3, "origin": "engage", "duration_s": 10.0},
    "service": {"state_timeout_s": 0.3, "hold_s": 1.0, "setpoint_frame": "body_ned"},
    # no EKF error: the tests compare the flight with the in-process closed loop, which has none
    "sim": {"auto_disarm_s": 0.0, "ekf_noise_pos_m": 0.0},
}
