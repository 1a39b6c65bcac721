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

    w = [x̂₀ (nx), û₀ (nu), s₀ (``n_slack`` = 0 or 1), x̂₁, û₁, …, x̂_{N−1}, û_{N−1}, x̂_N]:
    the slack exists only at stage 0, so hpipm sees ``nu`` inputs per later stage.  ``nx`` = 8,
    ``nu`` = 4 for the clock; ``reference.timing = "progress"`` appends the reference time τ to
    the state (nx = 9) and its rate dτ/dt to the input (nu = 5).
    """

    n: int
    n_slack: int
    nx: int = NX
    nu: int = NU

    @property
    def nw(self) -> int:
        """Length of w."""
        return self.n * (self.nx + self.nu) + self.nx + self.n_slack

    def x_at(self, i: int) -> int:
        """Index of x̂_i."""
        return 0 if i == 0 else self.nx + self.nu + self.n_slack + (i - 1) * (self.nx + self.nu)

    def u_at(self, i: int) -> int:
        """Index of û_i."""
        return self.x_at(i) + self.nx

    @property
    def slack_at(self) -> int:
        """Index of s₀ (only when ``n_slack`` = 1)."""
        return self.nx + self.nu

    def unpack(self, w: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """(X (N+1, nx), U (N, nu), s₀) from w."""
        nx, nu = self.nx, self.nu
        n, k0 = self.n, nx + nu + self.n_slack
        x = np.empty((n + 1, nx))
        u = np.empty((n, nu))
        x[0], u[0] = w[0:nx], w[nx:nx + nu]
        body = w[k0: k0 + (n - 1) * (nx + nu)].reshape(n - 1, nx + nu)
        x[1:n], u[1:n] = body[:, :nx], body[:, nx:]
        x[n] = w[self.nw - nx:]
        return x, u, float(w[self.slack_at]) if self.n_slack else 0.0

    def pack(self, x: NDArray[np.float64], u: NDArray[np.float64], slack: float = 0.0) -> NDArray[np.float64]:
        """w from X (N+1, nx), U (N, nu) and s₀."""
        nx, nu = self.nx, self.nu
        n, k0 = self.n, nx + nu + self.n_slack
        w = np.empty(self.nw)
        w[0:nx], w[nx:nx + nu] = x[0], u[0]
        if self.n_slack:
            w[self.slack_at] = slack
        w[k0: k0 + (n - 1) * (nx + nu)] = np.hstack([x[1:n], u[1:n]]).ravel()
        w[self.nw - nx:] = x[n]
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

    ``reference.timing = "progress"``: ``progress_s`` (N+1,) the predicted reference times τ̂_i
    (s; θ = v_t·τ, ``progress_s[0]`` = ``t_s``), ``rate`` (N,) the rates dτ/dt = v_θ/v_t of each
    stage; ``xr0``, ``acc0``, ``xr1``, ``acc1`` are then the reference at τ₀ and τ₀ + δ·rate[0]
    advancing at rate[0] (:func:`mavguide.control.reference.at_rate`), the one the certificate
    and h(x) are defined against.  Both empty for a clock plan.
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
    progress_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    rate: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    @property
    def u0(self) -> NDArray[np.float64]:
        """The first input û₀* (4,)."""
        return self.u[0]

    @property
    def rate0(self) -> float:
        """The first stage's rate dτ/dt of the reference time (v_θ/v_t): the progress the plan
        flies this step; 1 for a clock plan (``rate`` empty)."""
        return float(self.rate[0]) if self.rate.size else 1.0
