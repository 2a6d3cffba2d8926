"""RGA (eq. 1), its low-frequency limit with poles at s = 0, pairing (eq. 2), P (eq. 10).

Golden values: eq. (23) of the paper (lambda_11 = 1.0102 at every point); the 2 x 2
example is computed by hand (lambda_11 = 1/(1 - g12 g21/(g11 g22))); the limits are
checked against an independent evaluation of Lambda(G(jw)) at small w with
python-control.
"""

from __future__ import annotations

import itertools
import math

import control
import numpy as np
import pytest
from aero_rt.controllers.errors import DesignError, PairingError
from aero_rt.controllers.rga import (
    laurent_coefficients,
    low_frequency_limit,
    pairing,
    rga,
    rga_at,
    rga_matrix,
    selection_matrix,
)
from aero_rt.controllers.statespace import StateSpace, series, tf_to_ss
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from aero_rt.model.plant import PlantParams, linearize

P = PlantParams()


def _plant(theta_eq: float) -> StateSpace:
    lm = linearize(theta_eq, P)
    return StateSpace(lm.A, lm.B, lm.C, lm.D)


def _diag(systems: list[StateSpace]) -> StateSpace:
    import scipy.linalg as sla

    return StateSpace(
        sla.block_diag(*[s.A for s in systems]) if any(s.n_states for s in systems)
        else np.zeros((0, 0)),
        sla.block_diag(*[s.B for s in systems]),
        sla.block_diag(*[s.C for s in systems]),
        sla.block_diag(*[s.D for s in systems]),
    )


def test_two_by_two_by_hand() -> None:
    L = rga(np.array([[1.0, 2.0], [3.0, 4.0]]))
    # lambda_11 = 1 / (1 - 2*3/(1*4)) = -2
    assert np.allclose(L, [[-2.0, 3.0], [3.0, -2.0]])


@pytest.mark.parametrize(
    "theta_deg", [-60.0, -57.29577951308232, -20.0, 0.0, 30.0, 57.29577951308232]
)
def test_aero_rga_is_eq_23_everywhere(theta_deg: float) -> None:
    L = rga(_plant(math.radians(theta_deg)))
    assert round(L[0, 0], 4) == 1.0102 and round(L[1, 1], 4) == 1.0102  # eq. (23)
    assert round(L[0, 1], 4) == -0.0102 and round(L[1, 0], 4) == -0.0102


@pytest.mark.parametrize("theta_eq", [-1.0, 0.0, 1.0])
def test_limit_matches_small_frequency_evaluation(theta_eq: float) -> None:
    G = _plant(theta_eq)
    sys = control.ss(G.A, G.B, G.C, G.D)
    near_zero = rga_matrix(np.asarray(sys(1e-6j)))  # independent: python-control's evaluation
    assert np.allclose(rga(G), near_zero.real, atol=1e-5)
    assert np.allclose(near_zero.imag, 0.0, atol=1e-5)


def test_row_scaling_exponents_of_the_aero() -> None:
    # yaw row has a pole at s = 0 (a = 1); at theta = 0 the pitch row has one too
    _, a, b = low_frequency_limit(_plant(1.0))
    assert a.tolist() == [0.0, 1.0] and b.tolist() == [0.0, 0.0]
    _, a0, _ = low_frequency_limit(_plant(0.0))
    assert a0.tolist() == [1.0, 1.0]


def test_mixed_exponents_need_potentials() -> None:
    # G = [[1/s, 1], [1, 1]]: Lambda(s) has lambda_11 = 1/(1 - s) -> 1 (by hand)
    one = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[1.0]])
    integ = tf_to_ss([1.0], [1.0, 0.0])
    A = integ.A
    G = StateSpace(A, np.hstack([integ.B, np.zeros((1, 1))]), np.vstack([integ.C, [[0.0]]]),
                   [[0.0, 1.0], [1.0, 1.0]])
    assert one.n_states == 0
    assert np.allclose(rga(G), np.eye(2))


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, (3, 3), elements=st.floats(-2.0, 2.0)),
    st.lists(st.integers(0, 2), min_size=3, max_size=3),
    st.lists(st.integers(0, 1), min_size=3, max_size=3),
    st.lists(st.booleans(), min_size=3, max_size=3),
)
def test_rga_invariant_to_dynamic_row_and_column_scaling(
    G0: np.ndarray, row_poles: list[int], col_poles: list[int], row_zero: list[bool]
) -> None:
    """diag(r(s)) G0 diag(c(s)) with integrators (and zeros at s = 0) has Lambda(G0).

    Elements are either exactly 0 or at least 0.01 in size: an element a billion times
    smaller than its neighbours is below the resolution of any numerical limit.
    """
    G0 = np.where(np.abs(G0) < 0.01, 0.0, G0)
    if np.linalg.cond(G0) > 1e3:
        return
    def siso(n_int: int, zero: bool, pole: float) -> StateSpace:
        num = np.polymul([1.0, 0.0], [1.0]) if zero else np.array([1.0])
        den = np.polymul(np.array([1.0] + [0.0] * n_int), [1.0, pole])
        return tf_to_ss(num, den)

    row_specs = zip(row_poles, row_zero, strict=True)
    rows = _diag([siso(k, z, 1.0 + i) for i, (k, z) in enumerate(row_specs)])
    cols = _diag([siso(k, False, 2.0 + i) for i, k in enumerate(col_poles)])
    static = StateSpace(np.zeros((0, 0)), np.zeros((0, 3)), np.zeros((3, 0)), G0)
    G = series(series(cols, static), rows)
    assert np.allclose(rga(G), rga_matrix(G0), atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (4, 4), elements=st.floats(-3.0, 3.0)))
def test_rows_and_columns_sum_to_one(M: np.ndarray) -> None:
    if np.linalg.cond(M) > 1e6:
        return
    L = rga_matrix(M)
    assert np.allclose(L.sum(axis=0), 1.0) and np.allclose(L.sum(axis=1), 1.0)


def test_singular_gain_refused() -> None:
    with pytest.raises(DesignError, match="expected a non-singular gain matrix"):
        rga(np.array([[1.0, 1.0], [1.0, 1.0]]))


def test_non_square_refused() -> None:
    with pytest.raises(DesignError, match=r"expected a square n x n plant, got 2 x 3"):
        rga(np.ones((2, 3)))


def test_laurent_coefficients_of_an_integrator_plus_lag() -> None:
    # g(s) = 1/(s (s + 2)) = 1/(2 s) - 1/4 + s/8 - ...
    g = tf_to_ss([1.0], [1.0, 2.0, 0.0])
    c = laurent_coefficients(g)
    assert c[-1][0, 0] == pytest.approx(0.5)
    assert c[0][0, 0] == pytest.approx(-0.25)
    assert c[1][0, 0] == pytest.approx(0.125)


def test_rga_at_frequency_matches_direct_evaluation() -> None:
    G = _plant(1.0)
    sys = control.ss(G.A, G.B, G.C, G.D)
    for w in (0.1, 1.0, 10.0):
        Gjw = np.asarray(sys(1j * w))
        assert np.allclose(rga_at(G, w), Gjw * np.linalg.inv(Gjw).T)
    assert np.allclose(rga_at(G, 0.0), rga(G))


def test_aero_pairing_and_selection_is_eq_28() -> None:
    pairs = pairing(rga(_plant(1.0)))
    assert pairs == [(0, 0), (1, 1)]  # V_mp -> theta, V_my -> psi
    assert selection_matrix(pairs, 2).tolist() == [[1.0, 0.0], [0.0, 1.0]]  # eq. (28)


def test_off_diagonal_pairing_and_its_selection() -> None:
    L = rga(np.array([[1.0, 2.0], [3.0, 4.0]]))
    pairs = pairing(L)
    assert pairs == [(0, 1), (1, 0)]  # input 0 -> output 1 (lambda = 3 beats -2)
    assert selection_matrix(pairs, 2).tolist() == [[0.0, 1.0], [1.0, 0.0]]


def _best_cost(L: np.ndarray) -> tuple[float, tuple[int, ...]]:
    n = L.shape[0]
    perms = list(itertools.permutations(range(n)))
    costs = [sum(abs(L[j, p[j]] - 1.0) for j in range(n)) for p in perms]
    i = int(np.argmin(costs))
    return costs[i], perms[i]


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (4, 4), elements=st.floats(-3.0, 3.0)))
def test_pairing_is_the_brute_force_optimum(M: np.ndarray) -> None:
    if np.linalg.cond(M) > 1e6:
        return
    L = rga_matrix(M)
    cost, _ = _best_cost(L)
    try:
        pairs = pairing(L)
    except PairingError:
        # refused only if some optimal assignment sits on a negative element
        n = L.shape[0]
        optimal = [p for p in itertools.permutations(range(n))
                   if math.isclose(sum(abs(L[j, p[j]] - 1.0) for j in range(n)), cost,
                                   rel_tol=1e-9, abs_tol=1e-12)]
        assert any(any(L[j, p[j]] < 0 for j in range(n)) for p in optimal)
        return
    got = sum(abs(L[j, k] - 1.0) for k, j in pairs)
    assert got == pytest.approx(cost, rel=1e-9, abs=1e-12)
    assert all(L[j, k] >= 0 for k, j in pairs)


def test_negative_pairing_refused_with_message() -> None:
    # Lambda = [[-1, 6, -4], [2, -2, 1], [0, -3, 4]]: the closest-to-1 permutation
    # (outputs 0, 1, 2 -> inputs 0, 2, 1; cost 6, found by brute force) uses lambda = -1
    M = np.array([[1.0, -3.0, 2.0], [2.0, -2.0, 1.0], [0.0, -3.0, 3.0]])
    L = rga(M)
    assert np.allclose(L, [[-1.0, 6.0, -4.0], [2.0, -2.0, 1.0], [0.0, -3.0, 4.0]])
    assert _best_cost(L) == (6.0, (0, 2, 1))
    with pytest.raises(PairingError) as info:
        pairing(L)
    assert str(info.value) == (
        "pairing: the closest-to-1 assignment pairs input 0 with output 0 on a negative RGA "
        "element (lambda = -1); expected positive paired elements (a negative pairing loses "
        "integrity)"
    )
