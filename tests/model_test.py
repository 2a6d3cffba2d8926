"""The AERO model: equilibria (eq. 19), Jacobian (eq. 22) and Table 2.

Golden values: Table 2 and eq. (21) of the paper, as read in paper-notes (theta_eq = -1
and +1 rad; the -2.06 numerator of G11 at point 1 is a typo for 2.361); the +-60 deg
voltages are the same formula evaluated by hand (paper-notes).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aero_rt.model.plant import (
    PITCH_RANGE_RAD,
    ModelError,
    PlantParams,
    derivatives,
    derivatives_fn,
    dynamics,
    equilibrium,
    jacobian,
    linearize,
    rk4_fn,
    rk4_kernel,
    rk4_steps,
)

P = PlantParams()


def _sig(x: float, digits: int) -> float:
    """Round to ``digits`` significant digits (how the paper prints its numbers)."""
    return float(f"{x:.{digits}g}")


@pytest.mark.parametrize("theta_eq", [-1.0, 1.0])
def test_equilibrium_voltages_match_eq_21(theta_eq: float) -> None:
    _, u = equilibrium(theta_eq, P)
    assert round(u[0], 4) == 6.7726  # eq. (21), Table 2
    assert round(u[1], 2) == -2.06


def test_sixty_degrees_gives_other_voltages_erratum() -> None:
    # the text's +-60 deg would give these (paper-notes): so Table 2 is at +-1 rad
    _, u = equilibrium(math.radians(60.0), P)
    assert round(u[0], 4) == 6.2674
    assert round(u[1], 4) == -1.9063


@settings(max_examples=60, deadline=None)
@given(st.floats(-PITCH_RANGE_RAD, PITCH_RANGE_RAD))
def test_equilibrium_is_a_rest_point(theta_eq: float) -> None:
    x, u = equilibrium(theta_eq, P)
    f = dynamics(x, u, P)
    assert np.allclose(f, 0.0, atol=1e-12)


@pytest.mark.parametrize("theta_deg", [-60.001, 61.0, 90.0, float("nan")])
def test_equilibrium_out_of_range_refused(theta_deg: float) -> None:
    with pytest.raises(ModelError, match=r"outside the pitch range \[-60, 60\] deg of eq. \(20\)"):
        equilibrium(math.radians(theta_deg), P)


def _fd_jacobian(x: np.ndarray, u: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central finite differences of the dynamics (an independent computation)."""
    A = np.zeros((4, 4))
    B = np.zeros((4, 2))
    for i in range(4):
        dx = np.zeros(4)
        dx[i] = h
        A[:, i] = (dynamics(x + dx, u, P) - dynamics(x - dx, u, P)) / (2 * h)
    for i in range(2):
        du = np.zeros(2)
        du[i] = h
        B[:, i] = (dynamics(x, u + du, P) - dynamics(x, u - du, P)) / (2 * h)
    return A, B


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-1.2, 1.2), st.floats(-10.0, 10.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0),
    st.floats(-24.0, 24.0), st.floats(-24.0, 24.0),
)
def test_jacobian_matches_finite_differences_anywhere(
    th: float, psi: float, thd: float, psd: float, vp: float, vy: float
) -> None:
    x = np.array([th, psi, thd, psd])
    u = np.array([vp, vy])
    A, B = jacobian(x, u, P)
    A_fd, B_fd = _fd_jacobian(x, u)
    assert np.allclose(A, A_fd, rtol=1e-6, atol=1e-6)
    assert np.allclose(B, B_fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("theta_deg", np.linspace(-60.0, 60.0, 13))
def test_jacobian_at_equilibria_is_eq_22(theta_deg: float) -> None:
    th = math.radians(theta_deg)
    lm = linearize(th, P)
    Jpt = P.Jp + P.m * P.l**2
    Jyt = P.Jy + P.m * P.l**2 * math.cos(th) ** 2
    # eq. (22) with the gravity sign of paper-notes; the A[3,0] term vanishes at rest
    A22 = np.array([
        [0, 0, 1, 0],
        [0, 0, 0, 1],
        [P.m * P.g * P.l * math.sin(th) / Jpt, 0, -P.Bp / Jpt, 0],
        [0, 0, 0, -P.By / Jyt],
    ])
    B22 = np.array([[0, 0], [0, 0], [P.Kpp / Jpt, P.Kpy / Jpt], [P.Kyp / Jyt, P.Kyy / Jyt]])
    assert np.allclose(lm.A, A22, atol=1e-12)
    assert np.allclose(lm.B, B22, atol=1e-12)
    assert np.allclose(lm.C, np.hstack([np.eye(2), np.zeros((2, 2))]))
    assert np.allclose(lm.D, 0.0)


def _table2(theta_eq: float) -> dict[str, float]:
    """The transfer-function coefficients of G(s) at theta_eq, from the state space.

    Each row of G shares one denominator: pitch s^2 - A22 s - A20, yaw s^2 - A33 s.
    """
    lm = linearize(theta_eq, P)
    A, B = lm.A, lm.B
    return {
        "g11": B[2, 0], "g12": B[2, 1], "g21": B[3, 0], "g22": B[3, 1],
        "pitch_s": -A[2, 2], "pitch_0": -A[2, 0], "yaw_s": -A[3, 3],
    }


@pytest.mark.parametrize(
    ("theta_eq", "pitch_0"), [(-1.0, 24.65), (1.0, -24.65)], ids=["point1", "point2"]
)
def test_table2_coefficients(theta_eq: float, pitch_0: float) -> None:
    c = _table2(theta_eq)
    # Table 2: G11 = 2.361/(s^2 + 9.26 s +- 24.65), G12 = 0.07871/(same),
    #          G21 = 0.3828/(s^2 + 5.558 s), G22 = 1.259/(s^2 + 5.558 s)
    assert _sig(c["g11"], 4) == 2.361  # also at point 1 (Table 2's -2.06 there is a typo)
    assert _sig(c["g12"], 4) == 0.07871
    assert _sig(c["g21"], 4) == 0.3828
    assert _sig(c["g22"], 4) == 1.259
    assert _sig(c["pitch_s"], 3) == 9.26
    assert _sig(c["pitch_0"], 4) == pitch_0
    assert _sig(c["yaw_s"], 4) == 5.558


def test_point1_stable_point2_unstable_in_pitch() -> None:
    p1 = np.linalg.eigvals(linearize(-1.0, P).A)
    p2 = np.linalg.eigvals(linearize(1.0, P).A)
    assert np.sum(p1.real > 1e-9) == 0
    unstable = p2[p2.real > 1e-9]
    # the positive root of Table 2's s^2 + 9.26 s - 24.65 (about +2.16 rad/s)
    table2_root = max(np.roots([1.0, 9.26, -24.65]).real)
    assert unstable.size == 1 and unstable[0].real == pytest.approx(table2_root, rel=1e-3)
    # the yaw integrator at every point
    assert np.sum(np.abs(p1) < 1e-12) == 1 and np.sum(np.abs(p2) < 1e-12) == 1


def test_scalar_fast_path_matches_array_dynamics() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = rng.uniform(-1, 1, 4)
        u = rng.uniform(-24, 24, 2)
        tau = rng.uniform(-0.1, 0.1, 2)
        thdd, psdd = derivatives(x[0], x[2], x[3], u[0], u[1], P, tau[0], tau[1])
        assert np.allclose(dynamics(x, u, P, tau)[2:], [thdd, psdd], rtol=0, atol=1e-14)


def test_gravity_pulls_nose_down() -> None:
    # sign check of paper-notes: with no input the level helicopter falls (theta_ddot < 0)
    thdd, _ = derivatives(0.0, 0.0, 0.0, 0.0, 0.0, P)
    assert thdd == pytest.approx(-P.m * P.g * P.l / P.pitch_inertia)


def test_scaled_params_and_unknown_name() -> None:
    assert P.scaled(m=1.1).m == pytest.approx(1.3872 * 1.1)
    with pytest.raises(ModelError, match="unknown plant parameter"):
        P.scaled(mass=2.0)


def _rk4_reference(p: PlantParams, x: list[float], n: int, h: float, c: tuple[float, float],
                   v: tuple[float, float], a: tuple[float, float], tau: tuple[float, float],
                   lim: float, rest: float) -> tuple[float, ...]:
    """Textbook RK4 over :func:`derivatives_fn` with the lag's exact voltages and the stops."""
    f = derivatives_fn(p)
    th, psi, thd, psd = x
    (cp, cy), (vp, vy), (a_half, a_full) = c, v, a
    hh, h6 = 0.5 * h, h / 6.0
    for _ in range(n):
        vm = (cp + (vp - cp) * a_half, cy + (vy - cy) * a_half)
        v1 = (cp + (vp - cp) * a_full, cy + (vy - cy) * a_full)
        k1 = f(th, thd, psd, vp, vy, *tau)
        k2 = f(th + hh * thd, thd + hh * k1[0], psd + hh * k1[1], *vm, *tau)
        k3 = f(th + hh * (thd + hh * k1[0]), thd + hh * k2[0], psd + hh * k2[1], *vm, *tau)
        k4 = f(th + h * (thd + hh * k2[0]), thd + h * k3[0], psd + h * k3[1], *v1, *tau)
        rates = [thd, thd + hh * k1[0], thd + hh * k2[0], thd + h * k3[0]]
        yaw_rates = [psd, psd + hh * k1[1], psd + hh * k2[1], psd + h * k3[1]]
        th += h6 * (rates[0] + 2.0 * (rates[1] + rates[2]) + rates[3])
        psi += h6 * (yaw_rates[0] + 2.0 * (yaw_rates[1] + yaw_rates[2]) + yaw_rates[3])
        thd += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        psd += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        vp, vy = v1
        if abs(th) > lim:
            th = math.copysign(lim, th)
            if thd * th > 0.0:
                thd = -rest * thd
    return th, psi, thd, psd, vp, vy


@pytest.mark.parametrize("kernel", ["python", "compiled"])
@pytest.mark.parametrize("lag", [False, True])
def test_fused_rk4_is_rk4_over_eq14_bit_for_bit(lag: bool, kernel: str) -> None:
    """:func:`rk4_fn` inlines eq. (14) in its stages: the same floats as RK4 over
    :func:`derivatives_fn`, with and without the motor lag, torques and an end stop; the
    Python kernel and numba's compilation of it alike."""
    if kernel == "compiled":
        pytest.importorskip("numba")
    p = P.scaled(m=1.1, By=0.9)
    integrate = rk4_fn(p, kernel)
    assert rk4_kernel(kernel)[1] == kernel
    rng = np.random.default_rng(7)
    for _ in range(200):
        x = [float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-5, 5)),
             float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3))]
        c = (float(rng.uniform(-24, 24)), float(rng.uniform(-24, 24)))
        v = (float(rng.uniform(-24, 24)), float(rng.uniform(-24, 24))) if lag else c
        a_half = math.exp(-0.0025 / 0.05) if lag else 0.0
        a = (a_half, a_half * a_half)
        tau = (float(rng.uniform(-3, 3)), float(rng.uniform(-1, 1)))
        got = integrate(*x, 4, 0.005, *c, *v, *a, *tau, 1.0, 0.3)
        assert got == _rk4_reference(p, x, 4, 0.005, c, v, a, tau, 1.0, 0.3)


def test_rk4_kernel_choice_is_checked_in_one_line() -> None:
    with pytest.raises(ModelError, match=r"RK4 kernel 'numba': expected one of auto, python, "
                                         r"compiled"):
        rk4_kernel("numba")
    assert rk4_kernel("python") == (rk4_steps, "python")


def test_compiled_kernel_without_numba_is_refused_in_one_line(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Where numba is missing, ``auto`` falls back to Python and ``compiled`` says why."""
    import aero_rt.model.plant as plant

    monkeypatch.setattr(plant, "_COMPILED", [(None, "numba is not installed")])
    assert rk4_kernel("auto") == (rk4_steps, "python")
    with pytest.raises(ModelError, match=r"^RK4 kernel 'compiled': numba is not installed; "
                                         r"expected numba installed"):
        rk4_kernel("compiled")
