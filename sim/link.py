"""The radio / serial link between companion and autopilot: delay, jitter, loss, order kept.

:class:`LinkModel` decides, for one datagram handed to the link at ``now``, when it comes
out (``now + delay + U(0, jitter)``) or that it is lost (probability ``loss``).  A serial
line and a MAVLink radio deliver in order, so a datagram never overtakes the one before it
(delivery times are made non-decreasing).  Pure and seeded: the server
(:mod:`mavguide_sim.server`) calls it with the loop's clock and schedules the delivery.
"""

from __future__ import annotations

import numpy as np

from mavguide.config import SimConfig

__all__ = ["LinkModel", "links_from_config"]

_ORDER_EPS_S = 1e-6


class LinkModel:
    """One direction of the link.

    Parameters
    ----------
    delay_s
        Fixed latency (s), ≥ 0.
    jitter_s
        Extra delay drawn uniformly from [0, jitter_s] per datagram (s), ≥ 0.
    loss
        Probability that a datagram is dropped, in [0, 1].
    rng
        Random generator (seeded by the caller).
    """

    def __init__(self, delay_s: float, jitter_s: float, loss: float, rng: np.random.Generator) -> None:
        if delay_s < 0 or jitter_s < 0 or not 0.0 <= loss <= 1.0:
            raise ValueError("link: delay and jitter must be >= 0 and loss in [0, 1]")
        self.delay_s, self.jitter_s, self.loss = float(delay_s), float(jitter_s), float(loss)
        self._rng = rng
        self._last_s = -np.inf
        self.sent = 0
        self.lost = 0

    @property
    def immediate(self) -> bool:
        """True when the link adds nothing (delivery at once, nothing lost)."""
        return self.delay_s == 0.0 and self.jitter_s == 0.0 and self.loss == 0.0

    def schedule(self, now: float) -> float | None:
        """Delivery time (s, same clock as ``now``) of a datagram sent at ``now``; None if lost."""
        self.sent += 1
        if self.loss > 0.0 and self._rng.random() < self.loss:
            self.lost += 1
            return None
        t = now + self.delay_s + (self._rng.random() * self.jitter_s if self.jitter_s > 0 else 0.0)
        # in order: never overtakes the previous datagram; strictly later, because the event
        # loop does not keep the order of two callbacks scheduled for the same instant
        t = max(t, self._last_s + _ORDER_EPS_S)
        self._last_s = t
        return t


def links_from_config(cfg: SimConfig) -> tuple[LinkModel, LinkModel]:
    """(uplink companion -> vehicle, downlink vehicle -> companion) from ``[sim]``."""
    up_rng, down_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(2))
    return (
        LinkModel(cfg.uplink_delay_s, cfg.uplink_jitter_s, cfg.uplink_loss, up_rng),
        LinkModel(cfg.downlink_delay_s, cfg.downlink_jitter_s, cfg.downlink_loss, down_rng),
    )
