"""What the simulator's realism does to a vehicle, measured in-process (pure simulation, no
sockets, deterministic: the same numbers on every machine).

Usage::

    python benchmarks/sim_realism.py

Prints, for a PX4-flavoured vehicle hovering at 2 m in Hold (and ArduCopter where stated):
- an estimator *reset* of 3 m north (flagged) and a *glitch* of 2 m north (unflagged, 5 s):
  how far the true vehicle moved, and the reset counter;
- the default correlated EKF error: σ per axis and its lag-τ autocorrelation;
- the link: delivered fraction and delay percentiles of 10⁴ datagrams for delay 40 ms,
  jitter 10 ms, loss 5 %;
- ArduCopter REQUEST_DATA_STREAM(ALL, 4 Hz) after SET_MESSAGE_INTERVAL 50 Hz: the
  LOCAL_POSITION_NED rate before and after;
- a reboot at 2 s for 1.5 s: the silence, and time_boot_ms of the first ATTITUDE after it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mavguide.config import Config
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.link import LinkModel
from mavguide_sim.simulation import Simulation

_GCS, _RX = MavlinkCodec(255, 190), MavlinkCodec(0, 0)


def _wire(msg):  # type: ignore[no-untyped-def]
    (out,) = _RX.feed(_GCS.encode(msg))
    return out


def _sim(flavour: str = "px4", *, hover: bool = True, **kw: object) -> Simulation:
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, autopilot=flavour, start_on_ground=not hover, **kw),
        truth=dataclasses.replace(cfg.truth, initial_state=(0, 0, 2.0 if hover else 0.0, 0, 0, 0, 0, 0)),
    )
    return Simulation(cfg, now=0.0)


def _fly(sim: Simulation, until: float, dt: float = 0.01) -> list:  # type: ignore[type-arg]
    t, out = sim.t0 + sim.sim_time_s, []
    while t < until - 1e-9:
        t = min(t + dt, until)
        out += sim.advance(t)
    return out


def main() -> None:
    for kind, d in (("reset", 3.0), ("glitch", 2.0)):
        sim = _sim(estimator_events=((1.0, kind, d, 0.0, 0.0),), ekf_noise_pos_m=0.0, glitch_duration_s=5.0)
        _fly(sim, 0.99)
        p0 = sim.vehicle.state[0:3].copy()
        _fly(sim, 5.9)
        moved = sim.vehicle.state[0:3] - p0
        print(f"estimator {kind} of {d:.1f} m north, PX4 Hold: the vehicle moved "
              f"{np.linalg.norm(moved):.3f} m (north {moved[1]:+.3f} m), "
              f"reset_counter {sim.estimator.reset_counter}")
    sim = _sim()
    err = []
    for k in range(1, 12001):
        _fly(sim, k * 0.01)
        err.append(sim.estimator.local(np.zeros(8))[0:3] - sim.estimator.offset_enu_m)
    e = np.array(err)
    lag = int(sim.cfg.ekf_noise_tau_s / 0.01)
    rho = np.corrcoef(e[:-lag, 0], e[lag:, 0])[0, 1]
    print(f"EKF error (defaults σ {sim.cfg.ekf_noise_pos_m} m, τ {sim.cfg.ekf_noise_tau_s} s), 120 s: "
          f"σ = {np.round(e.std(axis=0), 4).tolist()} m, autocorrelation at τ {rho:.2f} "
          f"(e⁻¹ = {math.exp(-1):.2f})")
    link = LinkModel(0.04, 0.01, 0.05, np.random.default_rng(0))
    sent = np.arange(10000) * 0.005
    times = [link.schedule(float(t)) for t in sent]
    delays = np.array([t - s for t, s in zip(times, sent, strict=True) if t is not None]) * 1e3
    print(f"link 40 ms + U(0, 10 ms), loss 5 %: delivered {len(delays) / 100:.1f} %, delay ms p50 "
          f"{np.percentile(delays, 50):.1f} p99 {np.percentile(delays, 99):.1f} max {delays.max():.1f}")
    sim = _sim("ardupilot", hover=False)
    sim.receive(_wire(m.MAVLink_command_long_message(1, 1, 511, 0, 32, 20000, 0, 0, 0, 0, 0)), 0.0)

    def lpn_rate(out: list, span: float) -> float:  # type: ignore[type-arg]
        return sum(o.msg.get_type() == "LOCAL_POSITION_NED" for o in out) / span

    r0 = lpn_rate(_fly(sim, 2.0), 2.0)
    sim.receive(_wire(m.MAVLink_request_data_stream_message(1, 1, 0, 4, 1)), 2.0)
    r1 = lpn_rate(_fly(sim, 6.0), 4.0)
    print(f"ArduCopter LOCAL_POSITION_NED: {r0:.1f} Hz after SET_MESSAGE_INTERVAL 50 Hz, "
          f"{r1:.1f} Hz after REQUEST_DATA_STREAM(ALL, 4 Hz)")
    sim = _sim(hover=False, reboot_at_s=2.0, reboot_duration_s=1.5)
    out = _fly(sim, 2.0)
    last = max(o.msg.time_boot_ms for o in out if o.msg.get_type() == "ATTITUDE")
    t, first = 2.0, None
    while first is None:
        t += 0.01
        att = [o.msg for o in _fly(sim, t) if o.msg.get_type() == "ATTITUDE"]
        if att:
            first = att[0].time_boot_ms
    print(f"reboot at 2.0 s for 1.5 s: last time_boot_ms {last}, silent {t - 2.0:.2f} s, "
          f"first after {first} ms, boot {sim.boot_count}")


if __name__ == "__main__":
    main()
