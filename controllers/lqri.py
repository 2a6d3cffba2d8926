"""The LQR-I baseline: discrete LQR with integral action on the paper's linear model.

The paper's ref. [17] flies LQR / LQR-I on the same helicopter; this is the baseline a
reviewer asks for. At every equilibrium point (the same points as the DNRC, scheduled the
same way on ``I_s``) the linear model of eq. (22), ``x = (theta, psi, theta', psi')``
deviations, is augmented with the integrals of the tracking errors ``z' = r - y``, held by
a zero-order hold at the period, and the discrete LQR gain ``K = [K_x K_z]`` minimises
``sum x_a' Q x_a + u' R u`` (``Q = diag([design.lqri] q)``, ``R = diag(r)``; scipy's
``solve_discrete_are``). The run-time controller is

* the rates from a first-order filter of the measured angles, ``y'_hat = a (y - x_f)``
  with ``x_f' = a (y - x_f)`` (``a`` = ``rate_filter_rad_s``), exact at the period;
* the integrators ``z+ = z + T e``;
* ``u = -K_x [-e; y'_hat] - K_z z`` on top of the feedforward ``u_eq`` of the bank
  (``[bank] u_eq``: at the reference or the measured pitch, the gravity feedforward of eq.
  19).

Conditioning: inactive, the integrators absorb the difference between the applied and the
commanded voltage (bumpless tracking), ``L = [0; (-K_z)^-1]``; ``A - L C`` then has the
filter poles and zeros at the integrators: stable. Active, the anti-windup is conditional
integration: the integral of each axis holds while its motor is saturated.

Defaults: ``q = (3e4, 3e4, 1, 1, 9e3, 3e3)``, ``r = (1, 1)``, ``a = 50 rad/s``, tuned on
the nominal scenario (``aero-rt report`` with this bank); the DNRC is the paper's design,
untuned.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg as sla

from controllers.baseline import BaselinePoint, bank_points
from controllers.errors import DesignError
from controllers.statespace import StateSpace

__all__ = ["KIND", "design_point", "design_points"]

KIND = "lqri"


def design_point(theta_eq: float, params: Any, cfg: Any) -> BaselinePoint:
    """The LQR-I controller at one equilibrium pitch (rad), eq. (19) and (22)."""
    from aero_rt.model.plant import linearize

    lq = cfg.design.lqri
    T = cfg.design.period_s
    m = linearize(theta_eq, params)
    n, p = m.A.shape[0], m.B.shape[1]
    q = m.C.shape[0]
    if len(lq.q) != n + q or len(lq.r) != p:
        raise DesignError(
            f"config keys 'design.lqri.q' and 'design.lqri.r': expected {n + q} state "
            f"weights (theta, psi, theta', psi', int e_theta, int e_psi) and {p} input "
            f"weights, got {len(lq.q)} and {len(lq.r)}")
    Aa = np.block([[m.A, np.zeros((n, q))], [-m.C, np.zeros((q, q))]])
    Ba = np.vstack([m.B, np.zeros((q, p))])
    E = sla.expm(np.block([[Aa, Ba], [np.zeros((p, n + q + p))]]) * T)
    Ad, Bd = E[:n + q, :n + q], E[:n + q, n + q:]
    Q, R = np.diag(lq.q), np.diag(lq.r)
    try:
        P = sla.solve_discrete_are(Ad, Bd, Q, R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise DesignError(f"design (lqri): no LQR solution at theta_eq = "
                          f"{math.degrees(theta_eq):.4g} deg ({exc}); expected positive "
                          f"[design.lqri] q and r") from None
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    Kx, Kz = K[:, :n], K[:, n:]
    a = lq.rate_filter_rad_s
    phi = math.exp(-a * T)
    eye = np.eye(q)
    zero = np.zeros((q, q))
    # states [x_f (filtered angles); z (integrals of e)], inputs [e; y]
    A = np.block([[phi * eye, zero], [zero, eye]])
    B = np.block([[zero, (1.0 - phi) * eye], [T * eye, zero]])
    # u = Kx[:, :2] e - Kx[:, 2:] a (y - x_f) - Kz z
    C = np.hstack([a * Kx[:, 2:], -Kz])
    D = np.hstack([Kx[:, :2], -a * Kx[:, 2:]])
    L = np.vstack([np.zeros((q, p)), np.linalg.inv(-Kz)])
    gains = {"K": K.tolist(), "closed_loop_poles_abs_max": float(np.max(np.abs(
        np.linalg.eigvals(Ad - Bd @ K))))}
    return BaselinePoint(theta_eq, StateSpace(A, B, C, D, T), L, gains,
                         tuple((q + j, j) for j in range(p)), tuple((j, j) for j in range(q)))


def design_points(cfg: Any) -> list[dict[str, Any]]:
    """The bank file's points (see :mod:`controllers.baseline`)."""
    return bank_points(cfg, KIND, design_point)
