"""benchmarks/identify_done_when.py ``true_track``: the real-time benchmarks' true RMSE is the
sweeps' (:func:`mavguide_sim.scenarios.true_errors`: the truth at the instant the logged state
describes, against the reference logged for it), checked on a one-loop flight, where the daemon's
and the simulator's clocks are one and the exact value is known.  ArduCopter's GUIDED shapes the
commands it applies (acceleration / jerk limits), which the old command-based clock fit took for
~0.1 s of clock: 0.024 m true against 0.001 m on one clock."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

from identify_done_when import error_budget, true_track  # noqa: E402
from minimal_config import REFERENCE, sim_config  # noqa: E402

from mavguide.config import from_dict  # noqa: E402
from mavguide_sim.flight import VirtualFlight  # noqa: E402
from mavguide_sim.scenarios import true_errors  # noqa: E402


def test_true_track_of_an_arducopter_flight_is_the_one_clock_true_rmse(tmp_path: Path) -> None:
    case = {"sim": {"uplink_delay_s": 0.04, "downlink_delay_s": 0.04, "autopilot": "ardupilot"}}
    data = {"reference": {**REFERENCE["reference"], "duration_s": 16.0}, **sim_config(case, 0)}
    r = VirtualFlight(from_dict(data), out_dir=tmp_path, exit_after_finish_s=1.0).run()
    g = [x for x in r.records if x.action == "guide" and math.isfinite(x.t_x_s)]
    assert len(g) > 100
    # one clock: the truth at the engage + t_x_s, in the path frame by the constant frame offset
    t_rows = np.array([row.t_s for row in r.truth])
    pos = np.array([row.state[0:3] for row in r.truth])
    engaged = g[0].t_wall_s - g[0].t_ref_s
    t_inst = np.array([engaged + x.t_x_s for x in g])
    offset = -np.median(true_errors(t_inst, np.array([x.x[0:3] for x in g]), t_rows, pos), axis=0)
    half = [k for k, x in enumerate(g) if x.t_ref_s >= 0.5 * g[-1].t_ref_s]
    e = true_errors(t_inst[half], np.array([g[k].x_ref[0:3] for k in half]), t_rows, pos + offset)
    exact = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    b = error_budget(true_track(tmp_path, 0.04))
    assert b["rmse_true"] == pytest.approx(exact, rel=0.1, abs=2e-4)
    assert abs(b["lag_s"]) < 0.01  # the truth read at the reference's instant
