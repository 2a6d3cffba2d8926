"""Glover-McFarlane LSDP (eqs. 3-5): eps_max of Table 2, the general-D formulas against an
independent computation, the positive-feedback sign, and the refusals.

Golden values: Table 2 (eps_max = 0.4669, 0.4103); for G = 1/s, X = Z = 1 by hand, so
gamma_min = sqrt(2). The independent computation of gamma_min uses the normalized left
coprime factors and their Hankel norm (Skogestad & Postlethwaite, eq. 9.60), with the
filter Riccati equation solved from the Hamiltonian's stable invariant subspace (not
scipy's Riccati solver).
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.linalg as sla
from aero_rt.controllers.errors import DesignError, RiccatiError
from aero_rt.controllers.loopmodel import plant_system, weighting
from aero_rt.controllers.lsdp import lsdp, riccati_residual
from aero_rt.controllers.statespace import StateSpace, four_block, series, tf_to_ss
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from aero_rt.model.config import load_config
from aero_rt.model.plant import linearize

CFG = load_config()


def _shaped(theta_eq: float) -> StateSpace:
    G = plant_system(linearize(theta_eq, CFG.plant))
    Kd = weighting((CFG.design.weights.pitch, CFG.design.weights.yaw), ((0, 0), (1, 1)))
    return series(Kd, G)


@pytest.mark.parametrize(("theta_eq", "eps"), [(-1.0, 0.4669), (1.0, 0.4103)],
                         ids=["point1", "point2"])
def test_eps_max_of_table_2(theta_eq: float, eps: float) -> None:
    shaped = _shaped(theta_eq)
    assert shaped.n_states == 8  # paper-notes: G_sh has 8 states
    res = lsdp(shaped, 1.01)
    assert round(res.eps_max, 4) == eps
    assert res.gamma == pytest.approx(1.01 * res.gamma_min)


def test_integrator_by_hand() -> None:
    # G = 1/s: X = Z = 1 solve -X^2 + 1 = 0, so gamma_min = sqrt(1 + 1)
    res = lsdp(tf_to_ss([1.0], [1.0, 0.0]), 1.05)
    assert res.X[0, 0] == pytest.approx(1.0) and res.Z[0, 0] == pytest.approx(1.0)
    assert res.gamma_min == pytest.approx(math.sqrt(2.0))


def _stable_care(A: np.ndarray, G: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Stabilising X of A^T X + X A - X G X + Q = 0 from the Hamiltonian's stable subspace."""
    n = A.shape[0]
    H = np.block([[A, -G], [-Q, -A.T]])
    _, U, sdim = sla.schur(H, sort="lhp")
    assert sdim == n
    X = U[n:, :n] @ np.linalg.inv(U[:n, :n])
    return np.asarray(0.5 * (X + X.T))


def _ncf_hankel_norm_squared(sys: StateSpace) -> float:
    """||[N M]||_H^2 of the normalized left coprime factors (general D).

    eps_max^2 = 1/gamma_min^2 = 1 - ||[N M]||_H^2 (compared in this form, which stays
    well conditioned when gamma_min is large).
    """
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    p, m = D.shape
    R = np.eye(p) + D @ D.T
    S = np.eye(m) + D.T @ D
    Ar = A - B @ np.linalg.solve(S, D.T @ C)
    Z = _stable_care(Ar.T, C.T @ np.linalg.solve(R, C), B @ np.linalg.solve(S, B.T))
    H = -(B @ D.T + Z @ C.T) @ np.linalg.inv(R)
    Ri = np.linalg.inv(sla.sqrtm(R).real)
    An = A + H @ C
    Bn = np.hstack([B + H @ D, H])
    Cn = Ri @ C
    Wc = sla.solve_continuous_lyapunov(An, -Bn @ Bn.T)
    Wo = sla.solve_continuous_lyapunov(An.T, -Cn.T @ Cn)
    return float(np.max(np.linalg.eigvals(Wc @ Wo).real))


def _pbh_margin(sys: StateSpace) -> float:
    """Smallest PBH singular value over the closed right half-plane eigenvalues (relative)."""
    n = sys.n_states
    scale = max(1.0, float(np.linalg.norm(np.block([[sys.A, sys.B], [sys.C, sys.D]]), 2)))
    worst = np.inf
    for lam in np.linalg.eigvals(sys.A):
        if lam.real < 0:
            continue
        M = sys.A - lam * np.eye(n)
        worst = min(worst,
                    np.linalg.svd(np.hstack([M, sys.B]), compute_uv=False)[-1],
                    np.linalg.svd(np.vstack([M, sys.C]), compute_uv=False)[-1])
    return float(worst / scale)


@st.composite
def _plants(draw: st.DrawFn) -> StateSpace:
    n = draw(st.integers(1, 4))
    m = draw(st.integers(1, 2))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(m, n))
    D = rng.normal(size=(m, m)) * draw(st.sampled_from([0.0, 0.3, 1.0]))
    return StateSpace(A, B, C, D)


@settings(max_examples=40, deadline=None)
@given(_plants())
def test_general_d_against_coprime_factor_hankel_norm(sys: StateSpace) -> None:
    try:
        res = lsdp(sys, 1.1)
    except RiccatiError:
        # only a (nearly) unstabilisable or undetectable draw may be refused (PBH test)
        assert _pbh_margin(sys) < 1e-4
        return
    # gamma_min in the hundreds means a nearly unstabilisable draw, where any two methods
    # part in the third digit: compare on reasonably conditioned problems only
    assume(res.gamma_min < 100.0)
    assert res.eps_max**2 == pytest.approx(1.0 - _ncf_hankel_norm_squared(sys), abs=1e-9)
    assert res.gamma_min <= res.gamma_achieved * (1 + 1e-6)  # gamma_min is optimal
    assert res.gamma_achieved <= res.gamma * (1 + 1e-6)
    assert res.residual_x < 1e-8 and res.residual_z < 1e-8


def test_achieved_norm_on_a_frequency_grid() -> None:
    shaped = _shaped(1.0)
    res = lsdp(shaped, 1.01)
    w = np.logspace(-3, 4, 3000)
    grid_peak = np.linalg.svd(four_block(shaped, res.controller).freqresp(w),
                              compute_uv=False)[:, 0].max()
    assert grid_peak <= res.gamma_achieved * (1 + 1e-6)
    assert grid_peak == pytest.approx(res.gamma_achieved, rel=1e-3)
    assert res.gamma_achieved <= res.gamma


def test_controller_is_positive_feedback() -> None:
    shaped = _shaped(1.0)
    K = lsdp(shaped, 1.01).controller
    G = control.ss(shaped.A, shaped.B, shaped.C, shaped.D)
    Kc = control.ss(K.A, K.B, K.C, K.D)
    # python-control's feedback(G, K, sign=+1) is u = K y (positive feedback)
    assert np.all(control.feedback(G, Kc, sign=1).poles().real < 0)
    assert np.any(control.feedback(G, Kc, sign=-1).poles().real > 0)


def test_riccati_residual_detects_a_wrong_solution() -> None:
    A = np.array([[0.0]])
    G = np.array([[1.0]])
    Q = np.array([[1.0]])
    assert riccati_residual(A, Q, G, np.array([[1.0]])) == 0.0
    assert riccati_residual(A, Q, G, np.array([[1.1]])) > 0.05


def test_gamma_factor_one_refused() -> None:
    with pytest.raises(DesignError) as info:
        lsdp(tf_to_ss([1.0], [1.0, 0.0]), 1.0)
    assert str(info.value) == (
        "LSDP: gamma_factor = 1 leaves L = (1 - gamma^2) I + X Z singular; expected "
        "gamma_factor > 1"
    )


def test_discrete_plant_refused() -> None:
    d = StateSpace([[0.5]], [[1.0]], [[1.0]], [[0.0]], dt=0.02)
    with pytest.raises(DesignError, match="expected a continuous-time shaped plant"):
        lsdp(d)


def test_undetectable_unstable_mode_refused() -> None:
    # the mode at s = +1 is invisible at the output: no stabilising filter Riccati solution
    sys = StateSpace([[1.0, 0.0], [0.0, -1.0]], [[1.0], [1.0]], [[0.0, 1.0]], [[0.0]])
    with pytest.raises(RiccatiError, match=r"^LSDP: the filter \(Z\) Riccati"):
        lsdp(sys)
