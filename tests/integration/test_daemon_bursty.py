"""The daemon over a Wi-Fi-like link: bursty (Gilbert-Elliott) loss in both directions.

The simulator's link (``[sim] burst_*``, :mod:`mavguide_sim.link`) drops everything for
exponentially long bursts (mean 0.25 s, one every ~1.5 s).  What the daemon must do: a burst
shorter than ``state_timeout_s`` is flown through on the last sample; a longer one makes it send
zero velocity (hold) until telemetry returns, then guidance resumes; it never sends a guidance
command later than ``state_timeout_s`` after the last telemetry it received.  The relay between
the two programs sees what the link let through; its timestamps judge the daemon.
"""

from __future__ import annotations

import itertools
import json
import signal
import time
from pathlib import Path

import numpy as np
from daemon_helpers import flight, is_zero

TIMEOUT_S = 0.3
#: the relay passes a datagram a little before the daemon reads it (loopback, loaded machine)
MARGIN_S = 0.05
#: a command is decided at the tick and leaves after the solve: at most the solve cap (0.7 δ)
SOLVE_CAP_S = 0.07


def test_bursty_loss_holds_in_long_bursts_resumes_and_never_guides_on_stale_state(tmp_path: Path) -> None:
    over = {
        "service": {"state_timeout_s": TIMEOUT_S, "hold_s": 3.0},
        "reference": {"duration_s": 40.0},
        # one burst every ~1.5 s, 0.25 s on average: a quarter of them outlast state_timeout_s
        "sim": {"burst_good_s": 1.25, "burst_bad_s": 0.25, "seed": 3},
    }
    with flight(tmp_path, over) as fl:
        t_eng = fl.engaged(timeout_s=20.0)
        time.sleep(max(0.0, t_eng + 18.0 - time.monotonic()))
        assert fl.daemon.stop(signal.SIGINT) == 0
        t_end = fl.daemon.signalled_at
    err = fl.daemon.stderr()
    tel = np.array([s.t for s in fl.relay.seen if s.up and s.msg.get_type() == "LOCAL_POSITION_NED"
                    and t_eng - 1.0 <= s.t <= t_end])
    sps = [s for s in fl.setpoints() if t_eng <= s.t <= t_end]
    gaps = [(a, b) for a, b in itertools.pairwise(tel) if b - a > TIMEOUT_S + SOLVE_CAP_S + 2 * MARGIN_S]
    short = [(a, b) for a, b in itertools.pairwise(tel) if 0.1 < b - a < TIMEOUT_S - MARGIN_S]
    # the age of the sample each guided tick flew, by the daemon's own record: its time_boot_ms on
    # the loop clock (t_x_s) against the tick (t_ref_s)
    ages = [float(r["t_ref_s"]) - float(r["t_x_s"]) for r in fl.daemon.csv_rows() if r["action"] == "guide"]
    (tmp_path / "measured.json").write_text(json.dumps({
        "max_sample_age_guided_s": max(ages, default=None),
        "telemetry_gaps_s": sorted(float(b - a) for a, b in itertools.pairwise(tel)
                                   if b - a > 0.1),
        "setpoints": len(sps)}))

    # the link really was bursty: silences longer than the timeout and shorter ones
    assert len(gaps) >= 2, f"no burst outlasted the timeout: gaps {np.diff(tel).max():.2f} s max"
    assert short, "no short burst"
    # never a guidance command on state older than state_timeout_s: judged by the relay's clock
    # (decided at the tick, sent after the solve) ...
    for s in sps:
        if is_zero(s.msg):
            continue
        before = tel[tel <= s.t]
        assert before.size, "guided before any telemetry"
        age = s.t - before[-1]
        assert age <= TIMEOUT_S + SOLVE_CAP_S + MARGIN_S, f"guidance {age:.3f} s after the last telemetry"
    # ... and by the daemon's own record of each guided tick's sample
    assert ages
    assert max(ages) <= TIMEOUT_S + MARGIN_S
    # each long silence: zero velocity inside it (a hold, not silence), guidance again after it
    for a, b in gaps:
        inside = [s for s in sps if a + TIMEOUT_S + SOLVE_CAP_S + MARGIN_S < s.t < b]
        assert inside, f"nothing sent in the silence {a - t_eng:.2f}-{b - t_eng:.2f} s"  # uplink bursts too
        assert all(is_zero(s.msg) for s in inside)
        after = [s for s in sps if b < s.t < b + 1.0 and not is_zero(s.msg)]
        if b < t_end - 1.0:
            assert after, f"guidance did not resume after the silence ending at {b - t_eng:.2f} s"
    # short bursts are flown through: no zero-velocity setpoint inside them
    for a, b in short:
        assert not [s for s in sps if a < s.t < b and is_zero(s.msg)]
    assert err.count("zero velocity") >= 2
    assert "guidance resumes" in err
    assert "stopped sending setpoints" not in err
    assert fl.daemon.summary()["final_phase"] == "stopped"
