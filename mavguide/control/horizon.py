"""Algorithm 1's horizon adaptation as a small pure policy.

Given the measured wall-clock time t_p of the last solve (step 4): N − ΔN if t_p > δ,
N + ΔN if t_p < ω·δ, else N; clamped to [N_min, N_max].  It never reads a clock.

δ here is the daemon's one solve budget (:func:`mavguide.config.solve_timing`, ``horizon.budget_s``,
0.6·controller.dt_s by default), not the control period: a tick waits the budget plus a margin
for the solve, so a solve judged on time is always flown and N shrinks while a slow solve is
still flown, before solves become late.  The daemon's loop hands it as t_p the time from the
tick's deadline to the solve's result when that is longer than the solve
(:meth:`mavguide.link.loop.GuidanceLoop.solve_finished`): on a computer short of CPU the
scheduler's delay and the tick's own work eat the same budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavguide.config import BUDGET_FRACTION, HorizonConfig

__all__ = ["HorizonPolicy"]


@dataclass(frozen=True, slots=True)
class HorizonPolicy:
    """Algorithm 1, step 4: the next horizon from the measured solve time.

    Parameters
    ----------
    n_min, n_max : int
        The range of N (``horizon.n_min``, ``horizon.n_max``).
    delta_n : int
        ΔN (``horizon.delta_n``).
    omega : float
        ω ∈ (0, 1) (``horizon.omega``): N grows only when t_p < ω·δ.
    budget_s : float
        The δ that t_p is compared with: the solve budget (s; ``horizon.budget_s``, default
        0.6·``controller.dt_s``).
    adaptive : bool, optional
        False: N stays where it is (clamped to the range).

    Examples
    --------
    >>> p = HorizonPolicy(n_min=2, n_max=10, delta_n=2, omega=0.5, budget_s=0.1)
    >>> p.next_n(7, 0.2), p.next_n(7, 0.01), p.next_n(7, 0.07), p.next_n(9, 0.01), p.next_n(3, 0.5)
    (5, 9, 7, 10, 2)
    """

    n_min: int
    n_max: int
    delta_n: int
    omega: float
    budget_s: float
    adaptive: bool = True

    @classmethod
    def from_config(cls, cfg: HorizonConfig, dt_s: float) -> HorizonPolicy:
        """Policy of a config section; the budget defaults to 0.6·``dt_s`` (the controller's δ)."""
        return cls(
            n_min=cfg.n_min, n_max=cfg.n_max, delta_n=cfg.delta_n, omega=cfg.omega,
            budget_s=cfg.budget_s if cfg.budget_s is not None else BUDGET_FRACTION * dt_s,
            adaptive=cfg.adaptive,
        )

    def next_n(self, n: int, t_p_s: float) -> int:
        """The next horizon: N − ΔN if t_p > δ, N + ΔN if t_p < ω·δ, else N; clamped.

        Parameters
        ----------
        n : int
            The horizon of the solve that was timed.
        t_p_s : float
            Its wall-clock time (s). A non-finite t_p (a solve that never returned) counts as too slow.

        Returns
        -------
        int
            N for the next solve, in [n_min, n_max].
        """
        if not self.adaptive:
            return min(max(n, self.n_min), self.n_max)
        if not math.isfinite(t_p_s) or t_p_s > self.budget_s:
            n = n - self.delta_n
        elif t_p_s < self.omega * self.budget_s:
            n = n + self.delta_n
        return min(max(n, self.n_min), self.n_max)
