"""The NMPC's data, shared by the solver paths (``mavguide.control.nmpc`` builds and solves;
``mavguide.control.fastrti`` is its compiled path): the decision-vector :class:`Layout` and the
solve result :class:`Plan`. Pure dataclasses, imported by both without a cycle."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mavguide.control import backstepping as bs
from mavguide.control.model import NU, NX

__all__ = ["Layout", "Plan"]


@dataclass(frozen=True, slots=True)
class Layout:
    """Where x̂_i, û_i and the slack s₀ sit in the decision vector w.

    w = [x̂₀ (8), û₀ (4), s₀ (``n_slack`` = 0 or 1), x̂₁, û₁, …, x̂_{N−1}, û_{N−1}, x̂_N]:
    the slack exists only at stage 0, so hpipm sees 4 inputs per later stage.
    """

    n: int
    n_slack: int

    @property
    def nw(self) -> int:
        """Length of w."""
        return self.n * (NX + NU) + NX + self.n_slack

    def x_at(self, i: int) -> int:
        """Index of x̂_i."""
        return 0 if i == 0 else NX + NU + self.n_slack + (i - 1) * (NX + NU)

    def u_at(self, i: int) -> int:
        """Index of û_i."""
        return self.x_at(i) + NX

    @property
    def slack_at(self) -> int:
        """Index of s₀ (only when ``n_slack`` = 1)."""
        return NX + NU

    def unpack(self, w: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """(X (N+1, 8), U (N, 4), s₀) from w."""
        n, k0 = self.n, NX + NU + self.n_slack
        x = np.empty((n + 1, NX))
        u = np.empty((n, NU))
        x[0], u[0] = w[0:NX], w[NX:NX + NU]
        body = w[k0: k0 + (n - 1) * (NX + NU)].reshape(n - 1, NX + NU)
        x[1:n], u[1:n] = body[:, :NX], body[:, NX:]
        x[n] = w[self.nw - NX:]
        return x, u, float(w[self.slack_at]) if self.n_slack else 0.0

    def pack(self, x: NDArray[np.float64], u: NDArray[np.float64], slack: float = 0.0) -> NDArray[np.float64]:
        """w from X (N+1, 8), U (N, 4) and s₀."""
        n, k0 = self.n, NX + NU + self.n_slack
        w = np.empty(self.nw)
        w[0:NX], w[NX:NX + NU] = x[0], u[0]
        if self.n_slack:
            w[self.slack_at] = slack
        w[k0: k0 + (n - 1) * (NX + NU)] = np.hstack([x[1:n], u[1:n]]).ravel()
        w[self.nw - NX:] = x[n]
        return w


@dataclass(frozen=True, slots=True)
class Plan:
    """Result of one NMPC solve.

    ``u`` (N, 4) inputs, ``x`` (N+1, 8) predicted states (ENU/FLU), ``t_s`` the reference
    time of ``x[0]``.  ``status`` is the solver's return status; ``success`` means a usable,
    finite first input inside the box.  ``contraction`` is z₂ᵀ[μ − R(S v_b + F û₀)] (≤ 0:
    (7e) holds); ``slack`` its soft-constraint slack s₀.  ``solve_s`` is CasADi's own wall time
    (``stats()``) for ``sqp`` / ``ipopt``; NaN on the ``rti`` fast path, which skips ``stats()``
    (``Guidance`` times every solve with its injected clock instead).  ``xr1``/``acc1`` are
    x_r, η̈_r at t_s + δ; ``certificate`` the discrete certificate of ``u[0]`` (stability
    ``"discrete"``; ``u[0]`` is then already the projected, admissible input; the ``fastrti`` path
    computes it in every mode, with ``scale`` NaN when nothing was projected).  ``multiplier`` is
    the QP's (or NLP's) multiplier λ ≥ 0 of the stage-0 contraction row (0 without one); the next
    tick weights the discrete certificate's curvature in its Hessian with it.
    """

    status: str
    success: bool
    u: NDArray[np.float64]
    x: NDArray[np.float64]
    t_s: float
    horizon: int
    iterations: int
    solve_s: float
    slack: float
    contraction: float
    cost: float
    xr0: NDArray[np.float64] = field(default_factory=lambda: np.full(NX, np.nan))
    acc0: NDArray[np.float64] = field(default_factory=lambda: np.full(NU, np.nan))
    xr1: NDArray[np.float64] = field(default_factory=lambda: np.full(NX, np.nan))
    acc1: NDArray[np.float64] = field(default_factory=lambda: np.full(NU, np.nan))
    certificate: bs.Certificate | None = None
    multiplier: float = 0.0

    @property
    def u0(self) -> NDArray[np.float64]:
        """The first input û₀* (4,)."""
        return self.u[0]
