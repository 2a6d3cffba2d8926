"""Output-error identification of eq. (14) from recorded voltages and angles.

What the data can determine
---------------------------
Eq. (14) (signs as in :mod:`aero_rt.model.plant`) is unchanged when all the torques and the
inertia of one axis are scaled together, so only ratios are identifiable. With
``J_tp = J_p + m l^2`` (pitch inertia) and ``J_y0 = J_y + m l^2`` (yaw inertia at
``theta = 0``)::

    theta'' = a1 V_mp + a2 V_my - a3 cos(theta) - a4 theta' - a5 sin(theta) cos(theta) psi'^2
    psi''   = (b1 V_mp + b2 V_my - b3 psi' + 2 b4 sin(theta) cos(theta) psi' theta')
              / (1 - b4 sin^2(theta))

    a1 = K_pp/J_tp   a2 = K_py/J_tp   a3 = m g l/J_tp   a4 = B_p/J_tp   a5 = m l^2/J_tp
    b1 = K_yp/J_y0   b2 = K_yy/J_y0   b3 = B_y/J_y0     b4 = m l^2/J_y0

(``J_y + m l^2 cos^2 theta = J_y0 (1 - b4 sin^2 theta)``: the theta dependence of the yaw
inertia is what determines ``b4``; ``a5`` is seen only through the pitch centrifugal
term, so it is the weakest.) These nine are :data:`COMBINATIONS`. Since ``m l^2`` is
shared by both axes, one scale is left for the whole model: it is fixed by a stated
assumption, a known ``J_p`` (default: the config's, i.e. Table 1's), ``J_y`` or ``m``
(:func:`physical_plant`). The design does not depend on that choice: eqs. (19) and (22)
depend only on the combinations (``a5`` not at all).

How
---
The record is cut into windows (default 3 s) of clean, consecutive ticks (no fault, no
failed wire transaction, pitch off the end stops), each after a row whose voltages are
known (they act for the input delay into the window). In each window eq. (14) is integrated
by :func:`aero_rt.model.plant.derivatives` with classical RK4 at ``period / substeps`` from the
recorded, held voltages (``v_pitch``/``v_yaw``: what the driver applied, after its clamp,
rounded to the device's motor-voltage resolution, :func:`voltage_step`: 0.024 V on the
qflex2 backends, whose record holds the command before the PWM duty's rounding)
and a fitted initial state ``(theta, psi, theta', psi')``, each sample and each write at
its own instant. On a record paced by the clock (any real-time backend) row ``i`` at grid
time ``t_i`` is sampled at ``t_i + s_i`` and its voltage acts from ``t_i + d + j_i``:
``s_i`` is the tick's wake-up lateness ``late_us`` (the loop reads the device as soon as
it wakes), ``j_i`` when its write was issued, ``late_us + write_us``, each less the
record's median, and ``d`` the input delay below; the simulation takes the model's
angles at each sample, switches the voltage at each write, whatever their order
(:func:`_simulate`). What the record does not hold, and the model takes as constant: the
read transaction's own time from the wake-up to the device's sample, and the write's
from its issue to the device latching it (the qflex2 bridge stamps each sample with its
own clock, but the loop records the grid time). Not the write's return (``late_us +
compute_us``, what records before schema 5 offer, and what the fit then uses): a reply
held up on the way back says nothing of when the device latched the command, and over
the emulator one write that returned 1.6 ms late at a PRBS step (4.6 V pitch, 6.0 V yaw),
moved by the fit to its return, put that record's chi-square of the nine at 67 (9.3 with
that row's write at its usual time). Lockstep records keep the grid (``s_i = j_i = 0``:
their ticks are not paced by the clock). Beside eq. (14): an input delay (sample to
voltage), shared by the records, and a constant pitch encoder offset per record (measured
minus true pitch; gravity sees the absolute pitch): the encoder is zeroed at the rest
angle each time the device is opened, so each record has its own zero (over the
emulator, with 0.05 deg of noise on the reading it is zeroed on, one flight in three is
a count off the others). The residuals (measured
minus simulated angles, in encoder counts) of all windows are minimised together over the
nine combinations, the delay, the offset and the initial states by
``scipy.optimize.least_squares`` (Levenberg-Marquardt, the bounded trust-region method as
a fallback; a forward-difference Jacobian that perturbs the same state component of all
windows at once, since a window's state touches only its own rows). The start is the
config's plant or an equation-error least-squares fit on Savitzky-Golay derivatives
(linear in the combinations), whichever simulates closer, with the initial states fitted
first. A first pass weighs both channels in counts; a second pass weighs each by its
residual RMS, after which the covariance ``s^2 (J^T J)^-1`` at the optimum gives the
standard errors (``s^2``: the weighted residual variance; the nuisance parameters are
included in the inverse). That is the covariance for white measurement errors, and on the
lockstep sim it is calibrated at the emulated panel's 2048 / 4096 counts as at 4096 / 8192
(0.05 deg noise, 24 flights each: mean chi-square of the nine 9.35 and 9.08, 9 expected);
the true errors (measured minus true angle) are white at both (autocorrelation within
+-0.013 at lags 1-10): the coarse encoder's weak dither does not correlate them. No
sandwich: a Newey-West (HAC) covariance, measured on the same flights, narrowed the
intervals (mean chi-square 11.6 with a 10-sample bandwidth, 18.2 with 50), because it sees
the fitted residuals, which each window's fitted initial state leaves negatively
autocorrelated (-0.008 on average over lags 1-50). Over the emulator three faults made
them optimistic, all mended: the duty rounding (an input error, now modelled), the
emulator's panel rounding every angle twice (at ``[sim]``'s counts, then at its own), and
each write placed at its return (``compute_us``) rather than its issue (``write_us``).
Since, 36 emulator flights with distinct seeds give a mean chi-square of 9.71 and 300
of 324 intervals holding the truth (``python -m benchmarks.identify_coverage``;
docs/identify.md).

Validation on a held-out record refits only the windows' initial states and the record's
pitch encoder offset (its own zero), the combinations and the delay held, and reports the
residual RMS in counts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aero_rt.model.config import MAX_COUNTS_PER_REV, MAX_RUN_S, MIN_COUNTS_PER_REV
from aero_rt.model.plant import PlantParams, derivatives
from aero_rt.runtime.errors import AeroRtError

__all__ = [
    "COMBINATIONS",
    "REQUIRED_COLUMNS",
    "FitResult",
    "IdentError",
    "IdentRecord",
    "Window",
    "combinations_of",
    "fit",
    "load_record",
    "make_windows",
    "physical_plant",
    "plant_from_combinations",
    "plant_toml",
    "validate",
    "voltage_step",
]

#: the identifiable combinations of eq. (14), in the order of the parameter vector
COMBINATIONS: tuple[str, ...] = (
    "Kpp/Jtp", "Kpy/Jtp", "mgl/Jtp", "Bp/Jtp", "ml2/Jtp",
    "Kyp/Jy0", "Kyy/Jy0", "By/Jy0", "ml2/Jy0",
)

#: columns a record must have (any backend's ``aero-rt run`` record has them)
REQUIRED_COLUMNS: tuple[str, ...] = ("t_s", "theta", "psi", "v_pitch", "v_yaw")

#: a channel whose voltage varies less than this (standard deviation, V) is not excited
_MIN_EXCITATION_V = 0.05
#: rows with the pitch within this of the end stops are not used (contact is not modelled)
_STOP_MARGIN_RAD = math.radians(2.0)
#: a write's timing is taken from the record within +-this fraction of the period (so
#: every voltage takes effect at least 0.1 period after its predecessor, in order); a row
#: further off has a voltage whose timing is not known, like a failed write
_MAX_JITTER = 0.45


class IdentError(AeroRtError):
    """A record or request the identification cannot use (one-line message)."""


@dataclass
class IdentRecord:
    """The columns of one record the fit uses (SI), and where they came from."""

    path: str
    t: np.ndarray
    tick: np.ndarray
    theta: np.ndarray
    psi: np.ndarray
    v: np.ndarray  # (n, 2)
    ok: np.ndarray  # bool, rows fit to use
    counts_per_rev: tuple[int, int]
    counts_source: str
    period_s: float
    sidecar: dict[str, Any] | None = None
    #: per row, when its write was issued after the tick's deadline (``late_us +
    #: write_us``; before schema 5 its return, ``late_us + compute_us``) minus the
    #: record's median (s): how much later (or earlier) than usual its voltage took
    #: effect; zero when the ticks are not paced by the clock (lockstep) or the columns
    #: are missing
    write_jitter: np.ndarray | None = None
    #: per row, whether its voltages and when they took effect are known: not a write the
    #: device did not acknowledge (``nan``), nor one more than a quarter period off the
    #: record's usual timing
    v_known: np.ndarray | None = None
    #: the device's motor-voltage resolution, V (0: continuous): :attr:`v` holds the
    #: recorded command rounded to it, the voltage the device applied (:func:`voltage_step`)
    v_step: float = 0.0
    v_step_source: str = "as recorded"
    #: per row, when its sample was taken after its grid time ``t``, less the record's
    #: median (s): the tick's wake-up lateness ``late_us`` (it reads the device at once on
    #: waking), so that each sample is simulated at its own instant; zero on lockstep
    #: records (their ticks are not paced by the clock) or when the columns are missing.
    #: The read transaction's own time is taken as constant (the record does not hold it)
    sample_jitter: np.ndarray | None = None

    @property
    def quanta(self) -> tuple[float, float]:
        """Encoder resolution per channel, rad."""
        return (2.0 * math.pi / self.counts_per_rev[0], 2.0 * math.pi / self.counts_per_rev[1])


@dataclass(frozen=True)
class Window:
    """Rows ``start .. start + n - 1`` of a record, consecutive ticks, all usable."""

    record: int
    start: int
    n: int


def _detect_counts(x: np.ndarray) -> int | None:
    """Counts per revolution if every angle is a whole number of one quantum, else None."""
    d = np.abs(np.diff(x))
    d = d[d > 1e-9]
    if len(d) < 10:
        return None
    q = float(np.min(d))
    cpr = round(2.0 * math.pi / q)
    if not MIN_COUNTS_PER_REV <= cpr <= MAX_COUNTS_PER_REV:
        return None
    qq = 2.0 * math.pi / cpr
    if np.max(np.abs(x / qq - np.round(x / qq))) < 1e-3:
        return int(cpr)
    return None


def voltage_step(driver_url: str | None) -> float:
    """The motor-voltage resolution (V) of the backend a driver URL names; 0 when continuous
    or not known.

    The ``qflex2`` backends (``qflex2-serial://``, ``qflex2-hid://``: the AERO's own
    board, and the emulator behind them) send the PWM duty ``round(V * 625 / 15)``
    (:func:`aero_rt.drivers.qflex2_frame.volts_to_duty`), so the amplifier applies the command
    rounded to 15/625 = 0.024 V, while the record holds the command itself (after the
    clamp). Measured over the emulator: that rounding alone, an input error of up to
    +-0.012 V a tick, put the 9-combination chi-square of the fit at 16 on average instead
    of 9 (the three-seed emulator experiment, docs/identify.md).
    """
    if driver_url is None:
        return 0.0
    scheme = driver_url.split("://", 1)[0]
    if scheme.startswith("qflex2"):
        from aero_rt.drivers.qflex2_frame import DUTY_PER_VOLT

        return 1.0 / DUTY_PER_VOLT
    return 0.0


def load_record(path: str | Path, cfg: Any, *, counts_per_rev: tuple[int, int] | None = None,
                window_s: float = 3.0, v_step: float | None = None) -> IdentRecord:
    """Read and check a record for identification.

    Any backend's CSV record (``aero-rt run --record``, ``aero-rt identify --fly``) works;
    only :data:`REQUIRED_COLUMNS` are needed (``tick``, ``fault``, ``wire_errors`` are
    used when present). The encoder resolution is detected from the angles (every value a
    whole number of counts), else taken from ``counts_per_rev``, else from the config's
    ``[sim]`` counts. The voltages are rounded to the device's resolution ``v_step`` (V;
    default: :func:`voltage_step` of the sidecar's driver URL, 0 without a sidecar), the
    voltage it applied.

    Raises
    ------
    IdentError
        one line naming what is missing: the file, a column, usable data (too short),
        excitation, or unsaturated voltages.
    aero_rt.runtime.errors.RecordError
        a file that is not UTF-8 CSV (:func:`aero_rt.runtime.csvfiles.read_rows`).
    """
    from aero_rt.analysis.excitation import read_sidecar
    from aero_rt.runtime.csvfiles import read_rows

    p = Path(path)
    where = f"record {p}"
    if not p.exists():
        raise IdentError(f"{where}: not found; expected a CSV record from `aero-rt run "
                         "--record` or `aero-rt identify --fly`")
    header, rows, _lines = read_rows(p, "record")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise IdentError(f"{where}: missing column(s) {', '.join(missing)}; expected a tick "
                         f"record with {', '.join(REQUIRED_COLUMNS)}")
    col = {name: j for j, name in enumerate(header)}
    try:
        data = np.array([[float(r[col[c]]) for c in header] for r in rows], dtype=float)
    except (ValueError, IndexError):
        raise IdentError(f"{where}: expected numbers in every row of every column") from None
    if data.ndim != 2 or len(data) == 0:
        raise IdentError(f"{where}: no data rows; expected a tick record")

    def c(name: str) -> np.ndarray:
        return data[:, col[name]]

    for name, top in (("t_s", 2.0 * MAX_RUN_S), ("tick", 2.0**53)):
        x = c(name) if name in col else np.zeros(1)
        bad = np.flatnonzero(~((x >= 0.0) & (x <= top)))  # nan too
        if bad.size:
            raise IdentError(f"{where}: line {bad[0] + 2}, column {name}: expected a number "
                             f"from 0 to {top:g} in every row, got {float(x[bad[0]])!r}")
    period = float(cfg.period_s)
    t = c("t_s")
    tick = c("tick").astype(np.int64) if "tick" in col else np.round(t / period).astype(np.int64)
    theta, psi = c("theta"), c("psi")
    v = np.column_stack([c("v_pitch"), c("v_yaw")])
    ok = np.all(np.isfinite(data[:, [col[n] for n in REQUIRED_COLUMNS]]), axis=1)
    if "fault" in col:
        ok &= c("fault") == 0
    if "wire_errors" in col:  # a failed transaction: the measurement may be stale
        we = c("wire_errors")
        ok &= np.concatenate([[True], np.diff(we) == 0])
    stop = math.radians(cfg.sim.pitch_limit_deg)
    ok &= np.abs(theta) < stop - _STOP_MARGIN_RAD
    jitter = np.zeros(len(t))
    sample = np.zeros(len(t))
    known = np.all(np.isfinite(v), axis=1)
    if "late_us" in col and "compute_us" in col and "period_us" in col:
        per = c("period_us")[1:]
        if len(per) and abs(float(np.median(per)) * 1e-6 - period) < 0.1 * period:
            # paced by the clock: the tick woke late_us after its deadline and read the
            # device then (its sample), and issued its write late_us + write_us after it
            # (records before schema 5: the write's return, late_us + compute_us)
            w = (c("late_us") + c("write_us" if "write_us" in col else "compute_us")) * 1e-6
            jitter = w - float(np.median(w[np.isfinite(w)])) if np.any(np.isfinite(w)) else w
            known &= np.abs(jitter) <= _MAX_JITTER * period  # nan: not known either
            jitter = np.where(known, jitter, 0.0)
            # (a nan lateness is a nan write time: that row is not known, not used)
            s = c("late_us") * 1e-6
            fin = np.isfinite(s)
            if np.any(fin):
                sample = np.where(fin & known, s - float(np.median(s[fin])), 0.0)
    ok &= known
    # counts per revolution
    if counts_per_rev is not None:
        cpr, source = counts_per_rev, "given"
    else:
        dp, dy = _detect_counts(theta[ok]), _detect_counts(psi[ok])
        if dp and dy:
            cpr, source = (dp, dy), "detected from the record"
        else:
            cpr = (int(cfg.sim.pitch_counts_per_rev), int(cfg.sim.yaw_counts_per_rev))
            source = "config [sim] (not detectable from the record)"
    sidecar = read_sidecar(p)
    if v_step is not None:
        step, step_source = float(v_step), "given"
    else:
        got = sidecar.get("driver") if sidecar else None
        url = got if isinstance(got, str) else None
        step = voltage_step(url)
        step_source = (f"the resolution of {url.split('://', 1)[0]}:// (the sidecar's driver)"
                       if url and step else "as recorded")
    if not (math.isfinite(step) and step >= 0.0):
        raise IdentError(f"{where}: voltage step {step!r}: expected a number >= 0 V")
    if step > 0.0:
        v = np.round(v / step) * step  # half to even, as volts_to_duty's round()
    rec = IdentRecord(str(p), t, tick, theta, psi, v, ok, cpr, source, period, sidecar,
                      jitter, known, step, step_source, sample)
    _check_usable(rec, cfg, window_s)
    return rec


def _check_usable(rec: IdentRecord, cfg: Any, window_s: float) -> None:
    where = f"record {rec.path}"
    n_win = max(2, round(window_s / rec.period_s))
    usable = rec.ok
    if len(make_windows([rec], window_s)) == 0:
        longest = _longest_run(rec)
        raise IdentError(
            f"{where}: too short: {longest * rec.period_s:.2f} s of consecutive usable ticks "
            f"(no fault or wire error, voltages known and on time, pitch off the end stops); "
            f"expected at least one {n_win * rec.period_s:g} s window (--window-s)")
    lim = float(cfg.bank.voltage_limit)
    v = rec.v[usable]
    sat = np.abs(v) >= lim - 1e-6
    if np.all(sat[:, 0]) or np.all(sat[:, 1]):
        which = "v_pitch" if np.all(sat[:, 0]) else "v_yaw"
        raise IdentError(f"{where}: {which} saturated throughout (at +-{lim:g} V); expected "
                         "voltages inside the limits")
    std = np.std(v, axis=0)
    for j, name in enumerate(("v_pitch", "v_yaw")):
        if std[j] < _MIN_EXCITATION_V:
            raise IdentError(
                f"{where}: no excitation: {name} varies by {std[j]:.3f} V (standard "
                f"deviation); expected >= {_MIN_EXCITATION_V:g} V (fly `aero-rt identify --fly`)")
    moving = (np.ptp(rec.theta[usable]), np.ptp(rec.psi[usable]))
    for j, name in enumerate(("theta", "psi")):
        if moving[j] < 2.0 * rec.quanta[j]:
            raise IdentError(f"{where}: no excitation: {name} never moves; expected motion on "
                             "both axes")


def _longest_run(rec: IdentRecord) -> int:
    best = run = 0
    prev = None
    for i in range(len(rec.t)):
        if rec.ok[i] and (prev is not None and rec.tick[i] - rec.tick[prev] == 1 and
                          rec.ok[prev]):
            run += 1
        else:
            run = 1 if rec.ok[i] else 0
        best = max(best, run)
        prev = i
    return best


def make_windows(records: Sequence[IdentRecord], window_s: float,
                 max_windows: int | None = None) -> list[Window]:
    """Tile each record's runs of consecutive usable ticks into windows of ``window_s``.

    A window also needs the voltage acting just before its first sample: with an input
    delay ``d > 0`` the previous row's voltage acts for the first ``d`` seconds
    (:func:`_simulate`). So a window starts only after a row at the previous tick whose
    voltages are known (:attr:`IdentRecord.v_known`): not at a record's first row, after a
    gap in the ticks, after a write the device did not acknowledge (``nan`` voltages, a
    failed wire transaction) or one far off the record's usual timing.

    With ``max_windows``, that many windows spread evenly over all of them.
    """
    out: list[Window] = []
    for k, rec in enumerate(records):
        n = max(2, round(window_s / rec.period_s))
        step = np.concatenate([[False], np.diff(rec.tick) == 1])
        good = rec.ok & step
        # the row before is at the previous tick and its voltages are known
        known = rec.v_known if rec.v_known is not None else np.all(np.isfinite(rec.v), axis=1)
        known_before = step & np.concatenate([[False], known[:-1]])
        i, N = 0, len(rec.t)
        while i < N:
            if not (rec.ok[i] and known_before[i]):
                i += 1
                continue
            j = i + 1
            while j < N and good[j]:
                j += 1
            for s in range(i, j - n + 1, n):
                out.append(Window(k, s, n))
            i = j
    if max_windows is not None and len(out) > max_windows:
        pick = np.unique(np.round(np.linspace(0, len(out) - 1, max_windows)).astype(int))
        out = [out[i] for i in pick]
    return out


# --------------------------------------------------------------------------- the model


def plant_from_combinations(c: np.ndarray, g: float = 9.81, scale: float = 1.0) -> PlantParams:
    """A :class:`PlantParams` whose eq. (14) has exactly the combinations ``c``.

    ``scale`` is ``J_tp = J_p + m l^2`` (kg m^2); everything else follows:
    ``m l^2 = a5 J_tp``, ``J_p = J_tp - m l^2``, ``m l = a3 J_tp / g``, ``l = m l^2 / m l``,
    ``J_y0 = m l^2 / b4``, ``J_y = J_y0 - m l^2``, and each torque coefficient is its
    combination times its axis's inertia.
    """
    a1, a2, a3, a4, a5, b1, b2, b3, b4 = (float(x) for x in c)
    Jtp = float(scale)
    ml2 = a5 * Jtp
    ml = a3 * Jtp / g
    length = ml2 / ml
    Jy0 = ml2 / b4
    return PlantParams(
        Jp=Jtp - ml2, Jy=Jy0 - ml2, Bp=a4 * Jtp, By=b3 * Jy0, Kpp=a1 * Jtp, Kyy=b2 * Jy0,
        Kpy=a2 * Jtp, Kyp=b1 * Jy0, m=ml / length, l=length, g=g,
    )


def combinations_of(p: PlantParams) -> np.ndarray:
    """The nine identifiable combinations (:data:`COMBINATIONS`) of a plant."""
    ml2 = p.m * p.l * p.l
    Jtp = p.Jp + ml2
    Jy0 = p.Jy + ml2
    return np.array([p.Kpp / Jtp, p.Kpy / Jtp, p.m * p.g * p.l / Jtp, p.Bp / Jtp, ml2 / Jtp,
                     p.Kyp / Jy0, p.Kyy / Jy0, p.By / Jy0, ml2 / Jy0])


def _rk4(p: PlantParams, state: list[float], vp: float, vy: float, h: float, n: int) -> bool:
    """``n`` classical RK4 steps of ``h`` on eq. (14) (:func:`aero_rt.model.plant.derivatives`),
    voltages held; updates ``state`` in place; False when the solution diverged."""
    try:
        _steps(p, state, vp, vy, h, n)
    except (ValueError, OverflowError):  # a wild trial step: sin(inf)
        return False
    th, thd, psd = state[0], state[2], state[3]
    return abs(th) < 10.0 and abs(thd) < 1e3 and abs(psd) < 1e3


def _steps(p: PlantParams, state: list[float], vp: float, vy: float, h: float, n: int) -> None:
    """The RK4 steps of :func:`_rk4` (eq. 14), stopping early once the pitch runs away."""
    th, psi, thd, psd = state
    hh, h6 = 0.5 * h, h / 6.0
    f = derivatives
    for _ in range(n):
        a1, b1 = f(th, thd, psd, vp, vy, p)
        thd2 = thd + hh * a1
        psd2 = psd + hh * b1
        a2, b2 = f(th + hh * thd, thd2, psd2, vp, vy, p)
        thd3 = thd + hh * a2
        psd3 = psd + hh * b2
        a3, b3 = f(th + hh * thd2, thd3, psd3, vp, vy, p)
        thd4 = thd + h * a3
        psd4 = psd + h * b3
        a4, b4 = f(th + h * thd3, thd4, psd4, vp, vy, p)
        th += h6 * (thd + 2.0 * (thd2 + thd3) + thd4)
        psi += h6 * (psd + 2.0 * (psd2 + psd3) + psd4)
        thd += h6 * (a1 + 2.0 * (a2 + a3) + a4)
        psd += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        if not abs(th) < 10.0:
            break
    state[:] = th, psi, thd, psd


def _simulate(p: PlantParams, x0: Sequence[float], v: np.ndarray, T: float,
              substeps: int, delay: float | np.ndarray = 0.0,
              sample: np.ndarray | None = None) -> np.ndarray:
    """Angles at every row of a window: RK4 on eq. (14) (:func:`aero_rt.model.plant.derivatives`).

    ``v`` holds the voltages of rows ``-1 .. n-1`` (``n + 1`` rows: the row before the
    window and the window's own). Row ``j`` is sampled at ``t_j + sample_j`` (``sample``:
    one offset per row of the window, :attr:`IdentRecord.sample_jitter`; None: on the
    grid, ``t_j = j T``), and its voltage acts from ``t_j + delay_j`` to ``t_j+1 +
    delay_j+1``: ``delay`` is one number (``|delay| < T/2``; 0: from the row's grid time
    on, the zero-order hold of the loop) or one per row of ``v`` (``|delay_j| < 0.95 T``,
    the input delay plus the row's write timing, :attr:`IdentRecord.write_jitter`), so
    that the writes come in order; row ``-1``'s voltage acts before row 0's. From each
    sample to the next the voltage switches wherever a write takes effect in between;
    each part is integrated in ``substeps`` steps per period (one for a part shorter
    than a step). Returns ``(n, 2)`` ``(theta, psi)`` at the samples, row 0 the initial
    state's (the state at row 0's sample).
    """
    n = len(v) - 1
    out = np.empty((n, 2))
    state = [float(x) for x in x0]
    out[0, 0], out[0, 1] = state[0], state[1]
    vl = v.tolist()
    d = (np.broadcast_to(np.asarray(delay, dtype=float), (n + 1,))).tolist()
    s = [0.0] * n if sample is None else np.asarray(sample, dtype=float).tolist()
    h = T / substeps
    k = 0  # the row of v whose voltage acts at the current sample
    for i in range(n - 1):
        # period i, from sample i (row i, index i + 1 of v) to sample i + 1, in time since
        # sample i: index j of v (row j - 1) takes effect at (j - 1 - i) T + d[j] - s[i].
        # (On the grid, s = 0: row i's voltage from d[i + 1], after the sample if positive,
        # row i + 1's from T + d[i + 2] when that is before the next sample.)
        si = s[i]
        end = T + s[i + 1] - si
        while k < n and (k - i) * T + d[k + 1] - si <= 0.0:
            k += 1
        parts = []
        t = 0.0
        while k < n:
            b = (k - i) * T + d[k + 1] - si
            if not b < end:
                break
            parts.append((b - t, k))
            t, k = b, k + 1
        parts.append((end - t, k))
        ok = True
        for length, j in parts:
            if length <= 1e-12:
                continue
            m = max(1, round(length / h))
            vp, vy = vl[j]
            ok = _rk4(p, state, vp, vy, length / m, m)
            if not ok:
                break
        if not ok:
            out[i + 1:] = 1e3  # diverged: a large, finite residual
            return out
        out[i + 1, 0], out[i + 1, 1] = state[0], state[1]
    return out


def _savgol(x: np.ndarray, T: float, deriv: int) -> np.ndarray:
    from scipy.signal import savgol_filter

    w = min(len(x) - (1 - len(x) % 2), 11)
    if w < 5:
        return np.gradient(x, T) if deriv == 1 else np.gradient(np.gradient(x, T), T)
    return np.asarray(savgol_filter(x, w, 3, deriv=deriv, delta=T))


def _initial_state(rec: IdentRecord, w: Window) -> np.ndarray:
    sl = slice(w.start, w.start + w.n)
    T = rec.period_s
    thd = _savgol(rec.theta[sl], T, 1)
    psd = _savgol(rec.psi[sl], T, 1)
    return np.array([rec.theta[w.start], rec.psi[w.start], thd[0], psd[0]])


def _equation_error(records: Sequence[IdentRecord], windows: Sequence[Window]) -> np.ndarray | None:
    """Linear least squares of eq. (14) on smoothed derivatives (the fit's start), or None."""
    Ap, yp, Ay, yy = [], [], [], []
    for w in windows:
        rec = records[w.record]
        sl = slice(w.start, w.start + w.n)
        T = rec.period_s
        th = rec.theta[sl]
        thd, thdd = _savgol(th, T, 1), _savgol(th, T, 2)
        psd, psdd = _savgol(rec.psi[sl], T, 1), _savgol(rec.psi[sl], T, 2)
        # the voltage of row i acts over [t_i, t_i+1]: at sample i the mean of rows i-1, i
        v = rec.v[sl].copy()
        v[1:] = 0.5 * (v[1:] + v[:-1])
        s, c = np.sin(th), np.cos(th)
        e = slice(3, -3)  # the filter's edges are poor
        Ap.append(np.column_stack([v[:, 0], v[:, 1], -c, -thd, -s * c * psd**2])[e])
        yp.append(thdd[e])
        Ay.append(np.column_stack([v[:, 0], v[:, 1], -psd,
                                   s * s * psdd + 2.0 * s * c * psd * thd])[e])
        yy.append(psdd[e])
    try:
        a = np.linalg.lstsq(np.vstack(Ap), np.concatenate(yp), rcond=None)[0]
        b = np.linalg.lstsq(np.vstack(Ay), np.concatenate(yy), rcond=None)[0]
    except np.linalg.LinAlgError:
        return None
    x = np.concatenate([a, b])
    lo, hi = _bounds()
    if not (np.all(np.isfinite(x)) and np.all(x > lo) and np.all(x < hi)):
        return None
    return x


def _bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([1e-6, 1e-9, 1e-6, 1e-6, 1e-4, 1e-9, 1e-6, 1e-6, 1e-4])
    hi = np.array([np.inf, np.inf, np.inf, np.inf, 0.999, np.inf, np.inf, np.inf, 0.999])
    return lo, hi


# --------------------------------------------------------------------------- the fit


@dataclass
class WindowResidual:
    """Residual RMS of one window, encoder counts."""

    record: str
    t0_s: float
    t1_s: float
    pitch_counts: float
    yaw_counts: float


@dataclass
class FitResult:
    """What the fit determined (see the module docstring)."""

    names: tuple[str, ...]
    values: np.ndarray
    stderr: np.ndarray
    cov: np.ndarray
    windows: list[WindowResidual]
    records: list[str]
    start: str
    sigma_counts: tuple[float, float]
    nfev: int
    seconds: float
    excitations: list[dict[str, Any] | None] = field(default_factory=list)
    counts: list[tuple[tuple[int, int], str]] = field(default_factory=list)
    delay_s: float = 0.0
    delay_stderr_s: float = 0.0
    #: the pitch encoder offset of each record (rad, measured minus true pitch), in order
    pitch_offsets: tuple[float, ...] = ()
    pitch_offset_stderrs: tuple[float, ...] = ()

    @property
    def rel_stderr(self) -> np.ndarray:
        return self.stderr / np.abs(self.values)

    def rms_counts(self) -> tuple[float, float]:
        """Overall residual RMS per channel (counts), over all windows."""
        p = np.sqrt(np.mean([w.pitch_counts**2 for w in self.windows]))
        y = np.sqrt(np.mean([w.yaw_counts**2 for w in self.windows]))
        return float(p), float(y)


class _Problem:
    """Residuals of all windows for a parameter vector ``[combinations, x0 per window]``."""

    def __init__(self, records: Sequence[IdentRecord], windows: Sequence[Window], g: float,
                 substeps: int, glob0: np.ndarray, free: np.ndarray) -> None:
        self.records = records
        self.windows = windows
        self.g = g
        self.substeps = substeps
        # the global parameters [combinations, delay, a pitch offset per record]: the
        # values of those held (glob0) and which are fitted (free), ahead of the windows'
        # initial states
        self.glob0 = np.asarray(glob0, dtype=float)
        self.free = np.asarray(free, dtype=bool)
        self.weights = np.ones(2)
        self.np = int(self.free.sum())
        offs = [0]
        for w in windows:
            offs.append(offs[-1] + 2 * w.n)
        self.offsets = offs
        self.m = offs[-1]
        self.nfev = 0

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global parameters ``[9 combinations, delay_s, pitch offset of each record]`` and
        the states."""
        glob = self.glob0.copy()
        glob[self.free] = x[: self.np]
        return glob, x[self.np:].reshape(-1, 4)

    def sim(self, x: np.ndarray) -> list[np.ndarray]:
        glob, x0 = self.split(x)
        p = plant_from_combinations(glob[:9], self.g)
        delay = float(glob[9])
        out = []
        for w, s in zip(self.windows, x0, strict=True):
            rec = self.records[w.record]
            v = rec.v[w.start - 1: w.start + w.n]  # known before the window (make_windows)
            dj: float | np.ndarray = delay
            if rec.write_jitter is not None:
                dj = delay + rec.write_jitter[w.start - 1: w.start + w.n]
            sj = None
            if rec.sample_jitter is not None:
                sj = rec.sample_jitter[w.start: w.start + w.n]
            out.append(_simulate(p, s, v, rec.period_s, self.substeps, dj, sj))
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Measured minus simulated angles, counts, weighted per channel."""
        self.nfev += 1
        r = np.empty(self.m)
        off = self.split(x)[0][10:]
        for k, (w, y) in enumerate(zip(self.windows, self.sim(x), strict=True)):
            rec = self.records[w.record]
            qp, qy = rec.quanta
            sl = slice(w.start, w.start + w.n)
            o = self.offsets[k]
            r[o: o + w.n] = (rec.theta[sl] - off[w.record] - y[:, 0]) / (qp * self.weights[0])
            r[o + w.n: o + 2 * w.n] = (rec.psi[sl] - y[:, 1]) / (qy * self.weights[1])
        return r

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Forward-difference Jacobian, dense; a window's initial state touches only its own
        rows, so the four state components of all windows are perturbed together."""
        r0 = self.residuals(x)
        n = len(x)
        J = np.zeros((self.m, n))
        for j in range(self.np):
            h = 1e-7 * max(abs(x[j]), 1e-6) if j < 9 else 1e-6
            xx = x.copy()
            xx[j] += h
            J[:, j] = (self.residuals(xx) - r0) / h
        nw = len(self.windows)
        for c in range(4):
            cols = self.np + 4 * np.arange(nw) + c
            h = 1e-7 * np.maximum(np.abs(x[cols]), 1e-2)
            xx = x.copy()
            xx[cols] += h
            d = self.residuals(xx) - r0
            for k in range(nw):
                sl = slice(self.offsets[k], self.offsets[k + 1])
                J[sl, cols[k]] = d[sl] / h[k]
        return J

    def per_window(self, x: np.ndarray) -> list[WindowResidual]:
        out = []
        off = self.split(x)[0][10:]
        for w, y in zip(self.windows, self.sim(x), strict=True):
            rec = self.records[w.record]
            qp, qy = rec.quanta
            sl = slice(w.start, w.start + w.n)
            out.append(WindowResidual(
                rec.path, float(rec.t[w.start]), float(rec.t[w.start + w.n - 1]),
                float(np.sqrt(np.mean(((rec.theta[sl] - off[w.record] - y[:, 0]) / qp)
                                      ** 2))),
                float(np.sqrt(np.mean(((rec.psi[sl] - y[:, 1]) / qy) ** 2)))))
        return out


def _solve(prob: _Problem, x: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           progress: Callable[[str], None] | None, label: str) -> Any:
    from scipy.optimize import least_squares

    t0 = time.monotonic()
    last = [t0]
    best = [math.inf]
    fun = prob.residuals

    def watched(z: np.ndarray) -> np.ndarray:
        r = fun(z)
        cost = 0.5 * float(r @ r)
        best[0] = min(best[0], cost)
        now = time.monotonic()
        if progress is not None and now - last[0] > 2.0:
            last[0] = now
            progress(f"{label}: {prob.nfev} simulations, cost {best[0]:.6g}, "
                     f"{now - t0:.0f} s")
        return r

    x = np.clip(x, lo, hi)
    # Levenberg-Marquardt converges in a few iterations from a start this close; should it
    # leave the physical region (0 < m l^2 / J < 1, positive gains), the bounded trust
    # region method takes over from where it ended
    sol = least_squares(watched, x, jac=prob.jacobian, x_scale="jac", method="lm",
                        xtol=1e-8, ftol=1e-9, gtol=1e-9, max_nfev=100)
    if np.all(np.isfinite(sol.x)) and np.all(sol.x >= lo) and np.all(sol.x <= hi):
        return sol
    return least_squares(watched, np.clip(sol.x, lo, hi), jac=prob.jacobian, bounds=(lo, hi),
                         x_scale="jac", method="trf", tr_solver="exact", xtol=1e-8,
                         ftol=1e-9, gtol=1e-9, max_nfev=100)


def fit(records: Sequence[IdentRecord], cfg: Any, *, window_s: float = 3.0,
        max_windows: int | None = None, substeps: int = 2, fit_delay: bool = True,
        fit_offset: bool = True, progress: Callable[[str], None] | None = None) -> FitResult:
    """Fit the nine combinations of eq. (14) to ``records`` (see the module docstring).

    Parameters
    ----------
    records : sequence of IdentRecord
        From :func:`load_record`.
    cfg : aero_rt.model.config.Config
        ``plant.g`` and the fallback start (``[plant]``).
    window_s : float
        Window length, s.
    max_windows : int, optional
        Use at most this many windows, spread evenly (faster, less precise).
    substeps : int
        RK4 steps per loop period.
    fit_delay : bool
        Also fit an input delay ``delay_s`` (``|delay| < T / 2``): the time from a row's
        sample to its voltage acting (a wire round trip, an amplifier). 0 on the lockstep
        sim; about 0.1 ms through the emulator's pseudo-terminal.
    fit_offset : bool
        Also fit a constant pitch encoder offset per record, ``pitch_offsets`` (measured
        minus true pitch, rad): the encoder is zeroed at the rest angle each time the
        device is opened, which on a rig is known only to within the stop's tolerance and
        the reading's noise (the emulator's preset rounds it to a count), and gravity,
        ``m g l cos(theta)``, sees the absolute pitch.
    progress : callable, optional
        Receives one line at a time (per window and while the optimiser runs).

    Raises
    ------
    IdentError
        when no window is usable or the data do not determine the combinations.
    """
    t_start = time.monotonic()
    windows = make_windows(records, window_s, max_windows)
    if not windows:
        raise IdentError("no usable window in the records; expected runs of consecutive "
                         f"clean ticks of at least {window_s:g} s")
    say = progress or (lambda _s: None)
    say(f"{len(windows)} windows of {window_s:g} s from {len(records)} record(s)")
    g = float(cfg.plant.g)
    states = [_initial_state(records[w.record], w) for w in windows]
    # a record's offset is fitted where it has a window (max_windows may leave one out)
    seen = {w.record for w in windows}
    offsets_free = [fit_offset and r in seen for r in range(len(records))]
    free = np.array([True] * 9 + [fit_delay, *offsets_free])
    nglob = len(free)
    prob = _Problem(records, windows, g, substeps, np.zeros(nglob), free)
    extra0 = [0.0] * int(free[9:].sum())
    # the start: the config's plant, or the equation-error fit when that simulates closer
    starts = [(combinations_of(cfg.plant), "the config's [plant]")]
    ee = _equation_error(records, windows)
    if ee is not None:
        starts.append((ee, "equation-error least squares"))
    costs = [float(np.sum(prob.residuals(np.concatenate([c, extra0, *states])) ** 2))
             for c, _ in starts]
    start, how = starts[int(np.argmin(costs))]
    say(f"start: {how}")
    # the windows' initial states first, the combinations held (4 simulations a step)
    pre = _Problem(records, windows, g, substeps,
                   np.concatenate([start, np.zeros(nglob - 9)]), np.zeros(nglob, dtype=bool))
    from scipy.optimize import least_squares

    sol0 = least_squares(pre.residuals, np.concatenate(states), jac=pre.jacobian,
                         method="trf", tr_solver="exact", x_scale="jac", xtol=1e-6,
                         ftol=1e-6, max_nfev=30)
    say(f"initial states: {sol0.nfev} evaluations")
    x0 = np.concatenate([start, extra0, sol0.x])
    lo_c, hi_c = _bounds()
    T = records[0].period_s
    if fit_delay:
        lo_c, hi_c = np.append(lo_c, -0.5 * T), np.append(hi_c, 0.5 * T)
    n_off = sum(offsets_free)
    lo_c, hi_c = np.append(lo_c, [-0.2] * n_off), np.append(hi_c, [0.2] * n_off)
    nw = len(windows)
    lo = np.concatenate([lo_c, np.tile([-np.inf] * 4, nw)])
    hi = np.concatenate([hi_c, np.tile([np.inf] * 4, nw)])
    sol = _solve(prob, x0, lo, hi, progress, "pass 1 (counts)")
    # pass 2: weigh each channel by its residual RMS (counts), then the covariance
    r = sol.fun
    off = prob.offsets
    rp = np.concatenate([r[off[k]: off[k] + w.n] for k, w in enumerate(windows)])
    ry = np.concatenate([r[off[k] + w.n: off[k + 1]] for k, w in enumerate(windows)])
    floor = 1.0 / math.sqrt(12.0)  # quantisation alone
    prob.weights = np.array([max(float(np.sqrt(np.mean(rp**2))), floor),
                             max(float(np.sqrt(np.mean(ry**2))), floor)])
    say(f"pass 1: {sol.nfev} evaluations, residual RMS pitch {prob.weights[0]:.2f}, yaw "
        f"{prob.weights[1]:.2f} counts")
    sol = _solve(prob, sol.x, lo, hi, progress, "pass 2 (weighted)")
    say(f"pass 2: {sol.nfev} evaluations")
    J = np.asarray(sol.jac)
    dof = max(prob.m - len(sol.x), 1)
    s2 = 2.0 * float(sol.cost) / dof
    _U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    if sv[-1] <= sv[0] * 1e-12:
        raise IdentError("the data do not determine eq. (14)'s combinations (singular "
                         "Jacobian); expected excitation on both motors and pitch motion "
                         "across the range")
    cov_full = (Vt.T / sv**2) @ Vt * s2
    npar = len(COMBINATIONS)
    cov = cov_full[:npar, :npar]
    values = sol.x[:npar].copy()
    stderr = np.sqrt(np.diag(cov))
    glob = prob.split(sol.x)[0]
    se_extra = np.zeros(nglob - 9)
    se_extra[free[9:]] = np.sqrt(np.diag(cov_full))[npar: npar + int(free[9:].sum())]
    delay = float(glob[9])
    # a record without a window has no offset to report
    offsets = tuple(float(o) if f else math.nan for o, f in zip(glob[10:], offsets_free,
                                                                 strict=True))
    offset_se = tuple(float(e) if f else math.nan for e, f in zip(se_extra[1:], offsets_free,
                                                                   strict=True))
    if fit_delay:
        say(f"input delay {1e3 * delay:.3f} +- {1e3 * se_extra[0]:.3f} ms")
    if fit_offset:
        for rec, o, e in zip(records, offsets, offset_se, strict=True):
            say(f"pitch encoder offset of {Path(rec.path).name} {math.degrees(o):.4f} +- "
                f"{math.degrees(e):.4f} deg")
    res_w = prob.per_window(sol.x)
    for k, w in enumerate(res_w):
        say(f"window {k + 1}/{len(res_w)} {Path(w.record).name} {w.t0_s:6.2f}-{w.t1_s:6.2f} s: "
            f"residual RMS pitch {w.pitch_counts:.2f}, yaw {w.yaw_counts:.2f} counts")
    return FitResult(
        COMBINATIONS, values, stderr, cov, res_w, [r.path for r in records], how,
        (float(prob.weights[0]), float(prob.weights[1])), prob.nfev,
        time.monotonic() - t_start,
        excitations=[r.sidecar for r in records],
        counts=[(r.counts_per_rev, r.counts_source) for r in records],
        delay_s=delay, delay_stderr_s=float(se_extra[0]),
        pitch_offsets=offsets, pitch_offset_stderrs=offset_se,
    )


def validate(record: IdentRecord, combos: np.ndarray, cfg: Any, *, window_s: float = 3.0,
             max_windows: int | None = None, substeps: int = 2, delay_s: float = 0.0,
             fit_offset: bool = True, progress: Callable[[str], None] | None = None,
             ) -> list[WindowResidual]:
    """Residuals of a held-out record: the combinations and the delay held; each window's
    initial state fitted (output error per window, as in :func:`fit`), and the record's
    own pitch encoder offset (``fit_offset``: its zero, set when the device was opened for
    it, is the record's, not the model's)."""
    from scipy.optimize import least_squares

    windows = make_windows([record], window_s, max_windows)
    if not windows:
        raise IdentError(f"{record.path}: no usable window to validate on; expected runs of "
                         f"consecutive clean ticks of at least {window_s:g} s")
    prob = _Problem([record], windows, float(cfg.plant.g), substeps,
                    np.concatenate([np.asarray(combos, dtype=float), [delay_s, 0.0]]),
                    np.array([False] * 10 + [fit_offset]))
    x0 = np.concatenate([[0.0] * int(fit_offset)]
                        + [_initial_state(record, w) for w in windows])
    lo = np.full(len(x0), -np.inf)
    hi = np.full(len(x0), np.inf)
    if fit_offset:
        lo[0], hi[0] = -0.2, 0.2
    sol = least_squares(prob.residuals, x0, jac=prob.jacobian, bounds=(lo, hi), method="trf",
                        tr_solver="exact", x_scale="jac", xtol=1e-8, ftol=1e-9, max_nfev=100)
    out = prob.per_window(sol.x)
    say = progress or (lambda _s: None)
    if fit_offset:
        say(f"validation: pitch encoder offset of {Path(record.path).name} "
            f"{math.degrees(float(sol.x[0])):.4f} deg")
    for k, w in enumerate(out):
        say(f"validation window {k + 1}/{len(out)} {Path(w.record).name} "
            f"{w.t0_s:6.2f}-{w.t1_s:6.2f} s: residual RMS pitch {w.pitch_counts:.2f}, yaw "
            f"{w.yaw_counts:.2f} counts")
    return out


# --------------------------------------------------------------------------- the scale


#: parameters whose known value fixes the model's one free scale
SCALE_PARAMETERS = ("Jp", "Jy", "m")


def physical_plant(result: FitResult, cfg: Any, known: tuple[str, float] | None = None,
                   ) -> tuple[PlantParams, str, np.ndarray]:
    """Table 1's parameters from the combinations and one known value.

    Parameters
    ----------
    known : (name, value), optional
        ``("Jp", kg m^2)``, ``("Jy", kg m^2)`` or ``("m", kg)``; default the config's
        ``plant.Jp`` (Table 1's unless the config says otherwise).

    Returns
    -------
    plant, assumption, stderr
        The plant, a sentence stating the assumption, and the standard error of each
        plant field (delta method through the combinations' covariance; 0 for the known
        value and ``g``).
    """
    g = float(cfg.plant.g)
    name, value = known if known is not None else ("Jp", float(cfg.plant.Jp))
    if name not in SCALE_PARAMETERS:
        raise IdentError(f"--known {name}: expected one of {', '.join(SCALE_PARAMETERS)}")
    if not (math.isfinite(value) and value > 0.0):
        raise IdentError(f"--known {name}={value}: expected a value > 0")

    def scale_of(c: np.ndarray) -> float:
        a3, a5, b4 = c[2], c[4], c[8]
        if name == "Jp":
            return value / (1.0 - a5)
        if name == "Jy":
            return value / (a5 * (1.0 / b4 - 1.0))
        return value * g * g * a5 / (a3 * a3)  # m: J_tp = m g l / a3, l = g a5 / a3

    def vec(c: np.ndarray) -> np.ndarray:
        p = plant_from_combinations(c, g, scale_of(c))
        return np.array([getattr(p, f) for f in _PLANT_FIELDS])

    c = result.values
    plant = plant_from_combinations(c, g, scale_of(c))
    D = np.empty((len(_PLANT_FIELDS), len(c)))
    base = vec(c)
    for j in range(len(c)):
        h = 1e-6 * abs(c[j])
        cc = c.copy()
        cc[j] += h
        D[:, j] = (vec(cc) - base) / h
    se = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", D, result.cov, D), 0.0))
    source = "given" if known is not None else "the config's [plant] (Table 1)"
    assumption = f"{name} = {value:g} ({source}) and g = {g:g} m/s^2 fix the one free scale"
    return plant, assumption, se


_PLANT_FIELDS = ("Jp", "Jy", "Bp", "By", "Kpp", "Kyy", "Kpy", "Kyp", "m", "l", "g")


def plant_toml(plant: PlantParams, result: FitResult, assumption: str,
               plant_se: np.ndarray, validation: Sequence[WindowResidual] = ()) -> str:
    """The ``[plant]`` table for ``aero-rt design --config``, with the fit as comments."""
    lines = [
        "# aero-rt identify: eq. (14) fitted by output error to",
        *(f"#   {Path(r).name}" for r in result.records),
        "# identifiable combinations (Jtp = Jp + m l^2, Jy0 = Jy + m l^2), value +- 1 sigma:",
        *(f"#   {n:8s} = {v:.6g} +- {s:.2g} ({100 * s / abs(v):.2f} %)"
          for n, v, s in zip(result.names, result.values, result.stderr, strict=True)),
        f"# scale: {assumption}",
        "# residual RMS (encoder counts), pitch / yaw: fit {:.2f} / {:.2f}".format(
            *result.rms_counts()),
    ]
    if validation:
        vp = math.sqrt(float(np.mean([w.pitch_counts**2 for w in validation])))
        vy = math.sqrt(float(np.mean([w.yaw_counts**2 for w in validation])))
        lines.append(f"# validation ({Path(validation[0].record).name}): {vp:.2f} / {vy:.2f}")
    lines += ["", "[plant]"]
    units = {"Jp": "kg m^2", "Jy": "kg m^2", "Bp": "N m s/rad", "By": "N m s/rad",
             "Kpp": "N m/V", "Kyy": "N m/V", "Kpy": "N m/V", "Kyp": "N m/V", "m": "kg",
             "l": "m", "g": "m/s^2"}
    for f, se in zip(_PLANT_FIELDS, plant_se, strict=True):
        v = getattr(plant, f)
        note = f"  # {units[f]}" + (f", +- {se:.2g}" if se > 0 else "")
        lines.append(f"{f} = {v!r}{note}")
    return "\n".join(lines) + "\n"
