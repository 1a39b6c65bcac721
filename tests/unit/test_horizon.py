"""Algorithm 1, step 4: N − ΔN if t_p > δ, N + ΔN if t_p < ω·δ, else N; clamped to [N_min, N_max]."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.config import HorizonConfig
from mavguide.control.horizon import HorizonPolicy

SETTINGS = settings(max_examples=50, deadline=None)
DELTA = 0.1
POLICY = HorizonPolicy(n_min=2, n_max=20, delta_n=3, omega=0.3, budget_s=DELTA)


def algorithm1(n: int, t_p: float, p: HorizonPolicy) -> int:
    """The paper's step 4, literally, plus the clamp."""
    if t_p > p.budget_s:
        n = n - p.delta_n
    elif t_p < p.omega * p.budget_s:
        n = n + p.delta_n
    return min(max(n, p.n_min), p.n_max)


def test_decrease_increase_keep() -> None:
    assert POLICY.next_n(10, 0.15) == 7  # too slow
    assert POLICY.next_n(10, 0.01) == 13  # fast
    assert POLICY.next_n(10, 0.05) == 10  # in the band


def test_equality_at_delta_keeps_n() -> None:
    """t_p = δ is not > δ (strict in the paper) and not < ω·δ: N unchanged."""
    assert POLICY.next_n(10, DELTA) == 10
    assert POLICY.next_n(10, math.nextafter(DELTA, 1.0)) == 7


def test_equality_at_omega_delta_keeps_n() -> None:
    """t_p = ω·δ is not < ω·δ (strict): N unchanged; just below it N grows."""
    edge = POLICY.omega * POLICY.budget_s
    assert POLICY.next_n(10, edge) == 10
    assert POLICY.next_n(10, math.nextafter(edge, 0.0)) == 13


def test_clamping() -> None:
    assert POLICY.next_n(3, 1.0) == 2  # 3 − 3 = 0 -> N_min
    assert POLICY.next_n(2, 1.0) == 2
    assert POLICY.next_n(19, 0.0) == 20  # 22 -> N_max
    assert POLICY.next_n(20, 0.0) == 20
    assert POLICY.next_n(50, 0.05) == 20  # out-of-range N is clamped even when unchanged
    assert POLICY.next_n(1, 0.05) == 2


def test_non_finite_solve_time_counts_as_too_slow() -> None:
    assert POLICY.next_n(10, math.nan) == 7
    assert POLICY.next_n(10, math.inf) == 7


def test_non_adaptive_keeps_n() -> None:
    fixed = HorizonPolicy(n_min=2, n_max=20, delta_n=3, omega=0.3, budget_s=DELTA, adaptive=False)
    for t_p in (0.0, 0.05, 0.1, 5.0, math.nan):
        assert fixed.next_n(7, t_p) == 7
    assert fixed.next_n(40, 0.0) == 20


@SETTINGS
@given(
    st.integers(min_value=1, max_value=30),
    st.integers(min_value=1, max_value=30),
    st.integers(min_value=1, max_value=40),
    st.integers(min_value=1, max_value=5),
    st.floats(min_value=0.01, max_value=0.99),
    st.floats(min_value=1e-3, max_value=1.0),
    st.floats(min_value=0.0, max_value=2.0),
)
def test_matches_algorithm1(
    lo: int, span: int, n: int, dn: int, omega: float, budget: float, t_p: float
) -> None:
    p = HorizonPolicy(n_min=lo, n_max=lo + span, delta_n=dn, omega=omega, budget_s=budget)
    got = p.next_n(n, t_p)
    assert got == algorithm1(n, t_p, p)
    assert lo <= got <= lo + span


def test_from_config_defaults_budget_to_the_daemons_solve_budget() -> None:
    """The default budget is 0.6·δ, the daemon's one solve budget (the tick waits it + a margin)."""
    p = HorizonPolicy.from_config(HorizonConfig(n_min=3, n_max=9, delta_n=2, omega=0.4), 0.05)
    assert (p.n_min, p.n_max, p.delta_n, p.omega, p.adaptive) == (3, 9, 2, 0.4, True)
    assert p.budget_s == pytest.approx(0.03)
    q = HorizonPolicy.from_config(HorizonConfig(budget_s=0.02, adaptive=False), 0.1)
    assert q.budget_s == 0.02
    assert not q.adaptive


@pytest.mark.parametrize("n", [2, 7, 20])
def test_sequence_converges_into_band(n: int) -> None:
    """Repeated fast solves grow N by ΔN per tick up to N_max, then slow ones shrink it to N_min."""
    seq = [n]
    for _ in range(10):
        seq.append(POLICY.next_n(seq[-1], 0.0))
    assert seq[-1] == 20
    assert all(b - a in (0, 3) or b == 20 for a, b in itertools.pairwise(seq))
    for _ in range(10):
        seq.append(POLICY.next_n(seq[-1], 1.0))
    assert seq[-1] == 2
