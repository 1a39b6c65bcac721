"""The identification flight's end as an exit reason of the daemon's loop (issue 17 item 9), on
the virtual clock of test_loop: the worker and the loop thread each fly their own Excitation, and
the loop exits on the excitation's ``Diagnostics.finished`` (complete, or the abort after its
hold), not on a progress callback reading the worker's object."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from test_loop import ARMED, DT, PX4_OFFBOARD, Bench, config, setpoints

from mavguide.app.identify import flight_config, flight_controllers, flight_outcome
from mavguide.control.excitation import COMPLETE, Excitation
from mavguide_sim.flight import VirtualFlight

IDENT = {"axes": ["y"], "step_s": 0.5, "chirp_s": 1.0, "chirp_f0_hz": 0.5, "settle_s": 0.5, "climb_m": 0.0,
         "box_m": 1.0, "amplitude": [0.2, 0.2, 0.2, 0.2]}


def _bench() -> tuple[Bench, Excitation, Excitation]:
    fcfg = flight_config(config(identify=IDENT, service={"hold_s": 5.0}))
    worker, fallback = flight_controllers(fcfg)
    assert isinstance(worker, Excitation)
    assert isinstance(fallback, Excitation)
    assert worker is not fallback  # one per thread: nothing shared
    b = Bench(fcfg, fallback_controller=fallback)
    b.worker = worker  # type: ignore[assignment]
    b.engage()
    b.mode, b.base = PX4_OFFBOARD, ARMED
    return b, worker, fallback


def _fly(b: Bench, ticks: int, *, late_every: int = 0,
         move: Any = None) -> tuple[list[str | None], list[Any]]:
    exits: list[str | None] = []
    sps: list[Any] = []
    for k in range(ticks):
        if move is not None:
            move(k)
        msgs, end, _job = b.step(solve=not (late_every and k % late_every == 0))
        exits.append(end.exit_reason)
        sps += setpoints(msgs)
        if end.exit_reason:
            break
    return exits, sps


@pytest.mark.parametrize("late_every", [0, 3])  # 3: every third solve late, the loop's own instance flies it
def test_the_loop_exits_when_the_excitation_is_complete(late_every: int) -> None:
    b, worker, _fallback = _bench()
    duration = worker.duration_s + Excitation.FINAL_HOLD_S  # 3 s of schedule + 2 s of hold
    exits, sps = _fly(b, round(duration / DT) + 20, late_every=late_every)
    assert exits[-1] == COMPLETE
    assert exits[:-1] == [None] * (len(exits) - 1)
    assert duration <= len(exits) * DT <= duration + 1.0  # right after the final hold
    assert any(sp.vx != 0.0 or sp.vy != 0.0 for sp in sps)  # it excited
    assert flight_outcome(COMPLETE) == COMPLETE


def test_a_box_exit_holds_then_ends_the_flight_with_its_reason() -> None:
    b, _worker, _fallback = _bench()

    def drift(k: int) -> None:  # from 1 s on the vehicle drifts east 0.2 m per tick (a gust)
        if k >= 10:
            n, e, d = b.pos_ned
            b.pos_ned = (n, e + 0.2, d)

    exits, sps = _fly(b, 80, move=drift)
    reason = exits[-1]
    assert reason is not None
    assert "left the 1 m box" in reason
    assert flight_outcome(reason) == reason
    zeros = 0
    for sp in reversed(sps):  # zero velocity for the final hold before the exit
        if (sp.vx, sp.vy, sp.vz, sp.yaw_rate) != (0.0, 0.0, 0.0, 0.0):
            break
        zeros += 1
    assert zeros >= round(Excitation.FINAL_HOLD_S / DT) - 1


def test_flight_outcomes_of_the_daemons_own_exits() -> None:
    assert flight_outcome("flight ended (takeover)") == "flight ended in phase takeover"
    assert flight_outcome("signal") == "daemon exit (signal)"


def test_a_pilot_takeover_ends_the_identification_flight_on_the_virtual_clock(tmp_path: Path) -> None:
    """The identification flight (its config, its two Excitation instances, ``--engage auto``,
    exit 1 s after the end) through the one loop against the simulator hovering at 2.5 m; the
    pilot switches to POSCTL at 8 s, during the excitation: the daemon stops commanding at once
    and the flight ends as a takeover, incomplete (``flight_outcome``).  Moved from
    tests/integration/test_identify_flight.py; the real-UDP ``mavguide identify`` there keeps the
    identification, the box exit (its exit code, report and untouched --write-config) and SIGINT."""
    cfg = config(identify={"axes": ["y"], "step_s": 1.2, "chirp_s": 4.0, "chirp_f0_hz": 0.3, "settle_s": 0.5,
                           "climb_m": 0.0},
                 model={"gain": [1.25, 0.8, 1.4, 0.9], "tau_s": [0.65, 0.4, 0.3, 0.25]},
                 truth={"gain_factor": 1.0, "tau_s": [0.65, 0.4, 0.3, 0.25], "seed": 4,
                        "initial_state": [0.0, 0.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0],
                        "noise": {"pos_m": 0.02, "vel_m_s": 0.03, "yaw_rad": 0.005, "yaw_rate_rad_s": 0.02}},
                 sim={"start_on_ground": False, "auto_disarm_s": 0.0, "pilot_mode_events": [[8.0, "POSCTL"]]})
    fcfg = flight_config(cfg)
    worker, fallback = flight_controllers(fcfg)
    res = VirtualFlight(fcfg, controller=worker, fallback_controller=fallback, out_dir=tmp_path,
                        exit_after_finish_s=1.0, label="identify", keep_truth=False).run()
    assert flight_outcome(res.exit_reason) == "flight ended in phase takeover"
    assert "pilot takeover" in res.summary["failsafe_reason"]
    guided = [r for r in res.records if r.action == "guide"]
    assert guided, "the excitation never started"
    assert max(r.t_wall_s for r in guided) < 8.0 + 0.5  # commanding stopped at the takeover
    assert res.virtual_s < 8.0 + 2.0  # and the flight ended, long before the schedule's end
    assert Excitation(fcfg).duration_s + guided[0].t_wall_s > 10.0
