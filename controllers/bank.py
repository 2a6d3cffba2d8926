"""The run-time switched controller bank: ``u = u_eq(I_s) + K~_f(I_s) (r - y)``.

This is the on-line half of the paper's global controller ``K_global`` (eq. 13, 29): the
``L`` discrete local controllers of a bank file (written by ``aero-rt design``), the
selection of the active one by pitch (:mod:`controllers.scheduling`), and the three things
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

from controllers.errors import BankFileError
from controllers.scheduling import Scheduler

if TYPE_CHECKING:
    from aero_rt.config import BankConfig

__all__ = [
    "FAULT_MEASUREMENT",
    "FAULT_STATE",
    "STATE_LIMIT_V",
    "Realisation",
    "SwitchedBank",
    "assemble_blocks",
    "bumpless_transfer",
    "conditioned_update",
    "tracking_gain",
]

#: Fault bit: the measurement (or reference) was NaN or infinite on this tick.
FAULT_MEASUREMENT = 1
#: Fault bit: a controller state is not finite or blew up; latched until ``reset()``.
FAULT_STATE = 2
#: Blow-up bound: a controller whose state part of the output exceeds this many volts has
#: diverged (the motors saturate at 24 V; windup without anti-windup stays far below this).
STATE_LIMIT_V = 1.0e6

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
    #: Moore-Penrose pseudo-inverse of ``C`` (computed once; used at switches)
    C_pinv: np.ndarray = field(init=False, repr=False, compare=False)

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
        pinv = np.linalg.pinv(C) if C.size else np.zeros((C.shape[1], C.shape[0]))
        pinv.setflags(write=False)
        object.__setattr__(self, "C_pinv", pinv)

    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return int(self.A.shape[0])

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Realisation:
        """From a bank file's ``{"A": ..., "B": ..., "C": ..., "D": ...}`` (nested lists)."""
        return cls(*(np.asarray(d[k], dtype=float) for k in "ABCD"))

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
    reals = [Realisation.from_dict(b) for b in blocks]
    n = sum(r.n_states for r in reals)
    A = np.zeros((n, n))
    B = np.zeros((n, n_out))
    C = np.zeros((n_in, n))
    D = np.zeros((n_in, n_out))
    s = 0
    for blk, r in zip(blocks, reals, strict=True):
        j, k = int(blk["input"]), int(blk["output"])
        if not (0 <= j < n_in and 0 <= k < n_out) or r.B.shape[1] != 1 or r.C.shape[0] != 1:
            raise ValueError(
                f"simplified block ({j}, {k}): expected a SISO block with input < {n_in} "
                f"and output < {n_out}"
            )
        q = r.n_states
        A[s:s + q, s:s + q] = r.A
        B[s:s + q, k] = r.B[:, 0]
        C[j, s:s + q] = r.C[0, :]
        D[j, k] += r.D[0, 0]
        s += q
    return Realisation(A, B, C, D)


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
                      u_eq_new: np.ndarray) -> np.ndarray:
    """State of the incoming controller at a switch, so the voltage does not step.

    The old controller would command ``v = u_eq_old + C_o x_o + D_o e`` at this tick; the
    new state is the one nearest ``x_new`` (least Euclidean change) for which the new
    controller commands the same voltage: ``x = x_new + C_n^+ (v - u_eq_new - C_n x_new -
    D_n e)``. A pure function of both controllers, their states and the error; with the
    inactive controllers tracked by (*), the change is small, and it makes the switching
    tick exactly continuous.

    Parameters
    ----------
    old, new : Realisation
        Outgoing and incoming controllers.
    x_old, x_new : numpy.ndarray
        Their states at this tick.
    e : numpy.ndarray
        Error ``r - y`` at this tick.
    u_eq_old, u_eq_new : numpy.ndarray
        Their equilibrium voltages (eq. 19).

    Returns
    -------
    numpy.ndarray
        The incoming controller's state.
    """
    v = u_eq_old + old.C @ x_old + old.D @ e
    mismatch = v - u_eq_new - new.C @ x_new - new.D @ e
    return np.asarray(x_new + new.C_pinv @ mismatch)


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
                 theta_eq: Sequence[float], bank_cfg: BankConfig) -> None:
        if len(realisations) == 0 or len(realisations) != len(theta_eq):
            raise BankFileError(
                f"bank: expected one controller per equilibrium point, got "
                f"{len(realisations)} for {len(theta_eq)} points"
            )
        self.realisations = tuple(realisations)
        self.n_points = len(self.realisations)
        self.theta_eq = np.asarray(theta_eq, dtype=float)
        self.u_eq = np.array(u_eq, dtype=float).reshape(self.n_points, 2)
        for i, rl in enumerate(self.realisations):
            if rl.C.shape[0] != 2 or rl.B.shape[1] != 2:
                raise BankFileError(
                    f"bank point {i + 1}: expected a controller from 2 errors to 2 voltages, "
                    f"got {rl.B.shape[1]} to {rl.C.shape[0]}"
                )
        self.voltage_limit = float(bank_cfg.voltage_limit)
        self.bumpless = bool(bank_cfg.bumpless)
        self.antiwindup = bool(bank_cfg.antiwindup)
        try:
            self.scheduler = Scheduler(self.theta_eq, math.radians(bank_cfg.hysteresis_deg),
                                       bank_cfg.dwell_s)
        except ValueError as exc:
            raise BankFileError(f"bank: {exc}; regenerate with `aero-rt design --out FILE`"
                                ) from None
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
        self.gains = tuple(gains)
        self.aw_gains = tuple(aw_gains)
        self._build()
        self.i_s = 1
        self.fault = 0
        self.switched = False
        self.reset(np.zeros(2), np.zeros(2))

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_data(cls, data: Mapping[str, Any], bank_cfg: BankConfig,
                  period_s: float) -> SwitchedBank:
        """From a bank dict (the bank file's layout); ``bank_cfg.simplified`` picks the bank.

        Raises
        ------
        controllers.errors.BankFileError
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
        reals, u_eq, theta = [], [], []
        for i, pt in enumerate(points):
            try:
                if bank_cfg.simplified:
                    reals.append(assemble_blocks(pt["simplified"]))
                else:
                    reals.append(Realisation.from_dict(pt["full"]))
                u_eq.append([float(v) for v in pt["u_eq"]])
                theta.append(float(pt["theta_eq"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise BankFileError(
                    f"bank point {i + 1}: malformed controller ({exc}); "
                    f"regenerate with `aero-rt design --out FILE`"
                ) from None
        if any(len(u) != 2 for u in u_eq):
            raise BankFileError("bank: expected u_eq with 2 voltages per point; "
                                "regenerate with `aero-rt design --out FILE`")
        return cls(reals, np.asarray(u_eq), theta, bank_cfg)

    @classmethod
    def from_file(cls, path: str | Path, bank_cfg: BankConfig, period_s: float) -> SwitchedBank:
        """Load a bank file (checked by :func:`controllers.bankfile.load_bank`)."""
        from controllers.bankfile import load_bank

        bank = load_bank(path, expected_period_s=period_s)
        return cls.from_data(_bank_dict(bank), bank_cfg, period_s)

    def _build(self) -> None:
        """Precompute one fused matrix per possible active controller (off the hot path).

        ``v = [x (n); C x (2L); e (2); v_applied (2); 1]`` and ``w = M_a v = [x+ (n); C x+
        (2L)]`` (the ``C x`` slot of ``v`` feeds the outputs, its columns of ``M_a`` are 0)
        where, for controller ``i`` with conditioning flag ``f_i`` and gain ``L_i``
        (anti-windup flag and gain for the active one, bumpless for the others), (*) of
        the module docstring expands to
        ``x_i+ = (A_i - f_i L_i C_i) x_i + (B_i - f_i L_i D_i) e + f_i L_i (v - u_eq_i)``.
        A switch swaps ``M_a`` in O(1).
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
        self._M: list[np.ndarray] = []
        for active in range(L):
            top = np.zeros((n, k + 5))
            for i, (rl, gb, ga, sl) in enumerate(zip(self.realisations, self.gains,
                                                     self.aw_gains, self._slices, strict=True)):
                g = ga if i == active else gb
                f = 1.0 if (self.antiwindup if i == active else self.bumpless) else 0.0
                top[sl, sl] = rl.A - f * g @ rl.C
                top[sl, k:k + 2] = rl.B - f * g @ rl.D
                top[sl, k + 2:k + 4] = f * g
                top[sl, k + 4] = -f * g @ self.u_eq[i]
            self._M.append(np.ascontiguousarray(np.vstack([top, Cblk @ top])))
        self._Dflat = [rl.D.reshape(-1).tolist() for rl in self.realisations]
        self._u_eq_list = [(float(u[0]), float(u[1])) for u in self.u_eq]
        # ping-pong buffers: one tick's product is written into the other buffer
        self._va = np.zeros(n + 2 * L + 5)
        self._vb = np.zeros(n + 2 * L + 5)
        # the product's target in each buffer ([x+; C x+]), as views made once
        self._head = {id(self._va): self._va[:k], id(self._vb): self._vb[:k]}
        self._out = np.zeros(2)
        self._e = np.zeros(2)

    def reset(self, y: np.ndarray, r: np.ndarray) -> None:
        """Start afresh: ``I_s`` from the pitch ``y[0]`` (eq. 13/29), all states zero.

        With zero states every controller commands its ``u_eq`` plus ``D (r - y)``.
        """
        self._va[:] = 0.0
        self._vb[:] = 0.0
        self._v, self._w = self._va, self._vb
        self.i_s = self.scheduler.reset(float(y[0]))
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
        e0 = float(r[0]) - float(y[0])
        e1 = float(r[1]) - float(y[1])
        if not (math.isfinite(e0) and math.isfinite(e1)):
            self.fault = FAULT_MEASUREMENT
            out[:] = 0.0
            return out
        self.fault = 0
        v, w, n = self._v, self._w, self._n
        e = self._e
        e[0] = e0
        e[1] = e1
        if self.scheduler.update(t_s, float(y[0])):
            self._switch(self.i_s, self.scheduler.i_s)
        a = self.i_s - 1
        h = n + 2 * a                      # C x of the active controller, from the last product
        d = self._Dflat[a]
        ueq = self._u_eq_list[a]
        u0 = ueq[0] + float(v[h]) + d[0] * e0 + d[1] * e1
        u1 = ueq[1] + float(v[h + 1]) + d[2] * e0 + d[3] * e1
        lim = self.voltage_limit
        u0 = lim if u0 > lim else (-lim if u0 < -lim else u0)
        u1 = lim if u1 > lim else (-lim if u1 < -lim else u1)
        k = n + 2 * self.n_points
        v[k] = e0
        v[k + 1] = e1
        v[k + 2] = u0
        v[k + 3] = u1
        v[k + 4] = 1.0
        head = self._head[id(w)]
        np.dot(self._M[a], v, out=head)
        self._v, self._w = w, v
        size = float(np.dot(head, head))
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
            x = bumpless_transfer(self.realisations[i], self._v[si], new_rl, self._v[sj],
                                  self._e, self.u_eq[i], self.u_eq[j])
            self._v[sj] = x
            h = self._n + 2 * j
            self._v[h:h + 2] = new_rl.C @ x


def _bank_dict(bank: Any) -> Mapping[str, Any]:
    """The plain dict behind a :func:`controllers.bankfile.load_bank` result."""
    if isinstance(bank, Mapping):
        return bank
    for attr in ("data", "raw", "as_dict", "to_dict"):
        val = getattr(bank, attr, None)
        if val is not None:
            return val() if callable(val) else val
    raise BankFileError(f"bank: cannot read a bank from {type(bank).__name__}")
