"""Tracking metrics of a run, shared by ``aero-rt report`` and the loop's summary.

Per axis (pitch, yaw), from the tick records (:data:`aero_rt.record.RECORD_DTYPE`):

IAE
    Integral of the absolute tracking error ``|r - y|`` over the run, rad s (left
    rectangles on the record's own time stamps, so skipped periods count for their time).
Overshoot
    For every reference step, the largest excursion of ``y`` beyond the new level in the
    direction of the step, as a percentage of the step size (0 when it never passes the
    level); the run's figure is the largest over its steps.
2 % settling time
    For every reference step, the time from the step until ``y`` enters, for good, the band
    of +-2 % of the step size around the new level (the last sample outside the band before
    the next step: the time of the first sample of the final stretch inside the band);
    ``inf`` when it has not settled when the level ends.
    The run's figure is the largest over its steps.
Recovery time
    After a manual pitch disturbance (the onset of a non-zero ``d_pitch`` in the record,
    i.e. a torque pulse from the simulator), the time until the deviation is back, for
    good, within the settling band of the last reference step on that axis before the
    disturbance (1 deg when there was none); 0 when the disturbance never pushes it out.
    The deviation is ``y - y_0`` against an undisturbed twin run when one is given (the
    report does this on the simulator: same seed, same references, no push; this isolates
    the disturbance from the tracking of later reference steps, and it is measured to the
    end of the run); otherwise it is ``r - y`` up to the next reference step on that axis
    (``inf`` when it is not back by then).

Steps whose level is hit by a disturbance are left out of the overshoot and settling
figures (the recovery time covers them). Radians and seconds inside; degrees only in
:func:`format_summary` and :func:`format_table`.

This module imports numpy only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "AXES",
    "AxisMetrics",
    "SwitchSteps",
    "axis_metrics",
    "disturbance_onsets",
    "format_summary",
    "format_table",
    "overshoot_pct",
    "recovery_time",
    "settling_time",
    "step_changes",
    "summarize",
    "switch_voltage_steps",
]

#: axis name -> (measured field, reference field) in the tick record
AXES: dict[str, tuple[str, str]] = {"pitch": ("theta", "theta_ref"), "yaw": ("psi", "psi_ref")}

#: settling band, fraction of the step size
BAND = 0.02
#: recovery band when no reference step preceded the disturbance, rad (1 deg)
DEFAULT_RECOVERY_BAND = math.radians(1.0)
#: a reference change smaller than this is not a step, rad
_MIN_STEP = 1e-9


@dataclass(frozen=True)
class AxisMetrics:
    """Tracking figures of one axis (SI: rad s, %, s); ``nan`` where there is nothing to
    measure (no step, no disturbance), ``inf`` for never settled / never recovered."""

    iae: float
    overshoot_pct: float
    settling_s: float
    recovery_s: float
    n_steps: int

    def as_dict(self) -> dict[str, float | int]:
        """A plain dict (JSON-friendly)."""
        return asdict(self)


def step_changes(r: np.ndarray) -> np.ndarray:
    """Indices ``k`` where the reference changes between samples ``k - 1`` and ``k``."""
    r = np.asarray(r, dtype=float)
    return np.flatnonzero(np.abs(np.diff(r)) > _MIN_STEP) + 1


def overshoot_pct(y: np.ndarray, r0: float, r1: float) -> float:
    """Overshoot of ``y`` past the new level ``r1`` of a step from ``r0``, % of the step."""
    step = r1 - r0
    if abs(step) <= _MIN_STEP or len(y) == 0:
        return math.nan
    beyond = float(np.max((np.asarray(y) - r1) * math.copysign(1.0, step)))
    return max(0.0, beyond) / abs(step) * 100.0


def settling_time(t: np.ndarray, y: np.ndarray, level: float, band: float) -> float:
    """Time from ``t[0]`` until ``y`` stays within ``level +- band``, s.

    ``inf`` when the last sample is outside the band; 0 when every sample is inside.
    """
    t = np.asarray(t, dtype=float)
    out = np.flatnonzero(np.abs(np.asarray(y, dtype=float) - level) > band)
    if out.size == 0:
        return 0.0
    last = int(out[-1])
    if last == len(t) - 1:
        return math.inf
    return float(t[last + 1] - t[0])


def recovery_time(t: np.ndarray, err: np.ndarray, band: float) -> float:
    """Time from ``t[0]`` until ``|err|`` stays within ``band``, s (see the module doc)."""
    return settling_time(t, err, 0.0, band)


def disturbance_onsets(d_pitch: np.ndarray) -> np.ndarray:
    """Indices where the external pitch torque becomes non-zero (a disturbance begins)."""
    on = np.asarray(d_pitch, dtype=float) != 0.0
    return np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))


def axis_metrics(t: np.ndarray, y: np.ndarray, r: np.ndarray,
                 onsets: Sequence[int] = (), y_undisturbed: np.ndarray | None = None,
                 ) -> AxisMetrics:
    """The figures of the module docstring for one axis.

    Parameters
    ----------
    t, y, r : numpy.ndarray
        Time (s), measurement and reference (rad), one sample per tick.
    onsets : sequence of int
        Sample indices where disturbances begin.
    y_undisturbed : numpy.ndarray, optional
        The same axis in an undisturbed twin run, sample by sample (recovery baseline).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    r = np.asarray(r, dtype=float)
    n = len(t)
    if n < 2:
        return AxisMetrics(math.nan, math.nan, math.nan, math.nan, 0)
    dt = np.diff(t)
    iae = float(np.sum(np.abs(r[:-1] - y[:-1]) * dt))
    steps = step_changes(r)
    bounds = [*steps.tolist(), n]
    onsets = sorted(int(k) for k in onsets)
    overs, settles = [], []
    for a, b in itertools.pairwise(bounds):
        if any(a <= k < b for k in onsets):
            continue
        r0, r1 = float(r[a - 1]), float(r[a])
        overs.append(overshoot_pct(y[a:b], r0, r1))
        settles.append(settling_time(t[a:b], y[a:b], r1, BAND * abs(r1 - r0)))
    recovery = math.nan
    for k in onsets[:1]:
        before = steps[steps <= k]
        if before.size:
            s = int(before[-1])
            band = BAND * abs(float(r[s]) - float(r[s - 1]))
        else:
            band = DEFAULT_RECOVERY_BAND
        if y_undisturbed is not None:
            base = np.asarray(y_undisturbed, dtype=float)[:n]
            recovery = recovery_time(t[k:len(base)], y[k:len(base)] - base[k:], band)
        else:
            after = steps[steps > k]
            end = int(after[0]) if after.size else n
            recovery = recovery_time(t[k:end], r[k:end] - y[k:end], band)
    return AxisMetrics(
        iae=iae,
        overshoot_pct=max(overs) if overs else math.nan,
        settling_s=max(settles) if settles else math.nan,
        recovery_s=recovery,
        n_steps=len(steps),
    )


def summarize(records: np.ndarray, period_s: float | None = None,
              duration_s: float | None = None,
              undisturbed: np.ndarray | None = None) -> dict[str, AxisMetrics]:
    """Per-axis metrics of a run's records.

    Parameters
    ----------
    records : numpy.ndarray
        Tick records (:data:`aero_rt.record.RECORD_DTYPE`), in time order.
    period_s : float, optional
        Unused (the records carry their own time stamps); accepted so that callers can
        pass the loop period.
    duration_s : float, optional
        Only records with ``t_s < duration_s`` count: leaves out the ramp-down ticks that
        follow the run's duration.
    undisturbed : numpy.ndarray, optional
        Records of the same run without the disturbance (recovery baseline).

    Returns
    -------
    dict
        ``{"pitch": AxisMetrics, "yaw": AxisMetrics}``.
    """
    del period_s
    rec = records
    if duration_s is not None:
        rec = rec[rec["t_s"] < duration_s - 1e-9]
    onsets = disturbance_onsets(rec["d_pitch"]).tolist() if len(rec) else []
    if undisturbed is not None and duration_s is not None:
        undisturbed = undisturbed[undisturbed["t_s"] < duration_s - 1e-9]
    return {axis: axis_metrics(rec["t_s"], rec[y], rec[r], onsets,
                               None if undisturbed is None else undisturbed[y])
            for axis, (y, r) in AXES.items()}


@dataclass(frozen=True)
class SwitchSteps:
    """Voltage steps ``max_j |v_j(k) - v_j(k-1)|`` at switching and at other ticks, V."""

    at_switch_v: float
    elsewhere_v: float
    switches: int


def switch_voltage_steps(records: np.ndarray) -> SwitchSteps:
    """Largest voltage step at ticks where ``I_s`` changed and at all other ticks.

    The step of tick ``k`` is the larger of the two motors' ``|v(k) - v(k-1)|`` (applied
    volts); a switching tick is one whose ``i_s`` differs from the previous tick's.
    ``at_switch_v`` is 0 when the run never switches.
    """
    if len(records) < 2:
        return SwitchSteps(0.0, 0.0, 0)
    dv = np.maximum(np.abs(np.diff(records["v_pitch"])), np.abs(np.diff(records["v_yaw"])))
    sw = np.diff(records["i_s"]) != 0
    return SwitchSteps(
        at_switch_v=float(dv[sw].max()) if sw.any() else 0.0,
        elsewhere_v=float(dv[~sw].max()) if (~sw).any() else 0.0,
        switches=int(sw.sum()),
    )


def _fmt(v: float, unit: str = "", digits: int = 2, never: str = "not settled") -> str:
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return never
    return f"{v:.{digits}f}{unit}"


def format_summary(summary: Mapping[str, AxisMetrics]) -> str:
    """One line per axis, degrees at the edge: ``tracking pitch: IAE 12.3 deg s, ...``."""
    lines = []
    for axis, m in summary.items():
        lines.append(
            f"tracking {axis}: IAE {_fmt(math.degrees(m.iae), ' deg s', 1)}, overshoot "
            f"{_fmt(m.overshoot_pct, ' %', 1)}, 2 % settling {_fmt(m.settling_s, ' s')}, "
            f"recovery after disturbance {_fmt(m.recovery_s, ' s', never='not back')} "
            f"({m.n_steps} steps)"
        )
    return "\n".join(lines)


def format_table(rows: Mapping[str, Mapping[str, AxisMetrics]],
                 extra: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """A Markdown table: one row per (variant, axis), degrees at the edge.

    Parameters
    ----------
    rows : mapping
        ``variant name -> summarize(...)``.
    extra : mapping, optional
        ``variant name -> {column: text}``, columns appended on the variant's rows.
    """
    cols = list(next(iter(extra.values())).keys()) if extra else []
    head = ["variant", "axis", "IAE (deg s)", "overshoot (%)", "2 % settling (s)",
            "recovery (s)", *cols]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, summary in rows.items():
        for axis, m in summary.items():
            cells = [name, axis, _fmt(math.degrees(m.iae), "", 1), _fmt(m.overshoot_pct, "", 1),
                     _fmt(m.settling_s), _fmt(m.recovery_s, never="not back")]
            cells += [(extra or {}).get(name, {}).get(c, "") for c in cols]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)
