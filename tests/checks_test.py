"""Robustness checks: Vinnicombe's nu-gap and stability margin, stability of sampled loops.

Golden values by hand: for g1 = 1/s, g2 = 1/(s + a) the chordal distance is
a / sqrt((w^2 + 1)(w^2 + a^2 + 1)), whose supremum (w -> 0) is a / sqrt(1 + a^2); for
static gains it is |k1 - k2| / sqrt((1 + k1^2)(1 + k2^2)); for SISO loops
b(P, K) = inf_w |1 - P K| / sqrt((1 + |P|^2)(1 + |K|^2)) (positive feedback).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from aero_rt.controllers.checks import (
    NU_GAP_OMEGA,
    chordal_distance,
    is_stable,
    nu_gap,
    stability_margin,
    winding_condition,
)
from aero_rt.controllers.design import design
from aero_rt.controllers.lsdp import lsdp
from aero_rt.controllers.statespace import StateSpace, negative, tf_to_ss, zoh
from hypothesis import given, settings
from hypothesis import strategies as st

from aero_rt.model.config import load_config


def tf(num: list[float], den: list[float]) -> StateSpace:
    return tf_to_ss(num, den)


def test_nu_gap_of_a_plant_with_itself_is_zero() -> None:
    g = tf([2.0, 1.0], [1.0, 3.0, 0.0])
    assert nu_gap(g, g) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("a", [0.1, 0.5, 2.0])
def test_integrator_against_a_lag_by_hand(a: float) -> None:
    d = nu_gap(tf([1.0], [1.0, 0.0]), tf([1.0], [1.0, a]))
    assert d == pytest.approx(a / math.sqrt(1 + a * a), rel=1e-6)


@pytest.mark.parametrize(("k1", "k2"), [(1.0, 2.0), (-1.0, 3.0), (0.5, 0.5)])
def test_static_gains_by_hand(k1: float, k2: float) -> None:
    g1 = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[k1]])
    g2 = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[k2]])
    expected = abs(k1 - k2) / math.sqrt((1 + k1 * k1) * (1 + k2 * k2))
    assert nu_gap(g1, g2) == pytest.approx(expected, abs=1e-12)


def test_winding_condition_stable_versus_unstable() -> None:
    # small gains: a stable and an unstable plant are as far apart as can be
    assert not winding_condition(tf([0.1], [1.0, 1.0]), tf([0.1], [1.0, -1.0]))
    assert nu_gap(tf([0.1], [1.0, 1.0]), tf([0.1], [1.0, -1.0])) == 1.0
    # large gains: they are close (det(1 + g2~ g1) has n2 = 1 zero in the RHP, at s = 9)
    g1, g2 = tf([10.0], [1.0, 1.0]), tf([10.0], [1.0, -1.0])
    assert winding_condition(g1, g2)
    w = np.logspace(-4, 4, 20001)
    h1, h2 = 10 / (1j * w + 1), 10 / (1j * w - 1)
    by_hand = np.max(np.abs(h1 - h2) / np.sqrt((1 + np.abs(h1) ** 2) * (1 + np.abs(h2) ** 2)))
    assert nu_gap(g1, g2) == pytest.approx(by_hand, rel=1e-4)


@st.composite
def _pair(draw: st.DrawFn) -> tuple[StateSpace, StateSpace]:
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 4))
    A = rng.normal(size=(n, n))
    B, C = rng.normal(size=(n, 1)), rng.normal(size=(1, n))
    size = draw(st.sampled_from([0.01, 0.05, 0.2]))
    g1 = StateSpace(A, B, C, [[0.0]])
    g2 = StateSpace(A + size * rng.normal(size=(n, n)), B * (1 + size * rng.normal()), C,
                    [[0.0]])
    return g1, g2


@settings(max_examples=30, deadline=None)
@given(_pair())
def test_nu_gap_is_symmetric(pair: tuple[StateSpace, StateSpace]) -> None:
    g1, g2 = pair
    assert nu_gap(g1, g2) == pytest.approx(nu_gap(g2, g1), abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(_pair())
def test_inside_the_nu_gap_ball_means_stabilised(pair: tuple[StateSpace, StateSpace]) -> None:
    """Vinnicombe's theorem: delta_nu(G1, G2) < b(G1, K) => K stabilises G2."""
    g1, g2 = pair
    try:
        K = negative(lsdp(g1, 1.05).controller)  # error form
    except ValueError:
        return
    b = stability_margin(g1, K)
    assert b > 0
    if nu_gap(g1, g2) < b:
        assert is_stable(g2, K)


def test_margin_matches_siso_formula() -> None:
    G = tf([1.0], [1.0, 2.0, -1.0])  # unstable
    res = lsdp(G, 1.2)
    K = res.controller  # positive feedback
    b = stability_margin(G, negative(K))
    assert b == pytest.approx(1 / res.gamma_achieved, rel=1e-9)
    w = np.logspace(-4, 4, 40001)
    P, Kw = G.freqresp(w)[:, 0, 0], K.freqresp(w)[:, 0, 0]
    by_formula = np.min(np.abs(1 - P * Kw) / np.sqrt((1 + np.abs(P) ** 2) * (1 + np.abs(Kw) ** 2)))
    assert b == pytest.approx(by_formula, rel=1e-4)


def test_margin_of_a_destabilising_controller_is_zero() -> None:
    G = tf([1.0], [1.0, -1.0])
    K = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[-5.0]])  # u = -5 e
    assert not is_stable(G, K)
    assert stability_margin(G, K) == 0.0


def test_sampled_loop_stability_depends_on_the_period() -> None:
    # a proportional loop on 1/(s (s + 1)): stable in continuous time, unstable when sampled
    # too slowly (ZOH plant, gain 20 at T = 0.5 s)
    G = tf([1.0], [1.0, 1.0, 0.0])
    K = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[20.0]])
    assert is_stable(G, K)
    Kd = StateSpace(K.A, K.B, K.C, K.D, dt=0.5)
    assert not is_stable(zoh(G, 0.5), Kd)
    Kd_fast = StateSpace(K.A, K.B, K.C, K.D, dt=0.01)
    assert is_stable(zoh(G, 0.01), Kd_fast)


def test_chordal_distance_mimo_reduces_to_siso() -> None:
    rng = np.random.default_rng(0)
    g1 = rng.normal(size=(5, 1, 1)) + 1j * rng.normal(size=(5, 1, 1))
    g2 = rng.normal(size=(5, 1, 1)) + 1j * rng.normal(size=(5, 1, 1))
    siso = np.abs(g1 - g2) / np.sqrt((1 + np.abs(g1) ** 2) * (1 + np.abs(g2) ** 2))
    assert np.allclose(chordal_distance(g1, g2), siso[:, 0, 0])


def test_paper_bank_report() -> None:
    c = design(load_config()).checks
    assert c.stable == (True, True)
    (r,) = c.neighbours
    # the paper's two points are far apart: outside both nu-gap balls (reported, warned)
    assert r.nu_gap > max(r.margin_i, r.margin_j)
    assert len(c.warnings) == 2 and all("not covered" in w for w in c.warnings)
    assert all("cross-stability holds" in w for w in c.warnings)
    d = c.nu_gap_dict()[0]
    assert d["points"] == [0, 1] and d["covered"] == [False, False]
    assert NU_GAP_OMEGA[0] == 1e-4 and NU_GAP_OMEGA[-1] == 1e4


def test_sharp_peak_between_grid_points_is_found() -> None:
    # a resonance of damping 1e-4 placed half-way between two grid frequencies, against 0:
    # kappa = |g| / sqrt(1 + |g|^2), largest at the resonance peak |g| = 1/(2 z sqrt(1 - z^2))
    z, wr = 1e-4, 10**0.005
    g = tf([wr * wr], [1.0, 2 * z * wr, wr * wr])
    zero = StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[0.0]])
    m = 1 / (2 * z * math.sqrt(1 - z * z))
    by_hand = m / math.sqrt(1 + m * m)
    on_grid = float(np.max(chordal_distance(g.freqresp(NU_GAP_OMEGA), zero.freqresp(NU_GAP_OMEGA))))
    assert on_grid < by_hand - 1e-4  # the grid alone misses it
    assert nu_gap(g, zero) == pytest.approx(by_hand, abs=1e-7)
