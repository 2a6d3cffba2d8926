"""What the baseline controller kinds share: their bank points, checks and file layout.

A baseline kind (:mod:`controllers.lqri`, :mod:`controllers.pid`) designs, at every
equilibrium point of ``[design] theta_eq_deg`` (eq. 19), one discrete controller from the
same linear model as the DNRC (eq. 22), scheduled the same way on ``I_s`` (eq. 13, 29) by
the run-time bank. Its realisation takes the errors AND the measurements,
``w = [e_theta, e_psi, theta, psi]`` (``e = r - y``), so that rates and derivatives act on
the measurement (no derivative kick at a reference step), and it carries its own
conditioning gain ``L`` (the run-time bank's (*) of :mod:`controllers.bank`): the gain that
moves its integrators so that its output equals the voltage actually applied, chosen so
that ``A - L C`` is stable; it tracks the applied voltage while the controller is inactive
(bumpless transfer). The active controller's anti-windup is conditional integration: each
integrator holds while the motor it drives is saturated. (Conditioning the active
controller's integrators on the applied voltage, as the DNRC's weight factor is, makes them
absorb the whole proportional excess of a saturated step, ~100 V at a 50 deg pitch step,
and then unwind it at the integral rate: measured on the default scenario, LQR-I pitch IAE
882.8 deg s against 224.6 with no anti-windup at all.)

Bank-file point (besides ``theta_eq``, ``theta_eq_deg``, ``u_eq``, ``x_eq``)::

    "controller": {"A", "B", "C", "D"}    discrete, inputs w (4), outputs (V_mp, V_my)
    "conditioning_gain": [[...]]          n x 2
    "integrators": [[state, motor], ...]  held while that motor saturates (anti-windup)
    "filters": [[state, output], ...]     measurement filters, started at the measurement
    "gains": {...}                        the kind's design figures, for the report
    "stable", "cross_stable", "stability_margin"

This module imports numpy, scipy and :mod:`controllers.statespace` only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.errors import DesignError
from controllers.statespace import StateSpace, closed_loop_poles, zoh

__all__ = [
    "N_INPUTS",
    "BaselinePoint",
    "bank_points",
    "closed_loop_radius",
    "error_form",
]

#: the inputs of a baseline controller: errors then measurements
N_INPUTS = 4


@dataclass(frozen=True)
class BaselinePoint:
    """One equilibrium point's baseline controller (discrete, inputs ``[e; y]``)."""

    theta_eq: float
    controller: StateSpace
    conditioning_gain: np.ndarray
    gains: dict[str, Any]
    #: ``(state, motor)``: integrator states and the motor each one drives
    integrators: tuple[tuple[int, int], ...]
    #: ``(state, measurement)``: filter states that start at the measurement
    filters: tuple[tuple[int, int], ...]


def error_form(controller: StateSpace) -> StateSpace:
    """The regulator ``u = K (0 - y)`` of a ``[e; y]`` controller, in error form.

    With ``r = 0`` the error is ``e = -y``, so ``u = C x + (D_e - D_y) e`` and ``x+ = A x +
    (B_e - B_y) e``: the form :func:`controllers.checks.is_stable` takes.
    """
    B, D = controller.B, controller.D
    return StateSpace(controller.A, B[:, :2] - B[:, 2:], controller.C, D[:, :2] - D[:, 2:],
                      controller.dt)


def closed_loop_radius(model: Any, controller: StateSpace, period_s: float) -> float:
    """Largest ``|z|`` of the sampled loop: the ZOH model of eq. (22) with the controller."""
    G = zoh(StateSpace(model.A, model.B, model.C, model.D), period_s)
    poles = closed_loop_poles(G, error_form(controller), negative_feedback=True)
    return float(np.max(np.abs(poles)))


def bank_points(cfg: Any, kind: str,
                design_point: Callable[[float, Any, Any], BaselinePoint],
                ) -> list[dict[str, Any]]:
    """The bank file's points of a baseline kind, checked (stability, cross-stability).

    ``design_point(theta_eq, params, cfg)`` designs one point. Every controller is checked
    as the sampled loop with its own point's linear model (ZOH at the period) and with
    every other point's; a controller that does not stabilise its own point is refused.
    """
    from aero_rt.model.plant import linearize

    T = cfg.design.period_s
    thetas = sorted(math.radians(t) for t in cfg.design.theta_eq_deg)
    models = [linearize(th, cfg.plant) for th in thetas]
    designed = [design_point(th, cfg.plant, cfg) for th in thetas]
    out = []
    for i, (th, model, pt) in enumerate(zip(thetas, models, designed, strict=True)):
        radius = [closed_loop_radius(m, pt.controller, T) for m in models]
        if not radius[i] < 1.0:
            raise DesignError(
                f"design ({kind}): the controller at theta_eq = {math.degrees(th):.4g} deg does "
                f"not stabilise its own linear model (closed-loop |z| max {radius[i]:.4f}); "
                f"expected a stabilising [design.{kind}] tuning"
            )
        out.append({
            "theta_eq": th,
            "theta_eq_deg": math.degrees(th),
            "u_eq": model.u_eq.tolist(),
            "x_eq": model.x_eq.tolist(),
            "controller": pt.controller.to_dict(),
            "conditioning_gain": np.asarray(pt.conditioning_gain).tolist(),
            "integrators": [list(qj) for qj in pt.integrators],
            "filters": [list(qj) for qj in pt.filters],
            "gains": pt.gains,
            "stable": True,
            "cross_stable": [bool(r < 1.0) for r in radius],
            "closed_loop_radius": radius,
        })
    return out
