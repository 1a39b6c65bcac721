"""C source of the ``fastrti`` QP: a Riccati recursion inside a primal–dual active-set loop.

The RTI QP of the guidance step (x̂₀ pinned, so Δx₀ = 0), in the stage-wise form

    min  Σ_{i<N} ½Δx_iᵀH^xx_iΔx_i + Δx_iᵀH^xu_iΔu_i + ½Δu_iᵀH^uu_iΔu_i + g^x_iᵀΔx_i + g^u_iᵀΔu_i
         + ½Δx_NᵀH^xx_NΔx_N + g^x_NᵀΔx_N + W·s
    s.t. Δx_{i+1} = A_iΔx_i + B_iΔu_i + d_i              (linearised (8b); d_i the defect)
         −u_max − ū_i ≤ Δu_i ≤ u_max − ū_i                 (7d), ū the linearisation point
         aᵀΔu₀ − s ≤ b,  s ≥ 0                             the one stage-0 row (HAS_SLACK: soft, L1)
         (without HAS_SLACK the row is hard and s = 0)

is solved by a primal–dual active-set method (Hintermüller, Ito, Kunisch, SIAM J. Optim. 13(3),
2003, "The primal-dual active set strategy as a semismooth Newton method"): the working set
fixes some inputs at a bound (and the row at equality, or at its L1 saturation μ = W); each
iteration solves the equality-constrained QP exactly with one backward Riccati recursion
(O(N·n_x³), the stage-0 problem with the row as a 4+1 KKT system) and a forward rollout, then
moves every bound whose multiplier has the wrong sign out of the set and every violated bound
into it.  Converged when the set does not change (then the point is the unique KKT point of the
strictly convex QP).  When the number of such changes has not dropped for 10 iterations, only the
last of them is made (Murty's least-index rule, as in Júdice & Pires' block principal pivoting
for strictly monotone LCPs, 1994), which breaks the cycles block pivoting can fall into when the
box is active at many stages; what still does not settle within the cap is reported (status 1).
The working set of the previous tick, shifted by one stage, is the warm start.  No allocation:
every buffer is passed in.

Status codes (``info[0]``): 0 solved, 1 iteration cap reached, 2 a reduced Hessian not positive
definite, 3 non-finite data or result, 4 the linearisation failed.  Anything but 0 means the
caller flies h(x).

The horizon N is a run-time argument, so one compiled library serves every N.  The C is the
shipped file ``fastrti_qp.c`` next to this module (compilers and linters see it); it is
completed with ``#define``s (problem sizes, u_max, δ, W) and the CasADi-generated stage functions
``fr_s0`` / ``fr_sg`` / ``fr_tm`` (linearisation), ``fr_c0`` / ``fr_cg`` / ``fr_ct`` (cost) and
``fr_ex`` (extras), then compiled.
"""

from __future__ import annotations

from importlib import resources

__all__ = ["SOURCE", "SOURCE_FILE"]

#: The shipped C file (package data of ``mavguide.control``).
SOURCE_FILE = "fastrti_qp.c"
#: Its text, appended to the generated stage functions and the problem's ``#define``s.
SOURCE = resources.files("mavguide.control").joinpath(SOURCE_FILE).read_text(encoding="utf-8")
