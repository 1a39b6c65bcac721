"""The radio / serial link between companion and autopilot: delay, jitter, loss, order kept.

:class:`LinkModel` decides, for one datagram handed to the link at ``now``, when it comes
out (``now + delay + U(0, jitter)``) or that it is lost.  A serial line and a MAVLink radio
deliver in order, so a datagram never overtakes the one before it (delivery times are made
non-decreasing).  Pure and seeded: the server (:mod:`mavguide_sim.server`) calls it with the
loop's clock and schedules the delivery.

Loss is i.i.d. (probability ``loss`` per datagram) and, optionally, bursty: a
:class:`BurstChannel` is a continuous-time Gilbert-Elliott channel, a two-state Markov process
(good / bad) with exponentially distributed sojourns.  In the good state a datagram is lost
with the i.i.d. probability, in the bad state with ``bad_loss`` (1 by default: nothing passes).
That is how a Wi-Fi link fails: drops of 100-300 ms at a time (interference, a roaming or
rate-adaptation stall, a microwave oven), not independent single frames.  The state is in time,
not per datagram, so a 50 Hz and a 1 Hz stream see the same drops; one channel serves both
directions (a burst silences uplink and downlink alike, as on one shared radio channel).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from mavguide.config import SimConfig

__all__ = ["BurstChannel", "LinkModel", "links_from_config"]

_ORDER_EPS_S = 1e-6
#: bad intervals older than this before the newest query are forgotten (s)
_BURST_MEMORY_S = 30.0


class BurstChannel:
    """Continuous-time Gilbert-Elliott channel state: good / bad over time (pure, seeded).

    Parameters
    ----------
    good_mean_s
        Mean sojourn in the good state (s), > 0: the mean time between the starts of bursts
        is ``good_mean_s + bad_mean_s``.
    bad_mean_s
        Mean sojourn in the bad state (s), > 0: the mean length of a burst.
    bad_loss
        Probability that a datagram sent during a burst is lost, in [0, 1].
    rng
        Random generator (seeded by the caller); only the sojourns are drawn from it.

    Notes
    -----
    The process starts in the good state at the first time it is asked about and is drawn
    forward lazily; queries may come in any order within ``_BURST_MEMORY_S`` of the newest
    (uplink and downlink ask with their own send times).  The stationary fraction of time in
    the bad state is ``bad_mean_s / (good_mean_s + bad_mean_s)``.
    """

    def __init__(
        self, good_mean_s: float, bad_mean_s: float, bad_loss: float, rng: np.random.Generator
    ) -> None:
        if not (good_mean_s > 0 and bad_mean_s > 0 and 0.0 <= bad_loss <= 1.0):
            raise ValueError("burst channel: mean sojourns must be > 0 and bad_loss in [0, 1]")
        self.good_mean_s, self.bad_mean_s = float(good_mean_s), float(bad_mean_s)
        self.bad_loss = float(bad_loss)
        self._rng = rng
        self._starts: list[float] = []  # bad intervals [start, end), in time order
        self._ends: list[float] = []
        self._horizon_s = math.nan  # the process is drawn up to here (the end of a good sojourn)
        self.bursts = 0

    def _extend(self, t: float) -> None:
        """Draw the process forward past ``t`` (it starts, good, at the first ``t`` asked)."""
        if math.isnan(self._horizon_s):
            self._horizon_s = t + self._rng.exponential(self.good_mean_s)
        while self._horizon_s <= t:
            start = self._horizon_s
            end = start + self._rng.exponential(self.bad_mean_s)
            self._starts.append(start)
            self._ends.append(end)
            self.bursts += 1
            self._horizon_s = end + self._rng.exponential(self.good_mean_s)

    def bad(self, t: float) -> bool:
        """True when the channel is in its bad state at time ``t`` (s)."""
        self._extend(t)
        keep = bisect.bisect_left(self._ends, t - _BURST_MEMORY_S)
        if keep > 0:  # forget what no query can still ask about
            del self._starts[:keep], self._ends[:keep]
        i = bisect.bisect_right(self._starts, t) - 1
        return i >= 0 and t < self._ends[i]

    def intervals(self, t0: float, t1: float) -> list[tuple[float, float]]:
        """The bad intervals [start, end) that overlap [t0, t1) (s), drawn up to ``t1``; a fresh
        channel starts at ``t0``."""
        self._extend(t0)
        self._extend(t1)
        return [(s, e) for s, e in zip(self._starts, self._ends, strict=True) if s < t1 and e > t0]


class LinkModel:
    """One direction of the link.

    Parameters
    ----------
    delay_s
        Fixed latency (s), ≥ 0.
    jitter_s
        Extra delay drawn uniformly from [0, jitter_s] per datagram (s), ≥ 0.
    loss
        Probability that a datagram is dropped, in [0, 1] (in the good state of ``burst``).
    rng
        Random generator (seeded by the caller).
    burst
        The bursty-loss channel this direction shares with the other one; None: i.i.d. only.
    bytes_per_s
        A serial line's byte rate (``sim.baud`` / 10; 0: no limit): a datagram is on the line
        for its length over this, after the ones before it (its delivery is that much later).
    """

    def __init__(
        self,
        delay_s: float,
        jitter_s: float,
        loss: float,
        rng: np.random.Generator,
        burst: BurstChannel | None = None,
        bytes_per_s: float = 0.0,
    ) -> None:
        if delay_s < 0 or jitter_s < 0 or not 0.0 <= loss <= 1.0 or bytes_per_s < 0:
            raise ValueError("link: delay, jitter and bytes_per_s must be >= 0 and loss in [0, 1]")
        self.bytes_per_s = float(bytes_per_s)
        self._line_free_s = -np.inf  # a serial line: when the last datagram's bytes are out
        self.delay_s, self.jitter_s, self.loss = float(delay_s), float(jitter_s), float(loss)
        self.burst = burst
        self._rng = rng
        self._last_s = -np.inf
        self.sent = 0
        self.lost = 0
        self.lost_in_burst = 0

    @property
    def immediate(self) -> bool:
        """True when the link adds nothing (delivery at once, nothing lost)."""
        return (self.delay_s == 0.0 and self.jitter_s == 0.0 and self.loss == 0.0 and self.burst is None
                and self.bytes_per_s == 0.0)

    def schedule(self, now: float, n_bytes: int = 0, extra_s: float = 0.0) -> float | None:
        """Delivery time (s, same clock as ``now``) of a datagram of ``n_bytes`` sent at ``now``
        and leaving its sender ``extra_s`` later (s); None if lost."""
        self.sent += 1
        if self.bytes_per_s > 0.0 and n_bytes > 0:  # on the line after the bytes before it
            self._line_free_s = max(self._line_free_s, now) + n_bytes / self.bytes_per_s
            extra_s = max(extra_s, self._line_free_s - now)
        in_burst = self.burst is not None and self.burst.bad(now)
        p = self.burst.bad_loss if in_burst and self.burst is not None else self.loss
        if p > 0.0 and self._rng.random() < p:
            self.lost += 1
            self.lost_in_burst += int(in_burst)
            return None
        t = now + extra_s + self.delay_s + (self._rng.random() * self.jitter_s if self.jitter_s > 0 else 0.0)
        # in order: never overtakes the previous datagram; strictly later, because the event
        # loop does not keep the order of two callbacks scheduled for the same instant
        t = max(t, self._last_s + _ORDER_EPS_S)
        self._last_s = t
        return t


def links_from_config(cfg: SimConfig) -> tuple[LinkModel, LinkModel]:
    """(uplink companion -> vehicle, downlink vehicle -> companion) from ``[sim]``; with
    ``sim.burst_good_s`` > 0 both share one :class:`BurstChannel`.  With ``sim.baud`` the uplink
    is a serial line of baud / 10 bytes/s; the downlink's line is the vehicle's transmit buffer
    (:class:`mavguide_sim.bandwidth.SerialTx`, in the simulation), whose delay each message carries."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(3)  # the first two: the i.i.d. streams of before
    up_rng, down_rng, burst_rng = (np.random.default_rng(s) for s in seeds)
    burst = (BurstChannel(cfg.burst_good_s, cfg.burst_bad_s, cfg.burst_loss, burst_rng)
             if cfg.burst_good_s > 0 else None)
    return (
        LinkModel(cfg.uplink_delay_s, cfg.uplink_jitter_s, cfg.uplink_loss, up_rng, burst,
                  bytes_per_s=cfg.baud / 10.0),
        LinkModel(cfg.downlink_delay_s, cfg.downlink_jitter_s, cfg.downlink_loss, down_rng, burst),
    )
