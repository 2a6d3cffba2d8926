"""Selection of the active controller ``I_s`` from the scheduling parameter (pitch).

The paper switches between its local controllers by the value of the scheduling parameter
``rho`` (eq. 13): controller ``i`` is used on the region ``rho^i <= rho < rho^(i+1)``. For
the paper's two points the regions are spelled out in eq. (29): ``I_s = 1`` for
``-60 deg <= theta <= 0 deg`` and ``I_s = 2`` for ``0 < theta <= 60 deg``. Only pitch
matters: yaw plays no part in the dynamics (paper-notes), and eq. (29)'s yaw range is the
whole operating domain (eq. 20).

Region boundaries
    ``L`` equilibrium pitches ``theta^1 < ... < theta^L`` give ``L - 1`` boundaries, one
    midway between each pair of neighbours (each point's controller is used where its
    equilibrium is the nearest). For the paper's points (+-1 rad) this is the single
    boundary at 0 of eq. (29). A pitch exactly on a boundary belongs to the lower region,
    as eq. (29) puts ``theta = 0`` in region 1; outside the outer points the outer
    controllers are kept (eq. 13's first and last regions).

Hysteresis and dwell (the paper is silent; the project's choice)
    With noise on the measurement, a pitch held near a boundary would otherwise flip
    ``I_s`` at the sample rate. Leaving the active region requires crossing its boundary by
    more than ``hysteresis`` (a band of ``2 * hysteresis`` around each boundary in which
    the active controller is kept), and no switch happens within ``dwell`` seconds of the
    previous one, so the switch count over any window ``W`` is at most ``W / dwell + 1``.
    The defaults (``[bank]`` ``hysteresis_deg = 1.0``, ``dwell_s = 0.2``) are justified
    in the project's bank documentation: 1 deg is 11 pitch encoder counts, more than ten
    standard deviations of the encoder's quantisation and well inside the +-57 deg over
    which each local model is valid; 0.2 s (10 periods) is shorter than a pitch reference
    step takes to cross the band and settle, so a real crossing is never delayed by it,
    yet it caps the switch rate at 5 Hz.

This module imports numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["Scheduler", "region_boundaries", "region_of", "select_index"]


def region_boundaries(theta_eq: Sequence[float] | np.ndarray) -> np.ndarray:
    """Boundaries (rad) between the scheduling regions of sorted equilibrium pitches.

    Parameters
    ----------
    theta_eq : sequence of float
        Equilibrium pitches ``theta^i`` of the bank's points, rad, strictly increasing.

    Returns
    -------
    numpy.ndarray
        ``L - 1`` boundaries, the midpoints of neighbouring equilibria (eq. 13); for the
        paper's two points ``[0.0]``, the boundary of eq. (29).

    Raises
    ------
    ValueError
        If the points are empty, not finite or not strictly increasing.

    Examples
    --------
    >>> region_boundaries([-1.0, 1.0]).tolist()
    [0.0]
    """
    pts = np.asarray(theta_eq, dtype=float)
    if pts.ndim != 1 or pts.size == 0:
        raise ValueError(f"theta_eq: expected at least one equilibrium pitch, got {pts.size}")
    if not np.all(np.isfinite(pts)) or np.any(np.diff(pts) <= 0.0):
        raise ValueError(
            f"theta_eq: expected finite, strictly increasing pitches, got {pts.tolist()}"
        )
    return 0.5 * (pts[:-1] + pts[1:])


def region_of(theta: float, boundaries: np.ndarray) -> int:
    """The region (1-based controller index) that contains ``theta``, eq. (13) and (29).

    A pitch equal to a boundary belongs to the lower region (eq. 29: ``theta = 0`` gives
    ``I_s = 1``).

    Examples
    --------
    >>> b = region_boundaries([-1.0, 1.0])
    >>> region_of(-0.3, b), region_of(0.0, b), region_of(0.3, b)
    (1, 1, 2)
    """
    i = 1
    for b in boundaries:
        if theta > b:
            i += 1
        else:
            break
    return i


def select_index(
    i_s: int, theta: float, boundaries: np.ndarray, hysteresis: float
) -> int:
    """The controller index for ``theta`` given the active one, with a hysteresis band.

    The active region ``i_s`` is kept while ``theta`` lies within it widened by
    ``hysteresis`` on each inner side; otherwise the region that contains ``theta``
    (eq. 13/29) is returned. A pure function: the dwell time is applied by
    :class:`Scheduler`.

    Parameters
    ----------
    i_s : int
        Active controller, 1-based.
    theta : float
        Scheduling parameter (measured pitch), rad.
    boundaries : numpy.ndarray
        From :func:`region_boundaries`.
    hysteresis : float
        Half-width of the band around each boundary, rad (0: the plain eq. 13/29).
    """
    n = len(boundaries)
    lo = boundaries[i_s - 2] - hysteresis if i_s >= 2 else -math.inf
    hi = boundaries[i_s - 1] + hysteresis if i_s <= n else math.inf
    if lo < theta <= hi:
        return i_s
    return region_of(theta, boundaries)


class Scheduler:
    """``I_s`` from the measured pitch, with hysteresis and a minimum dwell time.

    Parameters
    ----------
    theta_eq : sequence of float
        Equilibrium pitches of the bank's points, rad, strictly increasing.
    hysteresis : float
        Half-band around each boundary, rad (``hysteresis_deg`` at the config edge).
    dwell_s : float
        Minimum time between two switches, s.

    Attributes
    ----------
    i_s : int
        Active controller, 1-based (eq. 13/29).
    switch_count : int
        Switches since :meth:`reset`.
    """

    def __init__(self, theta_eq: Sequence[float] | np.ndarray, hysteresis: float,
                 dwell_s: float) -> None:
        if not (math.isfinite(hysteresis) and hysteresis >= 0.0):
            raise ValueError(f"hysteresis: expected a finite angle >= 0 rad, got {hysteresis!r}")
        if not (math.isfinite(dwell_s) and dwell_s >= 0.0):
            raise ValueError(f"dwell_s: expected a finite time >= 0 s, got {dwell_s!r}")
        self.boundaries = region_boundaries(theta_eq)
        self.hysteresis = float(hysteresis)
        self.dwell_s = float(dwell_s)
        # each region widened by the hysteresis on its inner sides, as plain floats: the
        # band select_index keeps the active controller in (the tick's common case)
        b = [float(x) for x in self.boundaries]
        self._bands = [(b[i - 2] - self.hysteresis if i >= 2 else -math.inf,
                        b[i - 1] + self.hysteresis if i <= len(b) else math.inf)
                       for i in range(1, len(b) + 2)]
        self.i_s = 1
        self.switch_count = 0
        self._t_switch = -math.inf

    def reset(self, theta: float) -> int:
        """Pick ``I_s`` from ``theta`` alone (no hysteresis, no dwell) and clear the count."""
        self.i_s = region_of(theta, self.boundaries) if math.isfinite(theta) else 1
        self.switch_count = 0
        self._t_switch = -math.inf
        return self.i_s

    def update(self, t_s: float, theta: float) -> bool:
        """Advance to time ``t_s`` with pitch ``theta``; True when ``I_s`` changed.

        A non-finite ``theta`` keeps the active controller.
        """
        lo, hi = self._bands[self.i_s - 1]
        if lo < theta <= hi or not math.isfinite(theta):  # select_index keeps I_s
            return False
        new = select_index(self.i_s, theta, self.boundaries, self.hysteresis)
        if new == self.i_s or t_s - self._t_switch < self.dwell_s:
            return False
        self.i_s = new
        self._t_switch = t_s
        self.switch_count += 1
        return True
