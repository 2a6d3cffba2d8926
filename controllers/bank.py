"""The run-time switched controller bank: ``u = u_eq(I_s) + K~_f(I_s) (r - y)``.

This is the on-line half of the paper's global controller ``K_global`` (eq. 13, 29): the
``L`` discrete local controllers of a bank file (written by ``aero-rt design``), the
selection of the active one by pitch (:mod:`aero_rt.controllers.scheduling`), and the three things
the paper leaves open: bumpless transfer, anti-windup and chatter (hysteresis and dwell).

Controllers
    Every controller is a discrete state-space realisation in negative-feedback error form,
    ``x+ = A x + B e``, ``u = C x + D e``, ``e = r - y`` (deviation volts, eq. 8-10 for the
    simplified ``K~_f = P (.) K_f``, eq. 9 for the full ``K_f``). The applied voltage is
    ``u_eq(I_s) + u`` saturated to ``+-voltage_limit``.

Conditioning on the applied voltage (bumpless transfer and anti-windup)
    Each controller ``i`` is run as an observer of the voltage actually applied, ``v``::

        x_i+ = A_i x_i + B_i e + L_i (v - u_eq_i - (C_i x_i + D_i e))          (*)

    The correction is the output mismatch of controller ``i``: the voltage it would have
    produced against the one the motors received. It is applied to

    * the inactive controllers when bumpless transfer is on: every controller keeps a state
      that reproduces the applied voltage, so when ``I_s`` changes the new controller's
      output already continues the old one's (tracking, as in Hanus conditioning and the
      observer form of Astrom and Rundqwist);
    * the active controller when anti-windup is on: the mismatch is then exactly the
      saturation excess, so the integrators stop integrating what the motors cannot do.

    Unsaturated, the active controller's mismatch is zero and (*) is the plain controller:
    conditioning never changes the linear design. ``L_i`` is the steady-state Kalman
    (predictor) gain of the pair ``(A_i, C_i)`` (:func:`tracking_gain`), with the output
    weight set per role:

    * anti-windup (active controller) in volts, ``R = 0.01 I``: the mismatch is the
      saturation excess, a quantity in volts against the motors' limit;
    * bumpless (inactive controllers) in error units, ``R = 0.01 diag(D_i D_i')`` rad^2:
      the mismatch is the difference between two controllers, and weighing ``D_j d`` volts
      as an error ``d`` makes the tracking equally fast on the pitch elements (``D`` about
      200-245 V/rad) and the yaw ones (about 17 V/rad), and independent of each
      controller's gain. Weighted in volts, the inactive pitch elements are conditioned
      about 150 times harder, in error terms, than the yaw ones (``(D_pitch /
      D_yaw)^2``), and the pitch tracks worse after each switch (default pitch IAE on
      the paper profile 214.8 deg s in volts, 177.0 in error units; docs/bank.md).

    Either way ``A_i - L_i C_i`` is stable: the integrators of the weights (one pole at
    ``z = 1`` per channel) and the Tustin images of the fast poles (near ``z = 0`` and on
    the negative real axis) are all observed through the output. This is why
    conditioning fits these 9-10 state controllers with integrators, where the textbook
    alternatives do not: Hanus' self-conditioned
    form runs on the controller's zeros, ``A - B D^-1 C``, and ``K_f`` is
    strictly proper in continuous time, so Tustin puts its zeros at infinity on the unit
    circle (``z = -1``; for the paper's bank the largest ``|z|`` of ``A - B D^-1 C`` is
    1.0000): a conditioned inactive controller would never converge. Resetting or holding
    the inactive states throws away the integrator that carries the equilibrium offset.

    On the tick of a switch, :func:`bumpless_transfer` removes the residual mismatch: the
    new controller's state is moved, by the smallest change, to the state whose output
    equals the voltage the old controller commands at that tick, so the voltage is
    continuous through the switch.

One matrix product per tick
    Expanding (*), ``x_i+ = (A_i - f_i L_i C_i) x_i + (B_i - f_i L_i D_i) e + f_i L_i (v -
    u_eq_i)`` with ``f_i`` = 1 where conditioning applies. All ``L`` controllers are
    stacked into one matrix per possible active controller (built once, swapped in O(1)
    at a switch) that maps ``[x; C x; e; v; 1]`` to ``[x+; C x+]``: the next states and
    the state part of the next outputs, so the next tick needs only ``D e`` on top. A tick
    is a few scalar operations, the saturation and one ``np.dot(M, v, out=...)`` on
    preallocated ping-pong buffers; no array is created on a tick without a switch.

Feedforward and decoupler
    The applied voltage is ``u_ff + Dec u`` before saturation: ``u_ff`` the feedforward of
    eq. (19) (:meth:`SwitchedBank.feedforward`) and ``Dec`` the optional static
    pitch-to-yaw decoupler. A DNRC bank flies ``[bank] u_eq`` and ``decouple``; a baseline
    bank (``lqri``, ``pid``) flies the bank file's own ``feedforward`` record, the one its
    controllers were designed for (:mod:`aero_rt.controllers.baseline`), whatever ``[bank]`` says.

Reference prefilter
    A DNRC bank may carry a first-order lag per axis on the reference (``prefilter_s``,
    ``[design] prefilter_pitch_s`` and ``prefilter_yaw_s``): the bank then follows ``r_f``
    instead of ``r``, in the error and in the feedforward, a two-degree-of-freedom
    controller whose feedback loop (the design, its certificate) is unchanged. It starts
    at the reference of :meth:`SwitchedBank.reset`.

Faults
    :meth:`SwitchedBank.step` never raises. A non-finite measurement or reference returns
    0 V and sets :data:`FAULT_MEASUREMENT` for that tick (the states are not advanced); a
    state that is not finite or exceeds the blow-up bound returns 0 V and sets
    :data:`FAULT_STATE`, which stays set until :meth:`SwitchedBank.reset`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg
from aero_rt.controllers.errors import BankFileError
from aero_rt.controllers.scheduling import Scheduler

from aero_rt.model.config import DECOUPLERS, FEEDFORWARD_MODES
from aero_rt.model.plant import PlantParams, equilibrium

if TYPE_CHECKING:
    from aero_rt.model.config import BankConfig

__all__ = [
    "FAULT_MEASUREMENT",
    "FAULT_STATE",
    "STATE_LIMIT_V",
    "TRANSFER_HORIZON_TICKS",
    "Realisation",
    "SwitchedBank",
    "assemble_blocks",
    "baseline_feedforward",
    "bumpless_transfer",
    "conditioned_update",
    "prefilter_gains",
    "tracking_gain",
    "transfer_maps",
    "weight_factored",
]

#: Fault bit: the measurement (or reference) was NaN or infinite on this tick.
FAULT_MEASUREMENT = 1
#: Fault bit: a controller state is not finite or blew up; latched until ``reset()``.
FAULT_STATE = 2
#: Blow-up bound: a controller whose state part of the output exceeds this many volts has
#: diverged (the motors saturate at 24 V; windup without anti-windup stays far below this).
STATE_LIMIT_V = 1.0e6

#: Slots of the fused vector after ``[x; C x]``: ``e`` (2), ``y`` (2), ``v_dev`` (2), 1
N_SLOTS = 7

#: Ticks over which :func:`bumpless_transfer` matches the outgoing voltages at a switch
#: (measured on the paper profile: 1 tick leaves a 29.7 V step on the tick after the
#: switch, 2 ticks 13.3 V for +3.3 deg s of pitch IAE, 5 ticks +41.6 deg s; docs/bank.md)
TRANSFER_HORIZON_TICKS = 2

#: Tracking-gain weights of :func:`tracking_gain`: state noise per unit, and output
#: noise in volts^2 (the anti-windup gain of the active controller).
_TRACK_Q = 1.0
_TRACK_R = 1.0e-2
#: Output weight in error units, rad^2, of the bumpless gain of the inactive controllers
#: (``tracking_gain(..., r=_TRACK_R_ERROR, error_units=True)``).
_TRACK_R_ERROR = 1.0e-2


@dataclass(frozen=True)
class Realisation:
    """A discrete controller ``x+ = A x + B e``, ``u = C x + D e`` (error form).

    Parameters
    ----------
    A, B, C, D : numpy.ndarray
        ``(n, n)``, ``(n, p)``, ``(m, n)``, ``(m, p)``: ``p`` errors in, ``m`` volts out.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    #: prediction maps per horizon (:meth:`predictor`, computed once each)
    _predictors: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(
        init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        A, B, C, D = (np.atleast_2d(np.asarray(M, dtype=float)) for M in
                      (self.A, self.B, self.C, self.D))
        n = A.shape[0]
        if n == 0:
            A, B, C = np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0))
        if (A.shape != (n, n) or B.shape[0] != n or C.shape[1] != n
                or D.shape != (C.shape[0], B.shape[1])):
            raise ValueError(
                f"realisation: expected A (n,n), B (n,p), C (m,n), D (m,p), got "
                f"{A.shape}, {B.shape}, {C.shape}, {D.shape}"
            )
        for name, M in zip("ABCD", (A, B, C, D), strict=True):
            if not np.all(np.isfinite(M)):
                raise ValueError(f"realisation: matrix {name} has non-finite entries")
            M.setflags(write=False)
            object.__setattr__(self, name, M)
        object.__setattr__(self, "_predictors", {})

    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return int(self.A.shape[0])

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Realisation:
        """From a bank file's ``{"A": ..., "B": ..., "C": ..., "D": ...}`` (nested lists)."""
        return cls(*(np.asarray(d[k], dtype=float) for k in "ABCD"))

    def predictor(self, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(O, G, O^+)`` of the outputs over ``horizon`` ticks with the input held.

        ``O = [C; C A; ...; C A^(H-1)]`` and ``G = [D; C B + D; ...]``, so that the outputs
        ``[u_0; ...; u_(H-1)]`` from state ``x`` under a constant input ``e`` are ``O x +
        G e``; ``O^+`` is the pseudo-inverse of ``O`` (singular values below 1e-8 of the
        largest dropped). Computed once per horizon (off the tick path).
        """
        got = self._predictors.get(horizon)
        if got is None:
            n, (m, p) = self.n_states, self.D.shape
            O = np.zeros((m * horizon, n))
            G = np.zeros((m * horizon, p))
            Ak, S = np.eye(n), np.zeros((n, p))
            for h in range(horizon):
                O[m * h:m * h + m] = self.C @ Ak
                G[m * h:m * h + m] = self.C @ S + self.D
                S = self.A @ S + self.B
                Ak = self.A @ Ak
            pinv = np.linalg.pinv(O, rcond=1e-8) if O.size else np.zeros((n, m * horizon))
            for M in (O, G, pinv):
                M.setflags(write=False)
            got = (O, G, pinv)
            self._predictors[horizon] = got
        return got

    def output(self, x: np.ndarray, e: np.ndarray) -> np.ndarray:
        """``u = C x + D e``."""
        return np.asarray(self.C @ x + self.D @ e)


def assemble_blocks(blocks: Sequence[Mapping[str, Any]], n_in: int = 2,
                    n_out: int = 2) -> Realisation:
    """One ``n_in``-volts by ``n_out``-errors realisation from SISO blocks, eq. (8)-(10).

    Parameters
    ----------
    blocks : sequence of mapping
        The bank file's ``simplified`` list: ``{"input": j, "output": k, "A", "B", "C",
        "D"}``, block ``(j, k)`` driving voltage ``j`` from the error of output ``k`` (the
        non-zero entries of ``P (.) K_f``).
    n_in, n_out : int
        Number of plant inputs (volts) and outputs (errors).

    Returns
    -------
    Realisation
        Block-diagonal ``A``; ``u_j = sum_k K_jk e_k``.
    """
    from aero_rt.controllers.statespace import StateSpace, assemble

    elements = []
    for blk in blocks:
        j, k = int(blk["input"]), int(blk["output"])
        el = StateSpace.from_dict(dict(blk))
        if not (0 <= j < n_in and 0 <= k < n_out) or el.n_inputs != 1 or el.n_outputs != 1:
            raise ValueError(
                f"simplified block ({j}, {k}): expected a SISO block with input < {n_in} "
                f"and output < {n_out}"
            )
        elements.append((j, k, el))
    K = assemble(tuple(elements), n_in, n_out)
    return Realisation(K.A, K.B, K.C, K.D)


def weight_factored(factors: Mapping[str, Any], simplified: bool = True,
                    track_inf: bool = False) -> tuple[Realisation, np.ndarray]:
    """A controller as the product of its factors, ``K = K_d (-K_inf)`` (eq. 9, 24), with
    the Hanus self-conditioning gain of its weight factor (and, with ``track_inf``, a
    tracking gain of its ``K_inf`` factor too).

    The realisation is the series connection: the ``K_inf`` part (the kept elements
    ``-K_inf,jj`` of eq. 8 when ``simplified``, the whole ``-K_inf`` otherwise) runs on the
    error and drives the weight ``K_d = (A_w, B_w, C_w, D_w)``, whose output is the
    voltage. The weight is biproper (``D_w`` invertible), so the shaped-plant input that
    would have produced the applied voltage ``v`` is ``z^r = D_w^-1 (v - C_w x_w)``, and the
    weight's state driven by ``z^r`` instead of its own ``z`` is Hanus' conditioned weight:
    ``x_w+ = A_w x_w + B_w z + B_w D_w^-1 (v - u)``. In the form (*) of the module
    docstring this is the gain ``L = [0; B_w D_w^-1]``; ``A - L C`` is then block
    triangular with the ``K_inf`` poles and the weight's zeros (``|z| <= 0.9947`` for eq.
    25 at 50 Hz): stable, so a conditioned controller converges. Unsaturated and active,
    ``v = u`` and the controller is the linear design.

    With ``track_inf`` (``[bank] conditioning = "factors"``) the ``K_inf`` factor tracks
    the realisable shaped input as well: its states are corrected by ``L_inf (z^r - z) =
    L_inf D_w^-1 (v - u)``, ``L_inf`` the observer gain of :func:`tracking_gain` on
    ``K_inf`` (error units), so ``L = [L_inf D_w^-1; B_w D_w^-1]`` and ``A - L C`` is
    block triangular with ``A_inf - L_inf C_inf`` and the weight's zeros, both stable.
    Then nothing of the controller winds up, but a saturated step loses its drive too.

    Parameters
    ----------
    factors : mapping
        A bank point's ``factors`` (``weights``, ``inf_simplified``, ``inf_full``; see
        :mod:`aero_rt.controllers.bankfile`).
    simplified : bool
        ``K~_f`` (eq. 8) or the full ``K_f``.
    track_inf : bool
        Condition the ``K_inf`` factor as well.

    Returns
    -------
    realisation : Realisation
        States ``[x_inf; x_w]``.
    gain : numpy.ndarray
        ``(n, 2)`` Hanus gain ``[0; B_w D_w^-1]`` (``[L_inf D_w^-1; B_w D_w^-1]`` with
        ``track_inf``).
    """
    from aero_rt.controllers.statespace import StateSpace, assemble, series

    w = tuple((int(el["input"]), int(el["output"]), StateSpace.from_dict(el))
              for el in factors["weights"])
    Kd = assemble(w, 2, 2)
    if simplified:
        inf = assemble(tuple((int(el["output"]), int(el["output"]), StateSpace.from_dict(el))
                             for el in factors["inf_simplified"]), 2, 2)
    else:
        inf = StateSpace.from_dict(factors["inf_full"])
    prod = series(inf, Kd)
    n1 = inf.n_states
    Dw_inv = np.linalg.inv(Kd.D)
    L_inf = (tracking_gain(Realisation(inf.A, inf.B, inf.C, inf.D), r=_TRACK_R_ERROR,
                           error_units=True) @ Dw_inv if track_inf else np.zeros((n1, 2)))
    L = np.vstack([L_inf, Kd.B @ Dw_inv])
    return Realisation(prod.A, prod.B, prod.C, prod.D), L


def tracking_gain(real: Realisation, q: float = _TRACK_Q, r: float = _TRACK_R,
                  error_units: bool = False) -> np.ndarray:
    """Gain ``L`` of the conditioning observer (*) of the module docstring.

    The steady-state Kalman predictor gain of ``(A, C)``: with ``P`` the stabilising
    solution of the filter Riccati equation ``P = A P A' - A P C' (C P C' + R)^-1 C P A' +
    Q`` (``Q = q I``, ``R = r I``; scipy's ``solve_discrete_are`` on the dual pair),
    ``L = A P C' (C P C' + R)^-1``, so that ``A - L C`` has all eigenvalues inside the
    unit circle. With ``error_units`` the output weight is ``R = r diag(D D')``: a mismatch
    of ``D_j d`` volts on voltage ``j`` weighs as an error ``d`` (a zero row of ``D`` falls
    back to ``r`` in volts^2); scaling the controller's output by ``k`` then scales ``L``
    by ``1/k`` and leaves ``A - L C`` unchanged. Each SISO block of a simplified
    controller gets its own gain (the blocks are decoupled in ``A``, ``C``, ``Q`` and
    ``R``).

    Parameters
    ----------
    real : Realisation
        The controller; ``(A, C)`` must be detectable (true for a minimal realisation).
    q, r : float
        State and output weights; a small ``r`` gives fast tracking.
    error_units : bool
        Read ``r`` in error units (rad^2, through ``D``) instead of volts^2.

    Returns
    -------
    numpy.ndarray
        ``(n, m)`` gain.
    """
    n, m = real.n_states, real.C.shape[0]
    if n == 0:
        return np.zeros((0, m))
    A, C = real.A, real.C
    Q = q * np.eye(n)
    if error_units:
        d2 = np.sum(real.D * real.D, axis=1)
        R = r * np.diag(np.where(d2 > 0.0, d2, 1.0))
    else:
        R = r * np.eye(m)
    P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    return np.asarray(A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + R))


def conditioned_update(real: Realisation, L: np.ndarray, x: np.ndarray, e: np.ndarray,
                       v_dev: np.ndarray) -> np.ndarray:
    """Next state of a controller conditioned on the applied input, (*) of the module doc.

    ``x+ = A x + B e + L (v_dev - (C x + D e))``, a pure function.

    Parameters
    ----------
    real : Realisation
        The controller.
    L : numpy.ndarray
        Its conditioning gain (:func:`tracking_gain`).
    x, e : numpy.ndarray
        State and error ``r - y`` at this tick.
    v_dev : numpy.ndarray
        Voltage actually applied, as a deviation from this controller's ``u_eq``.
    """
    u = real.C @ x + real.D @ e
    return np.asarray(real.A @ x + real.B @ e + L @ (v_dev - u))


def bumpless_transfer(old: Realisation, x_old: np.ndarray, new: Realisation,
                      x_new: np.ndarray, e: np.ndarray, u_eq_old: np.ndarray,
                      u_eq_new: np.ndarray, horizon: int = 1) -> np.ndarray:
    """State of the incoming controller at a switch, so the voltage does not step.

    Over the next ``horizon`` ticks, with the error held at ``e``, the old controller
    would command ``v_h = u_eq_old + C_o A_o^h x_o + G_o,h e`` (``G_h = C sum_{i<h} A^i B +
    D``); the new state is ``x = x_new + O_n^+ m``, the least-squares change that makes
    the new controller's predicted voltages ``u_eq_new + O_n x + G_n e`` match them
    (``O = [C; C A; ...; C A^(H-1)]``, ``m`` the predicted mismatch; the pseudo-inverse
    drops singular values below 1e-8 of the largest, and gives the least change when the
    match is exact). With ``horizon = 1`` this is the least Euclidean change that makes the
    switching tick exactly continuous, ``x_new + C_n^+ (v - u_eq_new - C_n x_new - D_n
    e)``; a one-tick match can put the change into the controller's fast modes (the
    Tustin images of its fast poles, on the negative real axis) and move the bump to the
    next tick (measured: 0.35 V at the switch, 3.9 V one tick later on a slewed square
    wave); two ticks halve that step, longer horizons cost tracking because the error
    does not hold still during a saturated step (:data:`TRANSFER_HORIZON_TICKS`,
    docs/bank.md). A pure function of both controllers, their states and the error.

    Parameters
    ----------
    old, new : Realisation
        Outgoing and incoming controllers.
    x_old, x_new : numpy.ndarray
        Their states at this tick.
    e : numpy.ndarray
        Error ``r - y`` at this tick.
    u_eq_old, u_eq_new : numpy.ndarray
        Their feedforward voltages (eq. 19).
    horizon : int
        Ticks ``H`` over which the voltages are matched.

    Returns
    -------
    numpy.ndarray
        The incoming controller's state.
    """
    Mn, Mo, Me, c = transfer_maps(old, new, u_eq_old, u_eq_new, horizon)
    return np.asarray(Mn @ x_new + Mo @ x_old + Me @ e + c)


def transfer_maps(old: Realisation, new: Realisation, u_eq_old: np.ndarray,
                  u_eq_new: np.ndarray, horizon: int = 1,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`bumpless_transfer` as affine maps, ``x = M_n x_new + M_o x_old + M_e e + c``.

    ``M_n = I - O_n^+ O_n``, ``M_o = O_n^+ O_o``, ``M_e = O_n^+ (G_o - G_n)`` and ``c =
    O_n^+ [u_eq_old - u_eq_new; ...]``: computed once per pair of controllers, so that a
    switching tick costs three small products.
    """
    Oo, Go, _ = old.predictor(horizon)
    On, Gn, On_pinv = new.predictor(horizon)
    du = np.tile(np.asarray(u_eq_old, dtype=float) - np.asarray(u_eq_new, dtype=float),
                 horizon)
    return (np.eye(new.n_states) - On_pinv @ On, On_pinv @ Oo, On_pinv @ (Go - Gn),
            On_pinv @ du)


class SwitchedBank:
    """The switched controller bank of the interfaces (see the module docstring).

    Build it with :meth:`from_file` or :meth:`from_data`; call :meth:`reset` once before
    the first :meth:`step`.

    Attributes
    ----------
    n_points : int
        Number of local controllers ``L``.
    i_s : int
        Active controller, 1-based (eq. 13/29).
    fault : int
        Fault bits of the last step (:data:`FAULT_MEASUREMENT`, :data:`FAULT_STATE`).
    switched : bool
        True on the tick where ``I_s`` changed.
    switch_count : int
        Switches since :meth:`reset`.
    theta_eq : numpy.ndarray
        Equilibrium pitches of the points, rad.
    u_eq : numpy.ndarray
        ``(L, 2)`` equilibrium voltages (eq. 19).
    realisations : tuple of Realisation
        The discrete controllers in use (simplified or full).
    gains, aw_gains : tuple of numpy.ndarray
        Conditioning gains of each controller when inactive (bumpless, error units) and
        when active (anti-windup, volts); see :func:`tracking_gain`.
    """

    def __init__(self, realisations: Sequence[Realisation], u_eq: np.ndarray,
                 theta_eq: Sequence[float], bank_cfg: BankConfig, *,
                 weight_gains: Sequence[np.ndarray] | None = None,
                 integrators: Sequence[Sequence[tuple[int, int]]] | None = None,
                 filters: Sequence[Sequence[tuple[int, int]]] | None = None,
                 kind: str = "dnrc",
                 plant: PlantParams | None = None,
                 feedforward: tuple[str, str] | None = None,
                 prefilter: tuple[float, float] = (1.0, 1.0)) -> None:
        if len(realisations) == 0 or len(realisations) != len(theta_eq):
            raise BankFileError(
                f"bank: expected one controller per equilibrium point, got "
                f"{len(realisations)} for {len(theta_eq)} points"
            )
        self.realisations = tuple(realisations)
        #: gains ``a`` of the reference prefilter per axis, ``r_f+ = r_f + a (r - r_f)``
        #: (:func:`prefilter_gains`; 1: no prefilter)
        self.prefilter = (float(prefilter[0]), float(prefilter[1]))
        self._rf0 = self._rf1 = 0.0
        #: the controller kind of the bank file (`dnrc`, `lqri`, `pid`)
        self.kind = str(kind)
        self.n_points = len(self.realisations)
        self.theta_eq = np.asarray(theta_eq, dtype=float)
        self.u_eq = np.array(u_eq, dtype=float).reshape(self.n_points, 2)
        for i, rl in enumerate(self.realisations):
            if rl.C.shape[0] != 2 or rl.B.shape[1] not in (2, 4):
                raise BankFileError(
                    f"bank point {i + 1}: expected a controller from 2 errors (or 2 errors "
                    f"and 2 measurements) to 2 voltages, got {rl.B.shape[1]} to {rl.C.shape[0]}"
                )
        self.voltage_limit = float(bank_cfg.voltage_limit)
        self.bumpless = bool(bank_cfg.bumpless)
        self.antiwindup = bool(bank_cfg.antiwindup)
        self.conditioning = str(bank_cfg.conditioning)
        #: the feedforward mode and the decoupler flown: ``feedforward`` when given (a
        #: baseline bank's own record), else ``[bank] u_eq`` and ``decouple``
        self.u_eq_mode, self.decouple = (str(v) for v in (
            feedforward or (bank_cfg.u_eq, bank_cfg.decouple)))
        needs_plant = self.u_eq_mode != "design" or self.decouple != "none"
        if needs_plant and plant is None:
            raise BankFileError(
                f"bank: feedforward u_eq = {self.u_eq_mode!r}, decouple = {self.decouple!r} "
                f"need the design plant (the bank's config.plant), the bank has none; "
                f"regenerate with `aero-rt design --out FILE`"
            )
        #: eq. (19): u_eq(theta) = cos(theta) * ueq_per_cos; static decoupler gain, V/V
        self._ueq_per_cos = (0.0, 0.0)
        self.decoupler_gain = 0.0
        if plant is not None:
            _, u1 = equilibrium(0.0, plant)
            self._ueq_per_cos = (float(u1[0]), float(u1[1]))
            if self.decouple == "static":
                self.decoupler_gain = -plant.Kyp / plant.Kyy
        try:
            self.scheduler = Scheduler(self.theta_eq, math.radians(bank_cfg.hysteresis_deg),
                                       bank_cfg.dwell_s)
        except ValueError as exc:
            raise BankFileError(f"bank: {exc}; regenerate with `aero-rt design --out FILE`"
                                ) from None
        self.gains, self.aw_gains = self._conditioning_gains(weight_gains)
        #: per controller, ``(state, motor)`` of the integrators that conditional
        #: integration holds while that motor saturates (the baseline kinds' anti-windup);
        #: empty for the DNRC, whose anti-windup is its conditioning gain
        self.integrators = tuple(tuple((int(q), int(j)) for q, j in rows)
                                 for rows in (integrators or [()] * self.n_points))
        #: per controller, ``(state, measurement)`` of the measurement filters that
        #: :meth:`reset` starts at the measurement (the baseline kinds' rate filters)
        self.filters = tuple(tuple((int(q), int(j)) for q, j in rows)
                             for rows in (filters or [()] * self.n_points))
        self._build()
        self.i_s = 1
        self.fault = 0
        self.switched = False
        self.reset(np.zeros(2), np.zeros(2))

    def _conditioning_gains(self, weight_gains: Sequence[np.ndarray] | None,
                            ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """Gains of (*) for the inactive (bumpless) and the active (anti-windup) role."""
        if self.conditioning in ("weight", "factors"):
            if weight_gains is None or len(weight_gains) != self.n_points:
                raise BankFileError(
                    "bank: [bank] conditioning = 'weight' needs the controllers' factors "
                    "(K_d and K_inf apart); regenerate with `aero-rt design --out FILE`"
                )
            g = tuple(np.asarray(L, dtype=float) for L in weight_gains)
            return g, g
        if self.conditioning == "none":
            z = tuple(np.zeros((rl.n_states, 2)) for rl in self.realisations)
            return z, z
        gains, aw_gains = [], []
        for i, rl in enumerate(self.realisations):
            try:
                aw_gains.append(tracking_gain(rl))
                gains.append(tracking_gain(rl, r=_TRACK_R_ERROR, error_units=True))
            except (ValueError, np.linalg.LinAlgError):
                raise BankFileError(
                    f"bank point {i + 1}: no stable conditioning gain (the controller's "
                    f"modes are not all observable from its output); expected a minimal "
                    f"realisation; regenerate with `aero-rt design --out FILE`"
                ) from None
        return tuple(gains), tuple(aw_gains)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_data(cls, data: Mapping[str, Any], bank_cfg: BankConfig,
                  period_s: float) -> SwitchedBank:
        """From a bank dict (the bank file's layout); ``bank_cfg`` picks the controllers.

        A ``dnrc`` bank: ``bank_cfg.simplified`` picks ``K~_f`` (eq. 8-10) or the full
        ``K_f`` (eq. 9); with ``bank_cfg.conditioning = "weight"`` (or ``"factors"``) each is
        run as the product of its stored factors, ``K_d (-K_inf)`` (:func:`weight_factored`),
        otherwise as the stored minimal realisation. A baseline bank (``lqri``, ``pid``,
        :mod:`aero_rt.controllers.baseline`): its one controller per point, inputs ``[e; y]``;
        ``conditioning = "weight"`` (or ``"factors"``) then means the design's own
        conditioning gain (its integrators), ``observer`` and ``none`` as for the DNRC;
        its feedforward and decoupler are the bank file's ``feedforward`` record
        (:func:`baseline_feedforward`), not ``bank_cfg``'s.

        Raises
        ------
        aero_rt.controllers.errors.BankFileError
            If the bank's period differs from ``period_s`` or a point is malformed.
        """
        bank_period = float(data.get("period_s", math.nan))
        if not math.isclose(bank_period, period_s, rel_tol=1e-9, abs_tol=1e-12):
            raise BankFileError(
                f"bank: period {bank_period:g} s, expected the loop's {period_s:g} s; "
                f"regenerate with `aero-rt design --out FILE`"
            )
        points = data.get("points") or []
        if not points:
            raise BankFileError("bank: expected at least one point, got none; "
                                "regenerate with `aero-rt design --out FILE`")
        kind = data.get("kind", "dnrc")
        ff = None if kind == "dnrc" else baseline_feedforward(data, str(kind))
        own = bank_cfg.conditioning in ("weight", "factors")
        reals, u_eq, theta, gains = [], [], [], []
        integ: list[list[tuple[int, int]]] = []
        filt: list[list[tuple[int, int]]] = []
        for i, pt in enumerate(points):
            try:
                if kind != "dnrc":  # a baseline kind: one controller from [e; y]
                    rl = Realisation.from_dict(pt["controller"])
                    gains.append(np.asarray(pt["conditioning_gain"], dtype=float))
                    integ.append([(int(q), int(j)) for q, j in pt["integrators"]])
                    filt.append([(int(q), int(j)) for q, j in pt["filters"]])
                elif own:
                    if "factors" not in pt:
                        raise BankFileError(
                            f"bank point {i + 1}: no factors (K_d and K_inf apart), which "
                            f"[bank] conditioning = 'weight' needs; regenerate with "
                            f"`aero-rt design --out FILE`, or set conditioning = 'observer'")
                    rl, L = weight_factored(pt["factors"], bank_cfg.simplified,
                                            bank_cfg.conditioning == "factors")
                    gains.append(L)
                elif bank_cfg.simplified:
                    rl = assemble_blocks(pt["simplified"])
                else:
                    rl = Realisation.from_dict(pt["full"])
                reals.append(rl)
                u_eq.append([float(v) for v in pt["u_eq"]])
                theta.append(float(pt["theta_eq"]))
            except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
                raise BankFileError(
                    f"bank point {i + 1}: malformed controller ({exc}); "
                    f"regenerate with `aero-rt design --out FILE`"
                ) from None
        if any(len(u) != 2 for u in u_eq):
            raise BankFileError("bank: expected u_eq with 2 voltages per point; "
                                "regenerate with `aero-rt design --out FILE`")
        return cls(reals, np.asarray(u_eq), theta, bank_cfg,
                   prefilter=prefilter_gains(data.get("prefilter_s"), period_s),
                   weight_gains=gains if own else None, plant=_design_plant(data),
                   integrators=integ if (kind != "dnrc" and own) else None,
                   filters=filt if kind != "dnrc" else None, kind=str(kind),
                   feedforward=ff)

    @classmethod
    def from_file(cls, path: str | Path, bank_cfg: BankConfig, period_s: float) -> SwitchedBank:
        """Load a bank file (checked by :func:`aero_rt.controllers.bankfile.load_bank`)."""
        from aero_rt.controllers.bankfile import load_bank

        bank = load_bank(path, expected_period_s=period_s)
        return cls.from_data(_bank_dict(bank), bank_cfg, period_s)

    def _build(self) -> None:
        """Precompute one fused matrix per possible active controller (off the hot path).

        ``v = [x (n); C x (2L); e (2); v_dev (2); 1]`` and ``w = M_a v = [x+ (n); C x+
        (2L)]`` (the ``C x`` slot of ``v`` feeds the outputs, its columns of ``M_a`` are 0)
        where ``v_dev`` is the applied voltage less the feedforward of this tick (and less
        the decoupler's share), i.e. the part the active controller delivered. For
        controller ``i`` with conditioning flag ``f_i`` and gain ``L_i`` (anti-windup flag
        for the active one, bumpless for the others), (*) of the module docstring expands
        to ``x_i+ = (A_i - f_i L_i C_i) x_i + (B_i - f_i L_i D_i) e + f_i L_i (v_dev -
        (u_eq_i - u_eq_a))``; the last term is zero when the feedforward is common to all
        controllers (``u_eq`` at the reference or the measurement). A switch swaps ``M_a``
        in O(1).
        """
        L = self.n_points
        sizes = [rl.n_states for rl in self.realisations]
        n = sum(sizes)
        self._n = n
        self._slices = []
        s = 0
        for q in sizes:
            self._slices.append(slice(s, s + q))
            s += q
        Cblk = np.zeros((2 * L, n))
        for i, (rl, sl) in enumerate(zip(self.realisations, self._slices, strict=True)):
            Cblk[2 * i:2 * i + 2, sl] = rl.C
        k = n + 2 * L
        on = self.conditioning != "none"
        per_point = self.u_eq_mode == "design"
        wide = [_with_measurements(rl) for rl in self.realisations]
        #: ``_M[a][s]``: the fused matrix with controller ``a`` active and the motors'
        #: saturation pattern ``s`` (bit 0 pitch, bit 1 yaw), which only conditional
        #: integration tells apart
        self._M: list[list[np.ndarray]] = []
        for active in range(L):
            top = np.zeros((n, k + N_SLOTS))
            clamp = on and self.antiwindup and bool(self.integrators[active])
            for i, (rl, gb, ga, sl) in enumerate(zip(wide, self.gains, self.aw_gains,
                                                     self._slices, strict=True)):
                g = ga if i == active else gb
                f = 1.0 if on and (self.antiwindup if i == active else self.bumpless) else 0.0
                if i == active and clamp:
                    f = 0.0  # anti-windup by conditional integration instead
                top[sl, sl] = rl.A - f * g @ rl.C
                top[sl, k:k + 4] = rl.B - f * g @ rl.D
                top[sl, k + 4:k + 6] = f * g
                if per_point:
                    top[sl, k + 6] = -f * g @ (self.u_eq[i] - self.u_eq[active])
            patterns = []
            for sat in range(4):
                t = top.copy()
                if clamp:
                    base = self._slices[active].start
                    for q, j in self.integrators[active]:
                        if sat >> j & 1:  # motor j saturated: its integrators hold
                            t[base + q, :] = 0.0
                            t[base + q, base + q] = 1.0
                patterns.append(np.ascontiguousarray(np.vstack([t, Cblk @ t])))
                if not clamp:
                    patterns *= 4  # one matrix serves every pattern
                    break
            self._M.append(patterns)
        self._Dflat = [rl.D.reshape(-1).tolist() for rl in wide]
        self._u_eq_list = [(float(u[0]), float(u[1])) for u in self.u_eq]
        self._ff_mode = {"design": 0, "reference": 1, "measured": 2}[self.u_eq_mode]
        # ping-pong buffers: one tick's product is written into the other buffer
        self._va = np.zeros(k + N_SLOTS)
        self._vb = np.zeros(k + N_SLOTS)
        self._head = self._heads()
        self._out = np.zeros(2)
        self._in = np.zeros(4)  # [e; y] of this tick
        # the maps of :func:`bumpless_transfer` per (old, new) pair, off the tick path; a
        # feedforward common to all controllers is the same on both sides of a switch
        common = self._ff_mode != 0
        self._transfer = {
            (i, j): transfer_maps(wide[i], wide[j],
                                  np.zeros(2) if common else self.u_eq[i],
                                  np.zeros(2) if common else self.u_eq[j],
                                  TRANSFER_HORIZON_TICKS)
            for i in range(L) for j in range(L) if i != j}

    def _heads(self) -> dict[int, np.ndarray]:
        """The product's target in each ping-pong buffer ([x+; C x+]), as views made once,
        by the buffer's id."""
        k = self._n + 2 * self.n_points
        return {id(self._va): self._va[:k], id(self._vb): self._vb[:k]}

    def __getstate__(self) -> dict[str, Any]:
        # a copy (copy.deepcopy, pickle) makes its views on its own buffers
        state = self.__dict__.copy()
        del state["_head"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._head = self._heads()

    def feedforward(self, theta_ref: float, theta: float) -> tuple[float, float]:
        """The feedforward voltages ``u_eq`` of this tick (eq. 19), per ``[bank] u_eq``.

        ``design``: the active point's ``u_eq^i`` (the paper's structure); ``reference``:
        eq. (19) at the pitch reference, ``u_eq(theta_ref) = m g l cos(theta_ref) [K_yy,
        -K_yp] / (K_pp K_yy - K_py K_yp)``; ``measured``: eq. (19) at the measured pitch.
        """
        if self._ff_mode == 0:
            return self._u_eq_list[self.i_s - 1]
        c = math.cos(theta_ref if self._ff_mode == 1 else theta)
        return c * self._ueq_per_cos[0], c * self._ueq_per_cos[1]

    def reset(self, y: np.ndarray, r: np.ndarray) -> None:
        """Start afresh: ``I_s`` from the pitch ``y[0]`` (eq. 13/29), all states zero but
        the measurement filters of the baseline kinds, which start at the measurement (so
        that a rate estimate starts at 0, not at ``a y``).

        With zero states a DNRC controller commands its ``u_eq`` plus ``D (r - y)``.
        """
        self._va[:] = 0.0
        self._vb[:] = 0.0
        for sl, rows in zip(self._slices, self.filters, strict=True):
            for q, j in rows:
                self._va[sl.start + q] = float(y[j])
        k = self._n
        for i, (rl, sl) in enumerate(zip(self.realisations, self._slices, strict=True)):
            self._va[k + 2 * i:k + 2 * i + 2] = rl.C @ self._va[sl]  # the stored C x
        self._v, self._w = self._va, self._vb
        self.i_s = self.scheduler.reset(float(y[0]))
        self._rf0, self._rf1 = float(r[0]), float(r[1])  # the prefilter starts at rest
        self.switch_count = 0
        self.switched = False
        self.fault = 0
        self._out[:] = 0.0

    @property
    def states(self) -> list[np.ndarray]:
        """Copies of each controller's state (for inspection and tests)."""
        return [self._v[sl].copy() for sl in self._slices]

    def step(self, t_s: float, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        """One tick: volts ``u_eq(I_s) + K~_f(I_s) (r - y)``, saturated; never raises.

        Parameters
        ----------
        t_s : float
            Time, s (for the dwell time).
        y : numpy.ndarray
            Measured ``(theta, psi)``, rad.
        r : numpy.ndarray
            Reference ``(theta_ref, psi_ref)``, rad.

        Returns
        -------
        numpy.ndarray
            The bank's preallocated ``(2,)`` output ``(V_mp, V_my)``, overwritten by the
            next call; zeros when :attr:`fault` is set.
        """
        out = self._out
        try:
            return self._step(t_s, y, r)
        except Exception:  # the tick path never raises: report and fall back to 0 V
            self.fault |= FAULT_STATE
            out[:] = 0.0
            return out

    def _step(self, t_s: float, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        out = self._out
        self.switched = False
        if self.fault & FAULT_STATE:
            out[:] = 0.0
            return out
        y0, y1 = y.tolist()  # plain floats, in one call
        r0, r1 = r.tolist()
        e0 = r0 - y0
        e1 = r1 - y1
        if not (math.isfinite(e0) and math.isfinite(e1)):
            self.fault = FAULT_MEASUREMENT
            out[:] = 0.0
            return out
        a0, a1 = self.prefilter
        if a0 != 1.0 or a1 != 1.0:  # the reference prefilter: the bank follows r_f
            self._rf0 = r0 = self._rf0 + a0 * (r0 - self._rf0)
            self._rf1 = r1 = self._rf1 + a1 * (r1 - self._rf1)
            e0 = r0 - y0
            e1 = r1 - y1
        self.fault = 0
        v, w, n = self._v, self._w, self._n
        if self.scheduler.update(t_s, y0):
            w_in = self._in  # [e; y] of this tick, for the transfer
            w_in[0] = e0
            w_in[1] = e1
            w_in[2] = y0
            w_in[3] = y1
            self._switch(self.i_s, self.scheduler.i_s)
        a = self.i_s - 1
        h = n + 2 * a                      # C x of the active controller, from the last product
        d = self._Dflat[a]
        f0, f1 = self.feedforward(r0, y0)
        lim = self.voltage_limit
        u0 = f0 + float(v[h]) + d[0] * e0 + d[1] * e1 + d[2] * y0 + d[3] * y1
        u0 = lim if u0 > lim else (-lim if u0 < -lim else u0)
        # the static decoupler (eq. 14's yaw torque K_yp V_mp cancelled by the yaw motor)
        # acts on the pitch voltage actually applied
        dec = self.decoupler_gain * (u0 - f0)
        u1 = f1 + dec + float(v[h + 1]) + d[4] * e0 + d[5] * e1 + d[6] * y0 + d[7] * y1
        u1 = lim if u1 > lim else (-lim if u1 < -lim else u1)
        k = n + 2 * self.n_points
        v[k] = e0
        v[k + 1] = e1
        v[k + 2] = y0
        v[k + 3] = y1
        v[k + 4] = u0 - f0
        v[k + 5] = u1 - f1 - dec
        v[k + 6] = 1.0
        head = self._head[id(w)]
        sat = (u0 == lim or u0 == -lim) + 2 * (u1 == lim or u1 == -lim)
        self._M[a][sat].dot(v, out=head)  # the method: np.dot's dispatch costs 0.2 us
        self._v, self._w = w, v
        size = float(head.dot(head))
        if not (math.isfinite(size) and size < STATE_LIMIT_V * STATE_LIMIT_V):
            self.fault = FAULT_STATE
            out[:] = 0.0
            return out
        out[0] = u0
        out[1] = u1
        return out

    def _switch(self, old: int, new: int) -> None:
        """Hand over from controller ``old`` to ``new`` (1-based) at this tick.

        The fused matrix of the new active controller is swapped in by :meth:`_step`; with
        bumpless transfer on, the new controller's state is set by
        :func:`bumpless_transfer` and its stored ``C x`` refreshed to match.
        """
        self.i_s = new
        self.switched = True
        self.switch_count += 1
        if self.bumpless:
            i, j = old - 1, new - 1
            si, sj = self._slices[i], self._slices[j]
            new_rl = self.realisations[j]
            Mn, Mo, Me, c = self._transfer[(i, j)]  # bumpless_transfer, precomputed
            x = Mn @ self._v[sj] + Mo @ self._v[si] + Me @ self._in + c
            self._v[sj] = x
            h = self._n + 2 * j
            self._v[h:h + 2] = new_rl.C @ x


    # ------------------------------------------------------------------ another bank

    def prepare_takeover(self, old: SwitchedBank) -> None:
        """Precompute, off the tick, the transfer from every controller of the flying bank
        ``old`` to every one of this bank: :func:`transfer_maps` per pair, with the
        feedforward difference kept apart as its linear map (``c = C_d (u_eq_old -
        u_eq_new)``, the two feedforwards known only at the switching tick).
        :meth:`take_over` needs it."""
        z = np.zeros(2)
        wo = [_with_measurements(rl) for rl in old.realisations]
        wn = [_with_measurements(rl) for rl in self.realisations]
        maps = {}
        for i, a in enumerate(wo):
            for j, b in enumerate(wn):
                Mn, Mo, Me, _ = transfer_maps(a, b, z, z, TRANSFER_HORIZON_TICKS)
                Cd = np.column_stack([transfer_maps(a, b, unit, z, TRANSFER_HORIZON_TICKS)[3]
                                      for unit in np.eye(2)])
                maps[(i, j)] = (Mn, Mo, Me, Cd)
        self._takeover = (id(old), maps)

    def take_over(self, old: SwitchedBank, y: np.ndarray, r: np.ndarray) -> None:
        """Take over from the flying bank ``old`` at this tick, before this bank's first
        :meth:`step`: the bumpless transfer between scheduled controllers
        (:func:`bumpless_transfer`, over :data:`TRANSFER_HORIZON_TICKS`) from ``old``'s
        active controller to this bank's, chosen from the pitch (eq. 13/29).

        This bank starts afresh (:meth:`reset`) but for its reference prefilter, which
        continues ``old``'s, and its active controller's state, set so that its voltages
        match the ones ``old`` would command; each bank's feedforward (eq. 19) and
        decoupler share at this tick (at ``old``'s last pitch voltage) enter as its
        ``u_eq``. With ``[bank] bumpless`` off the state stays as :meth:`reset` left it.
        Needs :meth:`prepare_takeover` with ``old``; small products only.
        """
        if getattr(self, "_takeover", (None,))[0] != id(old):
            raise ValueError("take_over: expected prepare_takeover(old) with this bank first")
        self.reset(y, r)
        self._rf0, self._rf1 = old._rf0, old._rf1
        if not self.bumpless:
            return
        y0, y1 = float(y[0]), float(y[1])
        r0, r1 = float(r[0]), float(r[1])
        a0, a1 = self.prefilter
        r0 = self._rf0 + a0 * (r0 - self._rf0)  # as this bank's step will filter it
        r1 = self._rf1 + a1 * (r1 - self._rf1)
        w_in = np.array([r0 - y0, r1 - y1, y0, y1])
        if not np.all(np.isfinite(w_in)):
            return  # the step reports the measurement fault
        vp = float(old._out[0])
        fo, fn = old.feedforward(r0, y0), self.feedforward(r0, y0)
        du = np.array([fo[0] - fn[0], fo[1] + old.decoupler_gain * (vp - fo[0])
                       - fn[1] - self.decoupler_gain * (vp - fn[0])])
        i, j = old.i_s - 1, self.i_s - 1
        Mn, Mo, Me, Cd = self._takeover[1][(i, j)]
        sj = self._slices[j]
        x = Mn @ self._v[sj] + Mo @ old._v[old._slices[i]] + Me @ w_in + Cd @ du
        self._v[sj] = x
        h = self._n + 2 * j
        self._v[h:h + 2] = self.realisations[j].C @ x


def baseline_feedforward(data: Mapping[str, Any], kind: str) -> tuple[str, str]:
    """``(u_eq, decouple)`` of a baseline bank's ``feedforward`` record, checked.

    Raises
    ------
    aero_rt.controllers.errors.BankFileError
        If the record is missing (a bank written before each kind owned its feedforward
        and decoupler, which flew ``[bank]``'s) or names an unknown mode.
    """
    rec = data.get("feedforward")
    got = (rec.get("u_eq"), rec.get("decouple")) if isinstance(rec, Mapping) else None
    regen = f"regenerate with `aero-rt design --method {kind} --out FILE`"
    if rec is None:
        raise BankFileError(f"bank: this {kind} bank has no feedforward record (written before "
                            f"each kind owned its feedforward and decoupler); {regen}")
    if got is None or got[0] not in FEEDFORWARD_MODES or got[1] not in DECOUPLERS:
        raise BankFileError(
            f"bank: feedforward record {rec!r}: expected {{\"u_eq\": "
            f"{' | '.join(FEEDFORWARD_MODES)}, \"decouple\": {' | '.join(DECOUPLERS)}}}; "
            f"{regen}")
    return str(got[0]), str(got[1])


def _with_measurements(rl: Realisation) -> Realisation:
    """``rl`` with inputs ``[e; y]``: an error-form controller gets zero columns for ``y``."""
    if rl.B.shape[1] == 4:
        return rl
    n = rl.n_states
    return Realisation(rl.A, np.hstack([rl.B, np.zeros((n, 2))]), rl.C,
                       np.hstack([rl.D, np.zeros((2, 2))]))


def _design_plant(data: Mapping[str, Any]) -> PlantParams | None:
    """The plant the bank was designed for (its ``config.plant``), or None."""
    plant = (data.get("config") or {}).get("plant")
    if not isinstance(plant, Mapping):
        return None
    try:
        return PlantParams(**{k: float(v) for k, v in plant.items()})
    except (TypeError, ValueError):
        raise BankFileError("bank: config.plant is not a table of Table 1's parameters; "
                            "regenerate with `aero-rt design --out FILE`") from None


def prefilter_gains(time_constants: Any, period_s: float) -> tuple[float, float]:
    """Gains of the reference prefilter of a bank file's ``prefilter_s`` (``[design]
    prefilter_pitch_s``, ``prefilter_yaw_s``): per axis the first-order lag
    ``1 / (tau s + 1)`` held over the period, ``r_f+ = r_f + a (r - r_f)`` with ``a = 1 -
    exp(-T / tau)`` (exact for a reference held over each period); ``tau = 0`` or no
    ``prefilter_s`` gives ``a = 1``, no prefilter.

    Raises
    ------
    aero_rt.controllers.errors.BankFileError
        If ``prefilter_s`` is not two time constants >= 0.
    """
    if time_constants is None:
        return 1.0, 1.0
    try:
        taus = [float(v) for v in time_constants]
    except (TypeError, ValueError):
        taus = []
    if len(taus) != 2 or not all(math.isfinite(t) and t >= 0.0 for t in taus):
        raise BankFileError(f"bank: prefilter_s is {time_constants!r}, expected two time "
                            f"constants >= 0 (s); regenerate with `aero-rt design --out FILE`")
    a0, a1 = (1.0 if t == 0.0 else -math.expm1(-period_s / t) for t in taus)
    return a0, a1


def _bank_dict(bank: Any) -> Mapping[str, Any]:
    """The plain dict behind a :func:`aero_rt.controllers.bankfile.load_bank` result."""
    if isinstance(bank, Mapping):
        return bank
    for attr in ("data", "raw", "as_dict", "to_dict"):
        val = getattr(bank, attr, None)
        if val is not None:
            return val() if callable(val) else val
    raise BankFileError(f"bank: cannot read a bank from {type(bank).__name__}")
