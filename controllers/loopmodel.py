"""The loop's pieces as state-space systems, shared by design, certificate, baselines and the
bank file's checks: the plant ``G_eq`` (eq. 12, 22) and the model the bank's feedback sees
with its feedforward and static decoupler, the decentralised weight ``K_d`` (eq. 2, 24), and
a ``[e; y]`` controller in error form.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla
from aero_rt.controllers.rga import selection_matrix
from aero_rt.controllers.statespace import StateSpace, tf_to_ss

from aero_rt.model.config import WeightSpec
from aero_rt.model.plant import LinearModel, PlantParams, equilibrium, linearize

__all__ = ["decoupler_matrix", "error_form", "flown_model", "plant_system", "weighting"]


def plant_system(model: LinearModel) -> StateSpace:
    """The linear model ``G_eq`` of eq. (12) as a :class:`StateSpace` (deviation variables)."""
    return StateSpace(model.A, model.B, model.C, model.D)


def weighting(weights: tuple[WeightSpec, ...], pairs: tuple[tuple[int, int], ...]) -> StateSpace:
    """Decentralised weight ``K_d`` of eqs. (2), (24): ``K_d[k, j] = W_j`` on the pairing.

    ``weights[j]`` is the weight of output ``j``'s loop; ``K_d`` maps the shaped plant's
    inputs (one per output) to the physical inputs, so ``G_sh = G K_d`` is ``p x p``.
    """
    n = len(weights)
    parts = [tf_to_ss(w.num, w.den) for w in weights]
    A = sla.block_diag(*[s.A for s in parts])
    B = sla.block_diag(*[s.B for s in parts])
    C = sla.block_diag(*[s.C for s in parts])
    D = sla.block_diag(*[s.D for s in parts])
    Pi = selection_matrix(list(pairs), n)  # [input][output]
    return StateSpace(A, B, Pi @ C, Pi @ D)


def decoupler_matrix(design_plant: PlantParams, decouple: str) -> np.ndarray:
    """The static decoupler ``Dec`` in the plant's input coordinates (``V_mp``, ``V_my``).

    ``[[1, 0], [g, 1]]`` with ``g = -K_yp / K_yy`` of the design plant (the gain
    :class:`aero_rt.controllers.bank.SwitchedBank` applies) for ``decouple = "static"``; the
    identity for ``"none"``.
    """
    g = -design_plant.Kyp / design_plant.Kyy if decouple == "static" else 0.0
    return np.array([[1.0, 0.0], [g, 1.0]])


def flown_model(theta: float, params: PlantParams, design_plant: PlantParams, u_eq: str,
                decouple: str) -> StateSpace:
    """The linear model (eq. 22) at pitch ``theta`` as the bank's feedback sees it.

    The run-time bank applies ``v = u_ff + Dec u`` (``u`` the controller's deviation volts,
    :func:`decoupler_matrix` of the design plant), so the input matrix is ``B Dec``; with
    the feedforward at the measured pitch (``u_eq = "measured"``: ``u_ff = cos(theta)
    u_1``, ``u_1`` the design plant's equilibrium voltages of eq. 19 at 0 deg) the
    feedforward moves with the state and adds ``-sin(theta) B u_1`` to ``A``'s pitch
    column. With ``design`` or ``reference`` it is a signal, and ``A`` is eq. (22)'s.
    ``params`` is the plant flown, ``design_plant`` the bank's (``config.plant``).
    """
    m = linearize(theta, params)
    A = np.array(m.A, dtype=float)
    if u_eq == "measured":
        _, u1 = equilibrium(0.0, design_plant)
        A[:, 0] -= math.sin(theta) * (m.B @ u1)
    return StateSpace(A, m.B @ decoupler_matrix(design_plant, decouple), m.C, m.D)


def error_form(controller: StateSpace) -> StateSpace:
    """The regulator ``u = K (0 - y)`` of a ``[e; y]`` controller, in error form.

    With ``r = 0`` the error is ``e = -y``, so ``u = C x + (D_e - D_y) e`` and ``x+ = A x +
    (B_e - B_y) e``: the form :func:`aero_rt.controllers.checks.is_stable` takes.
    """
    B, D = controller.B, controller.D
    return StateSpace(controller.A, B[:, :2] - B[:, 2:], controller.C, D[:, :2] - D[:, 2:],
                      controller.dt)
