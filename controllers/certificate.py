"""The robustness certificate of the loop that flies.

The paper's Theorems 1-2 (Glover-McFarlane, with Georgiou-Smith's gap) guarantee the
LSDP controller ``K_inf`` of a shaped plant ``G_sh = G K_d`` (eq. 7) against every plant
within its stability margin. The loop the bank flies differs from the one designed:

* the controller is the simplified ``K~_f = P (.) K_f`` (eqs. 8, 10), i.e. in shaped
  coordinates ``diag(-K_inf,jj)``, not the whole ``-K_inf`` (eq. 9);
* with ``[bank] decouple = "static"`` the static decoupler ``Dec = [[1, 0], [g, 1]]``,
  ``g = -K_yp / K_yy`` of the design plant, sits between the controller and the plant
  (``u_my += g u_mp``, :class:`controllers.bank.SwitchedBank`), so the shaped plant is
  ``G(theta) Dec K_d``;
* the controller is the one the scheduler selects at the pitch flown (eqs. 13 and 29),
  at every pitch of the scheduled range, not only at its own equilibrium.

The certificate evaluates Vinnicombe's generalised stability margin ``b(G, K)``
(*Uncertainty and Feedback*, 2001, the same quantity as ``eps`` of Theorem 1 (ii) for
the designed loop, :func:`controllers.checks.stability_margin`) on exactly that loop.
"""

from __future__ import annotations

import math

import numpy as np

from aero_rt.model.config import Config
from aero_rt.model.plant import PlantParams, linearize
from controllers.rga import pairing, rga
from controllers.statespace import StateSpace, series

__all__ = [
    "decoupler",
    "flown_shaped_plant",
    "shaping_weight",
]


def decoupler(cfg: Config) -> StateSpace:
    """The static decoupler ``Dec`` in the plant's input coordinates (``V_mp``, ``V_my``).

    ``[[1, 0], [g, 1]]`` with ``g = -K_yp / K_yy`` of the design plant ``cfg.plant`` (the
    gain :class:`controllers.bank.SwitchedBank` applies) when ``[bank] decouple =
    "static"``; the identity when it is ``"none"``.
    """
    g = -cfg.plant.Kyp / cfg.plant.Kyy if cfg.bank.decouple == "static" else 0.0
    return StateSpace(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((2, 0)),
                      np.array([[1.0, 0.0], [g, 1.0]]))


def shaping_weight(cfg: Config, pairs: tuple[tuple[int, int], ...]) -> StateSpace:
    """``K_d`` of eqs. (2), (24) from ``[design.weights]`` on the pairing ``pairs``."""
    from controllers.design import weighting

    return weighting((cfg.design.weights.pitch, cfg.design.weights.yaw), pairs)


def _default_pairs(cfg: Config) -> tuple[tuple[int, int], ...]:
    """The bank's pairing: the RGA (eq. 1-2) of the first design point of ``cfg.plant``."""
    from controllers.design import plant_system

    first = min(cfg.design.theta_eq_deg)
    return tuple(pairing(rga(plant_system(linearize(math.radians(first), cfg.plant)))))


def flown_shaped_plant(params: PlantParams, theta: float, cfg: Config,
                       pairs: tuple[tuple[int, int], ...] | None = None) -> StateSpace:
    """The shaped plant of the loop that flies: ``G(theta) Dec K_d`` (eq. 7 with the decoupler).

    Parameters
    ----------
    params : PlantParams
        The plant flown (``cfg.plant`` for the nominal certificate, a perturbed plant for
        a campaign); linearised at ``theta`` (eq. 22).
    theta : float
        Pitch, rad.
    cfg : Config
        Gives the weights ``K_d`` (``[design.weights]``) and the decoupler
        (``[bank] decouple``; its gain is ``cfg.plant``'s, as the run-time bank's).
    pairs : tuple of (input, output), optional
        The bank's pairing; default: from the RGA of ``cfg.plant`` at the first point.

    Returns
    -------
    StateSpace
        Continuous, inputs: the shaped inputs (one per output), outputs ``theta, psi``.
        Its loop with the scheduled point's ``diag(-K_inf,jj)`` (error form) is the loop
        flown; :func:`controllers.checks.stability_margin` of the two is ``b``.
    """
    from controllers.design import plant_system

    if pairs is None:
        pairs = _default_pairs(cfg)
    G = plant_system(linearize(theta, params))
    return series(shaping_weight(cfg, pairs), series(decoupler(cfg), G))

