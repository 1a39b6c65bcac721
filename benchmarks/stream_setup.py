"""How long the daemon takes to get every stream it relies on, on the one loop's virtual clock.

Usage::

    python benchmarks/stream_setup.py

The daemon's GuidanceLoop against the simulated PX4 / ArduCopter (:class:`mavguide_sim.flight.
VirtualFlight`, ``controller.law = "lbsc"``, ArduCopter with its default SRn_* = 0), per control
period δ and one-way link delay: the virtual time from the vehicle's first heartbeat until every
wanted stream's SET_MESSAGE_INTERVAL was acknowledged and a sample of each arrived, and the
number of requests sent.  One request of command id 511 is in flight at a time, so this grows
with max(δ, round trip) per stream.  Deterministic: the same numbers on every machine.
"""

from __future__ import annotations

import itertools

from mavguide.config import from_dict
from mavguide_sim.flight import VirtualFlight


def setup_time(autopilot: str, dt_s: float, delay_s: float) -> tuple[float, int, int]:
    """(s from the first heartbeat to every stream there, interval requests sent, streams)."""
    cfg = from_dict({
        "controller": {"dt_s": dt_s, "law": "lbsc"},
        "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                      "speed": 0.3, "origin": "engage", "duration_s": 10.0},
        "sim": {"autopilot": autopilot, "uplink_delay_s": delay_s, "downlink_delay_s": delay_s,
                "uplink_jitter_s": 0.0, "downlink_jitter_s": 0.0},
    })
    fl = VirtualFlight(cfg)
    fl.loop.worker_ready(0.0)
    comp = fl.loop.companion
    t_heard = None
    while fl.now_s < 20.0:
        t = fl.step()
        if comp.vehicle is None:
            continue
        if t_heard is None:
            t_heard = comp.vehicle.last_heartbeat_s
        w = comp.streams.wanted
        if w and not comp.streams.missing(t) and all(comp.streams.is_acknowledged(s.message_id) for s in w):
            sent = sum(comp.retry.tries(f"interval:{s.message_id}") for s in w)
            return t - t_heard, sent, len(w)
    raise RuntimeError(f"{autopilot}: streams not all there after 20 s")


def main() -> None:
    print("autopilot  δ (s)  one-way delay (ms)  streams  requests  all there after (s)")
    for autopilot, dt, delay in itertools.product(("px4", "ardupilot"), (0.02, 0.1), (0.0, 0.04, 0.2)):
        s, sent, n = setup_time(autopilot, dt, delay)
        print(f"{autopilot:9s}  {dt:5.2f}  {delay * 1e3:18.0f}  {n:7d}  {sent:8d}  {s:19.2f}")


if __name__ == "__main__":
    main()
