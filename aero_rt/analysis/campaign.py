"""Monte-Carlo robustness campaigns: many perturbed plants, each controller, one scenario.

A campaign draws ``N`` plants around ``[plant]`` (per-parameter spreads, see
:func:`parse_spreads`), designs the bank of each controller kind ONCE for the nominal
``[plant]`` (never per sample), and flies every (sample, kind) pair in lockstep through
:func:`aero_rt.analysis.scenario.simulate`, the real :class:`~aero_rt.runtime.loop.ControlLoop` on
the simulated AERO, the code path of ``aero-rt run``. The sample's plant is what the
simulator flies (the ``scale_<param>`` factors, on top of ``[sim.scale]``); the bank is
never redesigned for it.

Determinism
-----------
Sample ``i`` of campaign seed ``s`` draws its factors and its simulator seed from
``numpy.random.SeedSequence(s, spawn_key=(i,))`` (the ``i``-th child of
``SeedSequence(s).spawn``), so a sample depends on ``(s, i)`` alone: not on ``N``, the
number or kind of workers, or the order in which results come back. Results are sorted by
sample index and controller before anything is written; the JSON file has sorted keys and
no timings, so the same campaign writes the same bytes on a local process pool, one
process or a Dask cluster (of identical software).

Figures per run (:func:`run_figures`; SI inside, degrees only in the table and the CSV)
--------------------------------------------------------------------------------------
clean
    The run ended as planned (no trip).
IAE, end error, recovery, worst overshoot and settling
    :func:`aero_rt.analysis.metrics.summarize` over ``t < duration`` (the one tracking definition
    of ``aero-rt run`` and ``aero-rt report``: overshoot and 2 % settling the largest over
    the levels that follow a step), the recovery against an undisturbed twin run of the
    same sample.
bounded
    Clean, and at every level's end (the largest ``|r - y|`` over its last 0.2 s, a last
    level cut short by the run's end left out unless it is the axis's only level) pitch
    within :data:`BOUNDED_PITCH_DEG` and yaw within :data:`BOUNDED_YAW_DEG`.
end-stop contact
    After lift-off (from the first tick within the soft pitch limit, as the supervisor
    arms), a measured pitch at or beyond the ``[sim] pitch_limit_deg`` stops (within half
    an encoder count), or a trip for the pitch soft limit.
max ``|pitch|``
    The largest measured ``|theta|`` from the first tick at which the pitch reaches its
    reference (``theta - theta_ref`` changes sign: the climb from the rest on the stop is
    left out); ``nan`` when it never does.

nu-gap (DNRC only; :func:`plant_nu_gap`)
    Per plant, the largest over the design points of Vinnicombe's nu-gap between the
    flown shaped plants of the design plant and of the sample's plant, beside the bank
    certificate's ``b`` at that point; ``nan`` for a baseline (no certificate).
identified (``--identify``; :func:`identified_run`)
    The same figures for the kind designed at the plant identified on the sample's plant
    (:func:`identify_plant`), flown in the same scenario.

Aggregates (:func:`summarize_kind`, :func:`summarize_identified`) are nearest-rank
quantiles (always an observed value) over every sample; a tripped run ranks worst
(``inf``) in IAE, recovery, overshoot, settling and end error.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import os
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from aero_rt.analysis.metrics import nearest_rank
from aero_rt.model.kinds import kind_names
from aero_rt.model.plant import PlantParams
from aero_rt.runtime.errors import AeroRtError

if TYPE_CHECKING:
    from aero_rt.model.config import Config

__all__ = [
    "BOUNDED_PITCH_DEG",
    "BOUNDED_YAW_DEG",
    "CAMPAIGN_FORMAT",
    "CAMPAIGN_VERSION",
    "DEFAULT_SPREAD",
    "IDENT_DURATION_S",
    "IDENT_MAX_WINDOWS",
    "PLANT_NAMES",
    "SPREAD_NAMES",
    "Campaign",
    "CampaignContext",
    "Spread",
    "Task",
    "connect",
    "design_kind",
    "draw_sample",
    "flown_params",
    "fly_scenario",
    "identified_run",
    "identify_plant",
    "nearest_rank",
    "parse_spreads",
    "plant_nu_gap",
    "point_margins",
    "run_campaign",
    "run_figures",
    "run_task",
    "summarize_identified",
    "summarize_kind",
]

CAMPAIGN_FORMAT = "aero-rt-campaign"
CAMPAIGN_VERSION = 2

#: Table 1's parameters, in the order samples draw them
PLANT_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PlantParams))
#: the parameters spread by default: all of Table 1 but g
SPREAD_NAMES: tuple[str, ...] = tuple(n for n in PLANT_NAMES if n != "g")

#: "bounded": pitch within this at every level's end, deg
BOUNDED_PITCH_DEG = 5.0
#: "bounded": yaw within this at every level's end, deg
BOUNDED_YAW_DEG = 10.0

#: the IAE-parameter correlation is reported over at least this many clean runs
CORRELATION_MIN_RUNS = 10
#: a normal spread's draws are truncated at this many standard deviations (redrawn)
NORMAL_TRUNCATION = 3.0

BOUNDED_TEXT = (f"bounded: a clean run with pitch within {BOUNDED_PITCH_DEG:g} deg and yaw "
                f"within {BOUNDED_YAW_DEG:g} deg of the reference at every level's end (the "
                "largest |r - y| over its last 0.2 s; a last level cut short by the run's end "
                "left out, unless it is the axis's only level)")
CONTACT_TEXT = ("end-stop contact: after lift-off, the measured pitch at the +-{stop:g} deg "
                "stops at any tick, or a trip for the pitch soft limit (+-{soft:g} deg)")
QUANTILE_TEXT = ("median / p90 / p95: nearest rank over all samples (an observed value); a tripped "
                 "run ranks worst (\"trip\"; in recovery it ranks with the runs \"not "
                 "back\"); recovery: the pitch back, for good, within the 2 % band of an "
                 "undisturbed twin run after the push, up to the end of the level after the "
                 "disturbed one (aero_rt.analysis.metrics)")
TRANSIENT_TEXT = ("worst overshoot / settling: per run the largest over the levels that "
                  "follow a step (levels hit by the push left out; a level not settled "
                  "ranks as \"not settled\", and so does a trip); end error: per run the largest "
                  "|r - y| over a level's last 0.2 s (aero_rt.analysis.metrics)")
NU_GAP_TEXT = ("nu-gap: per plant the largest over the DNRC's design points of Vinnicombe's "
               "nu-gap between the loop-that-flies shaped plants G(theta) Dec K_d of the "
               "design plant and of the perturbed plant; b: the certificate's stability "
               "margin of that loop at the point (the smallest over the plants); inside b: "
               "the gap below b at every point, so the point controllers are certified for "
               "the plant")
IDENTIFY_TEXT = ("no worse: the identified design's IAE at most the nominal design's on the "
                 "plant (a trip is worse than any clean run); gain: 1 - identified / nominal "
                 "IAE, median and worst over the plants where both runs are clean")
TUNING_TEXT = "the LQR-I and PID baselines were tuned on the nominal scenario"


def tuning_note(cfg: Config, kinds: Sequence[str]) -> str:
    """How each kind flown was tuned: the baselines on the nominal scenario; the DNRC is the
    paper's design, untuned, when ``cfg``'s ``[design]`` is the shipped default's, else the
    configuration's own design."""
    from aero_rt.model.config import load_config

    paper = cfg.design == load_config(None).design
    dnrc = ("the DNRC is the paper's design, untuned" if paper else
            "the DNRC is this configuration's own design (its [design] weights at "
            + ", ".join(f"{t:g}" for t in cfg.design.theta_eq_deg) + " deg)")
    parts = ([TUNING_TEXT] if any(k != "dnrc" for k in kinds) else []) + (
        [dnrc] if "dnrc" in kinds else [])
    return "; ".join(parts)


# --------------------------------------------------------------------------- spreads


@dataclass(frozen=True)
class Spread:
    """How one parameter's factor is drawn.

    ``uniform``: the factor is uniform on ``[1 - width, 1 + width]`` (``0 < width < 1``).
    ``normal``: the factor is ``1 + width z``, ``z`` standard normal truncated to
    ``|z| <= 3`` (redrawn beyond), ``0 < width < 1/3`` so that every factor is > 0.
    """

    dist: str
    width: float

    def draw(self, rng: np.random.Generator) -> float:
        """One factor from ``rng``."""
        if self.dist == "uniform":
            return float(1.0 + self.width * (2.0 * rng.random() - 1.0))
        while True:
            z = float(rng.standard_normal())
            if abs(z) <= NORMAL_TRUNCATION:
                return 1.0 + self.width * z

    def describe(self) -> str:
        """``x U(0.8, 1.2)`` or ``x N(1, 0.05) truncated at 3 sd``."""
        if self.dist == "uniform":
            return f"x U({1 - self.width:g}, {1 + self.width:g})"
        return f"x N(1, {self.width:g}) truncated at {NORMAL_TRUNCATION:g} sd"


#: the default spread of every parameter in :data:`SPREAD_NAMES`: +-20 % uniform
DEFAULT_SPREAD = Spread("uniform", 0.2)

_SPREAD_FORM = ("PARAM=uniform:W (0 < W < 1), PARAM=normal:SD (0 < SD < 1/3) or PARAM=fixed, "
                "PARAM one of " + ", ".join(PLANT_NAMES) + " or all (every one but g)")


def parse_spreads(specs: Sequence[str] | None) -> dict[str, Spread]:
    """The per-parameter spreads of ``--spread`` options, applied in order.

    Parameters
    ----------
    specs : sequence of str, optional
        Each ``PARAM=uniform:W``, ``PARAM=normal:SD`` or ``PARAM=fixed``; ``PARAM`` a
        Table 1 name or ``all`` (every parameter but g). They change the default
        (:data:`DEFAULT_SPREAD` on :data:`SPREAD_NAMES`) one after another.

    Returns
    -------
    dict
        Parameter name -> :class:`Spread`, in Table 1's order; fixed parameters are absent.

    Raises
    ------
    AeroRtError
        One line naming the bad spec and the expected form.
    """
    spreads: dict[str, Spread | None] = {n: DEFAULT_SPREAD for n in SPREAD_NAMES}
    for spec in specs or ():
        name, eq, rule = spec.partition("=")
        name = name.strip()
        names = SPREAD_NAMES if name == "all" else (name,)
        if not eq or (name != "all" and name not in PLANT_NAMES):
            raise AeroRtError(f"--spread {spec!r}: expected {_SPREAD_FORM}")
        rule = rule.strip()
        if rule == "fixed":
            for n in names:
                spreads[n] = None
            continue
        dist, colon, width_text = rule.partition(":")
        try:
            width = float(width_text)
        except ValueError:
            width = math.nan
        limit = 1.0 if dist == "uniform" else 1.0 / NORMAL_TRUNCATION
        if dist not in ("uniform", "normal") or not colon or not (0.0 < width < limit):
            raise AeroRtError(f"--spread {spec!r}: expected {_SPREAD_FORM}")
        for n in names:
            spreads[n] = Spread(dist, width)
    return {n: s for n in PLANT_NAMES if (s := spreads.get(n)) is not None}


def describe_spreads(spreads: Mapping[str, Spread]) -> str:
    """One phrase, e.g. ``Jp, Jy, ... x U(0.8, 1.2); g fixed``."""
    groups: dict[str, list[str]] = {}
    for name, s in spreads.items():
        groups.setdefault(s.describe(), []).append(name)
    fixed = [n for n in PLANT_NAMES if n not in spreads]
    parts = [f"{', '.join(names)} each {d}" for d, names in groups.items()]
    if fixed:
        parts.append(f"{', '.join(fixed)} fixed")
    return "; ".join(parts) or "no parameter spread"


def draw_sample(seed: int, index: int,
                spreads: Mapping[str, Spread]) -> tuple[int, dict[str, float]]:
    """Sample ``index``'s simulator seed and plant factors (see the module docstring).

    Returns
    -------
    (int, dict)
        The simulator's seed (``sim://?seed=``) and the factor of each spread parameter.
    """
    ss = np.random.SeedSequence(seed, spawn_key=(index,))
    params_ss, sim_ss = ss.spawn(2)
    rng = np.random.default_rng(params_ss)
    factors = {name: spreads[name].draw(rng) for name in PLANT_NAMES if name in spreads}
    sim_seed = int(sim_ss.generate_state(1, np.uint32)[0])
    return sim_seed, factors


# --------------------------------------------------------------------------- kinds


def _design(cfg: Any, kind: str) -> dict[str, Any]:
    """The bank dict of ``kind`` for ``cfg``'s ``[plant]`` (``design_bank(cfg, method=kind)``).

    Raises
    ------
    AeroRtError
        For a kind that is not registered (:func:`aero_rt.model.kinds.kind_names`).
    """
    from aero_rt.analysis.selection import select_bank
    from aero_rt.controllers.design import design_bank

    if kind not in (kinds := kind_names()):
        raise AeroRtError(f"--controllers: unknown controller kind {kind!r}; expected one of "
                          f"{', '.join(kinds)}")
    return design_bank(cfg, method=kind, select=select_bank)


def design_kind(cfg: Any, kind: str, out_dir: Path) -> tuple[dict[str, Any], Path]:
    """Design (or take from the cache) the bank of ``kind`` for the nominal ``[plant]``.

    Every kind comes from :func:`aero_rt.controllers.bankcache.ensure_bank`'s cache with ``[design]
    method`` set to the kind (a build without kinds: the DNRC from the cache, the others
    from :func:`_design`, which refuses them). Every bank is written to
    ``out_dir/banks/KIND.json`` (rewritten only when its content changed), the file the
    replay commands point at.

    Returns
    -------
    (dict, Path)
        The checked bank dict and its file.
    """
    from aero_rt.analysis.selection import select_bank
    from aero_rt.controllers.bankcache import ensure_bank
    from aero_rt.controllers.bankfile import load_bank, save_bank

    period_s = cfg.period_s
    if kind not in (kinds := kind_names()):
        raise AeroRtError(f"--controllers: unknown controller kind {kind!r}; expected one of "
                          f"{', '.join(kinds)}")
    if hasattr(cfg.design, "method"):  # the kind is a design setting: ensure_bank caches it
        kcfg = dataclasses.replace(cfg, design=dataclasses.replace(cfg.design, method=kind))
        path = ensure_bank(kcfg, select=select_bank)
        data = dict(load_bank(path, expected_period_s=period_s).data)
    elif kind == "dnrc":  # the default bank: ensure_bank's cache, keyed on the design hash
        path = ensure_bank(cfg, select=select_bank)
        data = dict(load_bank(path, expected_period_s=period_s).data)
    else:
        data = _design(cfg, kind)
    if data.get("kind", "dnrc") != kind:
        raise AeroRtError(f"controller kind {kind!r}: the design gave a bank of kind "
                          f"{data.get('kind')!r}")
    path = out_dir / "banks" / f"{kind}.json"
    old = None
    if path.is_file():
        with contextlib.suppress(Exception):
            old = load_bank(path, expected_period_s=period_s).data.get("content_hash")
    if old is None or old != data.get("content_hash"):
        save_bank(path, data)
    return dict(load_bank(path, expected_period_s=period_s).data), path


# --------------------------------------------------------------------------- one run


@dataclass(frozen=True)
class Task:
    """One (sample, controller) run: what a worker needs beyond the campaign context."""

    index: int
    kind: str
    sim_seed: int
    factors: tuple[tuple[str, float], ...]


@dataclass(frozen=True)
class CampaignContext:
    """What every worker holds once: config, banks by kind, the scenario; the DNRC's
    certificate at its points (:func:`point_margins`); whether to identify."""

    cfg: Any
    banks: Mapping[str, Mapping[str, Any]]
    profile: Any
    disturbances: tuple[Any, ...]
    duration_s: float
    margins: tuple[tuple[float, float], ...] = ()
    identify: bool = False


#: the identification experiment a ``--identify`` campaign flies on each plant, s
IDENT_DURATION_S = 40.0
#: windows the fit of a ``--identify`` campaign uses (spread evenly over the record)
IDENT_MAX_WINDOWS = 8


def flown_params(cfg: Any, factors: Mapping[str, float]) -> PlantParams:
    """The plant a sample's simulator flies: ``[plant]`` times ``[sim.scale]`` times the
    sample's factors (as :class:`aero_rt.drivers.sim.SimDriver` multiplies them)."""
    scales = dict(cfg.sim.scale.factors())
    for name, k in factors.items():
        scales[name] = scales.get(name, 1.0) * float(k)
    return cfg.plant.scaled(**scales)


def point_margins(bank: Mapping[str, Any]) -> tuple[tuple[float, float], ...]:
    """The DNRC bank's certificate at its design points: ``(theta_eq, b)`` per point, ``b``
    Vinnicombe's stability margin of the loop that flies at the point on the design plant
    (the bank's ``certificate.b_points``, :func:`aero_rt.controllers.certificate.certify`); empty
    for a bank without a certificate."""
    cert = bank.get("certificate") or {}
    b_points = cert.get("b_points") or []
    thetas = [float(p["theta_eq"]) for p in bank.get("points") or []]
    if len(b_points) != len(thetas):
        return ()
    return tuple(zip(thetas, (float(b) for b in b_points), strict=True))


def plant_nu_gap(cfg: Any, bank: Mapping[str, Any], margins: Sequence[tuple[float, float]],
                 params: PlantParams) -> dict[str, Any]:
    """A plant's distance to the design plant against the certificate.

    At each design point ``theta_eq``: Vinnicombe's nu-gap between the flown shaped plants
    (:func:`aero_rt.controllers.certificate.flown_shaped_plant`, in the point's weights ``K_d``
    as the certificate holds them) of ``[plant]`` and of ``params``
    (:func:`aero_rt.controllers.checks.nu_gap`). Returns the largest gap (``nu_gap``), the
    certificate's ``b`` at that point (``nu_gap_b``) and whether every point's gap is
    below its ``b`` (``covered``: each point's controller is then certified for the plant
    at that point, Vinnicombe's robust stability theorem).
    """
    from aero_rt.controllers.certificate import flown_shaped_plant
    from aero_rt.controllers.checks import nu_gap
    from aero_rt.controllers.statespace import StateSpace

    weights = [StateSpace.from_dict(s["weight"]) for s in bank["certificate"]["shaped"]]
    gaps = [float(nu_gap(flown_shaped_plant(cfg.plant, theta, cfg, weight=kd),
                         flown_shaped_plant(params, theta, cfg, weight=kd)))
            for (theta, _), kd in zip(margins, weights, strict=True)]
    k = int(np.argmax(gaps))
    return {"nu_gap": gaps[k], "nu_gap_b": margins[k][1],
            "covered": all(g < b for g, (_, b) in zip(gaps, margins, strict=True))}


class _InterruptedError(Exception):
    """A run stopped by SIGINT/SIGTERM: not a result (never journaled)."""


def run_figures(records: np.ndarray, twin: np.ndarray | None, cfg: Any, duration_s: float,
                *, clean: bool, fault: int) -> dict[str, Any]:
    """The figures of one run (see the module docstring), SI.

    Parameters
    ----------
    records : numpy.ndarray
        The run's tick records (ramp-down included; cut at ``duration_s`` here).
    twin : numpy.ndarray, optional
        The undisturbed twin's records (the recovery baseline).
    cfg : aero_rt.model.config.Config
        The run's config (``[sim]`` stops and encoder, ``[safety]`` soft limit).
    duration_s : float
        The scenario's length, s.
    clean, fault : bool, int
        How the run ended (:class:`aero_rt.runtime.loop.LoopResult`).
    """
    from aero_rt.analysis import metrics
    from aero_rt.runtime.safety import FAULT_PITCH_LIMIT

    rec = records[records["t_s"] < duration_s - 1e-9]
    summary = metrics.summarize(rec, duration_s=duration_s, undisturbed=twin)
    theta = np.abs(rec["theta"])
    soft = math.radians(cfg.safety.pitch_soft_limit_deg)
    inside = np.flatnonzero(theta <= soft)
    flying = theta[int(inside[0]):] if inside.size else theta[:0]
    stop = math.radians(cfg.sim.pitch_limit_deg)
    half_count = math.pi / cfg.sim.pitch_counts_per_rev
    contact = bool(np.any(flying >= stop - half_count)) or bool(fault & FAULT_PITCH_LIMIT)
    # max |pitch| once the pitch has first reached its reference (the climb from the rest
    # on the stop left out): the first sign change of theta - theta_ref
    err = rec["theta"] - rec["theta_ref"]
    reached = np.flatnonzero(np.sign(err) != np.sign(err[0])) if len(err) else err[:0]
    start = 0 if len(err) and err[0] == 0.0 else (int(reached[0]) if reached.size else len(err))
    tracking = theta[start:]
    p, y = summary["pitch"], summary["yaw"]
    p_end, y_end = _end_error(p), _end_error(y)
    bounded = (clean and p_end <= math.radians(BOUNDED_PITCH_DEG)
               and y_end <= math.radians(BOUNDED_YAW_DEG))
    return {
        "clean": bool(clean),
        "bounded": bool(bounded),
        "contact": contact,
        "pitch_iae_rad_s": p.iae,
        "yaw_iae_rad_s": y.iae,
        "pitch_end_error_rad": p_end,
        "yaw_end_error_rad": y_end,
        "pitch_recovery_s": p.recovery_s,
        "yaw_recovery_s": y.recovery_s,
        "pitch_overshoot_pct": p.overshoot_pct,
        "yaw_overshoot_pct": y.overshoot_pct,
        "pitch_settling_s": p.settling_s,
        "yaw_settling_s": y.settling_s,
        "max_abs_pitch_rad": float(tracking.max()) if tracking.size else math.nan,
    }


def _end_error(m: Any) -> float:
    """The axis's end error; when its every level is cut short (one level held for the
    whole run), the error over the run's last 0.2 s."""
    if math.isnan(m.end_error) and m.levels:
        return float(m.levels[-1].end_error)
    return float(m.end_error)


def _check_not_interrupted(result: Any) -> None:
    """A run cut short by a stop signal (Ctrl-C: an orderly operator stop, or a second
    signal's trip) is no result: raise instead of journaling it."""
    from aero_rt.runtime.safety import FAULT_SIGNAL

    if getattr(result, "operator_stop", False) or result.fault & FAULT_SIGNAL:
        raise _InterruptedError("interrupted")


def fly_scenario(ctx: CampaignContext, bank: Mapping[str, Any],
                 task: Task) -> tuple[Any, dict[str, Any]]:
    """Fly ``bank`` on a task's plant in the scenario: the run and its undisturbed twin
    (forked from it before the push and flown as far as the recovery reads it,
    ``aero_rt.analysis.scenario.simulate(..., twin=True)``), the twin a baseline only when the run
    ended cleanly. Returns the loop's result and :func:`run_figures` (SI)."""
    from aero_rt.analysis.scenario import simulate

    cfg = ctx.cfg
    res = simulate(cfg, bank, ctx.profile, ctx.duration_s, disturbances=ctx.disturbances,
                   seed=task.sim_seed, noise_deg=cfg.sim.noise_std_deg,
                   scales=dict(task.factors), twin=True)
    _check_not_interrupted(res)
    twin = None
    tw = res.extra["twin"]
    if tw is not None and res.clean:
        _check_not_interrupted(tw)
        twin = tw.records
    return res, run_figures(res.records, twin, cfg, ctx.duration_s, clean=res.clean,
                            fault=res.fault)


def run_task(ctx: CampaignContext, task: Task) -> dict[str, Any]:
    """Fly one (sample, kind) with the kind's nominal bank (:func:`fly_scenario`), the
    plant's nu-gap to the design plant (DNRC, :func:`plant_nu_gap`) and, with
    ``ctx.identify``, the design at the identified plant (:func:`identified_run`);
    returns the journal row (figures SI, see :func:`run_figures`)."""
    cfg = ctx.cfg
    bank = ctx.banks[task.kind]
    res, figures = fly_scenario(ctx, bank, task)
    row: dict[str, Any] = {"index": task.index, "controller": task.kind,
                           "bank_hash": bank.get("content_hash"), "sim_seed": task.sim_seed,
                           "factors": dict(task.factors), "reason": res.reason, **figures}
    if task.kind == "dnrc" and ctx.margins:
        row.update(plant_nu_gap(cfg, bank, ctx.margins,
                                flown_params(cfg, dict(task.factors))))
    else:  # a baseline has no certificate to measure against
        row.update({"nu_gap": math.nan, "nu_gap_b": math.nan, "covered": None})
    if ctx.identify:
        row["identified"] = identified_run(ctx, task)
    return row


def identify_plant(cfg: Any, bank: Mapping[str, Any], task: Task) -> tuple[PlantParams, float]:
    """Identify a task's plant as ``aero-rt identify`` would on it: fly the identification
    experiment (:mod:`aero_rt.analysis.excitation`: ``bank`` in closed loop, PRBS and level order of
    the sample's simulator seed, :data:`IDENT_DURATION_S`, lockstep, the config's sensor
    noise), fit eq. (14) (:func:`aero_rt.analysis.identify.fit`, :data:`IDENT_MAX_WINDOWS` windows)
    and fix the scale with the config's ``J_p`` (:func:`aero_rt.analysis.identify.physical_plant`).

    Returns
    -------
    (PlantParams, float)
        The fitted plant, and the largest relative error of its identifiable combinations
        against the plant flown.
    """
    import tempfile

    from aero_rt.analysis import identify as ident
    from aero_rt.analysis.excitation import (
        ExcitedBank,
        IdentProfile,
        PrbsExcitation,
        fly_experiment,
    )
    from aero_rt.controllers.bank import SwitchedBank
    from aero_rt.drivers.sim import SimDriver
    from aero_rt.runtime.loop import driver_context
    from aero_rt.runtime.recorder import CsvRecorder

    factors = dict(task.factors)
    drv = SimDriver.from_context(driver_context(cfg, seed=task.sim_seed), realtime=False,
                                 scales=factors, noise_std_deg=cfg.sim.noise_std_deg)
    loop_bank = SwitchedBank.from_data(bank, cfg.bank, cfg.period_s)
    excited = ExcitedBank(loop_bank, PrbsExcitation(seed=task.sim_seed), cfg.bank.voltage_limit)
    with tempfile.TemporaryDirectory(prefix="aero-rt-ident-") as tmp:
        path = Path(tmp) / "ident.csv"
        with CsvRecorder(path) as rec:
            flight = fly_experiment(drv, excited, IdentProfile(seed=task.sim_seed), cfg,
                                    IDENT_DURATION_S, recorder=rec)
        _check_not_interrupted(flight)
        fit = ident.fit([ident.load_record(path, cfg)], cfg, max_windows=IDENT_MAX_WINDOWS)
    plant, _, _ = ident.physical_plant(fit, cfg)
    truth = ident.combinations_of(flown_params(cfg, factors))
    return plant, float(np.max(np.abs(fit.values / truth - 1.0)))


def _designed_at(rec: Mapping[str, Any]) -> str | None:
    """The setting a bank's controllers were designed with: the candidate ``select`` chose
    (:mod:`aero_rt.analysis.selection`), else the setting itself."""
    sel = rec.get("selection")
    return str(sel["chosen"]) if sel else rec.get("setting")


def identified_run(ctx: CampaignContext, task: Task,
                   plant: PlantParams | None = None) -> dict[str, Any]:
    """``--identify``: the kind designed at the task's identified plant
    (:func:`identify_plant` with the kind's nominal bank, unless ``plant`` is given;
    ``[design]`` as configured, ``controller_plant`` included) and flown like the nominal
    bank (:func:`fly_scenario`: the same plant, seed, scenario and twin). Returns the
    identified run's figures, the fitted plant, the largest relative error of the fitted
    combinations (``nan`` with a given ``plant``), the setting the controllers were designed
    with (``controller_plant``: ``select``'s choice, or the configured setting) and the
    bank's hash."""
    from aero_rt.controllers.bankfile import check_bank_data
    from aero_rt.model.config import config_to_dict

    cfg = ctx.cfg
    fit_error = math.nan
    if plant is None:
        plant, fit_error = identify_plant(cfg, ctx.banks[task.kind], task)
    data = check_bank_data(_design(dataclasses.replace(cfg, plant=plant), task.kind),
                           cfg.period_s).data
    res, out = fly_scenario(ctx, data, task)
    out.update({"bank_hash": data.get("content_hash"), "reason": res.reason,
                "plant": config_to_dict(plant),
                "controller_plant": _designed_at(data.get("controller_plant") or {}),
                "fit_error": fit_error})
    return out


# --------------------------------------------------------------------------- executors

_WORKER_CTX: CampaignContext | None = None


def _init_worker(ctx: CampaignContext) -> None:
    import signal

    from threadpoolctl import threadpool_limits

    global _WORKER_CTX
    _WORKER_CTX = ctx
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    threadpool_limits(1)  # one BLAS thread per worker: the workers are the parallelism


def _pool_task(task: Task) -> dict[str, Any]:
    assert _WORKER_CTX is not None
    return run_task(_WORKER_CTX, task)


def _serial(ctx: CampaignContext, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
    for t in tasks:
        try:
            yield run_task(ctx, t)
        except _InterruptedError:
            raise KeyboardInterrupt from None


def _pool(ctx: CampaignContext, tasks: Sequence[Task], workers: int) -> Iterator[dict[str, Any]]:
    mp = multiprocessing.get_context("forkserver")
    mp.set_forkserver_preload(["aero_rt.analysis.campaign", "aero_rt.analysis.scenario",
                               "aero_rt.runtime.loop",
                               "aero_rt.controllers.bank", "aero_rt.drivers.sim"])
    ex = ProcessPoolExecutor(workers, mp_context=mp, initializer=_init_worker, initargs=(ctx,))
    pending: set[Future[dict[str, Any]]] = set()
    todo = iter(tasks)
    try:
        # a bounded queue: an interrupt leaves little to cancel
        for t in todo:
            pending.add(ex.submit(_pool_task, t))
            if len(pending) >= 4 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                for t in todo:
                    pending.add(ex.submit(_pool_task, t))
                    break
                try:
                    yield f.result()
                except _InterruptedError:
                    raise KeyboardInterrupt from None
    finally:
        for f in pending:
            f.cancel()
        ex.shutdown(wait=True, cancel_futures=True)


def _scheduler_address(address: str) -> str:
    scheme, sep, rest = address.partition("://")
    host, colon, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls") or not sep or not colon or not host or not port.isdigit():
        raise AeroRtError(f"--scheduler {address!r}: expected tcp://HOST:PORT (or tls://), the "
                          "address of a running Dask scheduler")
    return address


def connect(address: str, timeout_s: float) -> Any:
    """A :class:`distributed.Client` of the Dask scheduler at ``address``.

    Raises
    ------
    AeroRtError
        One line: a malformed address, dask/distributed missing, or no scheduler there.
    """
    _scheduler_address(address)
    try:
        from distributed import Client
    except ImportError:
        raise AeroRtError(f"--scheduler {address}: needs the dask and distributed packages; "
                          "install aero-rt with the campaign extra (pip install "
                          "'aero-rt[campaign]')") from None
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise AeroRtError(f"--scheduler {address}: cannot reach a Dask scheduler within "
                          f"{timeout_s:g} s ({text}); expected a running `dask scheduler` "
                          "with workers that have aero-rt installed") from None


def _dask(client: Any, ctx: CampaignContext, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
    from distributed import as_completed

    futures: list[Any] = []
    try:
        ctx_future = client.scatter(ctx, broadcast=True, hash=False)
        futures = client.map(run_task, [ctx_future] * len(tasks), list(tasks), pure=False)
        for fut in as_completed(futures, loop=client.loop):
            try:
                yield fut.result()
            except _InterruptedError:
                raise KeyboardInterrupt from None
    finally:
        with contextlib.suppress(Exception):
            client.cancel(futures)


# --------------------------------------------------------------------------- campaign


@dataclass
class Campaign:
    """One campaign's settings (validated by the CLI) and where it writes.

    Parameters
    ----------
    cfg : aero_rt.model.config.Config
        The nominal config: ``[plant]`` is what every kind is designed for.
    samples : int
        Number of perturbed plants.
    seed : int
        The campaign seed.
    kinds : sequence of str
        Controller kinds, in table order.
    spreads : mapping
        :func:`parse_spreads`'s result.
    profile_name : str
        ``--profile`` as given (a name or a CSV file).
    disturb : sequence of str
        The disturbance specs flown (``()``: none).
    duration_s : float
        Scenario length, s.
    out_dir : Path
        Output directory (journal, JSON, CSV, picture, banks).
    config_path : str, optional
        ``--config`` as given (for the replay commands).
    identify : bool
        Also identify each plant and fly the kind designed at the fitted plant
        (``--identify``, :func:`run_task`).
    """

    cfg: Any
    samples: int
    seed: int
    kinds: tuple[str, ...]
    spreads: Mapping[str, Spread]
    profile_name: str
    disturb: tuple[str, ...]
    duration_s: float
    out_dir: Path
    config_path: str | None = None
    identify: bool = False
    bank_files: dict[str, Path] = field(default_factory=dict)

    # ------------------------------------------------------------------ identity
    def manifest(self) -> dict[str, Any]:
        """What a journal's rows depend on (not ``samples`` nor ``kinds``: those extend)."""
        from aero_rt.controllers.bankfile import canonical_json
        from aero_rt.model.config import config_to_dict

        cfg_hash = hashlib.sha256(canonical_json(config_to_dict(self.cfg)).encode()).hexdigest()
        out: dict[str, Any] = {
            "format": CAMPAIGN_FORMAT,
            "version": CAMPAIGN_VERSION,
            "seed": self.seed,
            "spreads": {n: dataclasses.asdict(s) for n, s in self.spreads.items()},
            "scenario": {"profile": self.profile_name, "disturb": list(self.disturb),
                         "duration_s": self.duration_s},
            "config_sha256": cfg_hash,
        }
        if self.identify:
            out["identify"] = {"experiment_s": IDENT_DURATION_S,
                               "max_windows": IDENT_MAX_WINDOWS}
        return out

    def tasks(self) -> list[Task]:
        """Every (sample, kind) run, in sample order."""
        out: list[Task] = []
        for i in range(self.samples):
            sim_seed, factors = draw_sample(self.seed, i, self.spreads)
            out.extend(Task(i, k, sim_seed, tuple(factors.items())) for k in self.kinds)
        return out

    # ------------------------------------------------------------------ replay
    def driver_url(self, row: Mapping[str, Any]) -> str:
        """The ``sim://`` URL that flies a row's plant (factors as exact reprs)."""
        opts = [f"seed={row['sim_seed']}", "realtime=0"]
        factors = row["factors"]
        opts += [f"scale_{n}={float(factors[n])!r}" for n in PLANT_NAMES if n in factors]
        return "sim://?" + "&".join(opts)

    def replay_args(self, url: str, bank: str) -> list[str]:
        """``aero-rt run`` arguments that fly driver ``url`` with the bank file ``bank`` in
        this campaign's scenario."""
        args = ["run", "--lockstep", "--no-telemetry"]
        if self.config_path is not None:
            args += ["--config", self.config_path]
        args += ["--driver", url, "--bank", bank,
                 "--duration", repr(float(self.duration_s)), "--profile", self.profile_name]
        for d in self.disturb or ("none",):
            args += ["--disturb", d]
        return args

    def replay_command(self, row: Mapping[str, Any]) -> str:
        """The shell command line that replays a row, its bank file as written here."""
        bank = str(self.bank_files.get(row["controller"],
                                       self.out_dir / "banks" / f"{row['controller']}.json"))
        return shlex.join(["aero-rt", *self.replay_args(self.driver_url(row), bank)])

    # ------------------------------------------------------------------ files
    @property
    def journal_path(self) -> Path:
        return self.out_dir / "samples.jsonl"

    def read_journal(self, bank_hashes: Mapping[str, Any]) -> dict[tuple[int, str], dict[str, Any]]:
        """Finished rows of an earlier run with the same manifest (resume).

        Rows of another bank (the kind's design changed) are dropped; a torn last line is
        ignored.

        Raises
        ------
        AeroRtError
            When the directory holds a campaign with other settings.
        """
        path = self.journal_path
        if not path.is_file():
            return {}
        rows: dict[tuple[int, str], dict[str, Any]] = {}
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
        if not lines:
            return {}
        try:
            head = json.loads(lines[0])
        except json.JSONDecodeError:
            head = None
        mine = self.manifest()
        if head != mine:
            theirs = head if isinstance(head, dict) else {}
            keys = sorted(k for k in {*mine, *theirs} if theirs.get(k) != mine.get(k))
            raise AeroRtError(
                f"--out {self.out_dir}: holds a campaign with other settings (differs in "
                f"{', '.join(keys) or 'format'}); use another --out, or --fresh to discard it")
        for line in lines[1:]:
            try:
                row = json.loads(line, parse_constant=_constant)
            except json.JSONDecodeError:
                continue  # a line torn by an interrupt
            if not isinstance(row, dict):
                continue
            kind = str(row.get("controller"))
            if kind in bank_hashes and row.get("bank_hash") == bank_hashes[kind]:
                rows[(int(row["index"]), kind)] = row
        return rows

    def start_journal(self, fresh: bool) -> None:
        """Write the manifest line when the journal is new (or ``fresh``)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if fresh or not self.journal_path.is_file() or self.journal_path.stat().st_size == 0:
            with open(self.journal_path, "w", encoding="utf-8") as fh:
                fh.write(json.dumps(self.manifest(), sort_keys=True) + "\n")


def _constant(name: str) -> float:
    return {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}[name]


class Progress:
    """A progress bar on ``stream`` (a carriage-return line on a terminal; otherwise a line
    per tenth).

    Parameters
    ----------
    total : int
        Runs in the campaign.
    done : int
        Runs already finished (resumed from the journal).
    stream : text stream
        Where it is written (standard error by default).
    """

    def __init__(self, total: int, done: int, stream: TextIO = sys.stderr) -> None:
        self.total, self.done, self.stream = total, done, stream
        self.start = time.monotonic()
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._fresh = 0
        self._last_tenth = -1

    def step(self) -> None:
        """One more run finished."""
        self.done += 1
        self._fresh += 1
        frac = self.done / self.total if self.total else 1.0
        tenth = int(frac * 10)
        if not self.tty and tenth == self._last_tenth and self.done != self.total:
            return
        self._last_tenth = tenth
        elapsed = time.monotonic() - self.start
        rate = self._fresh / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        bar = "#" * int(frac * 30)
        text = (f"campaign: [{bar:<30}] {self.done}/{self.total} runs, {elapsed:.1f} s"
                + (f", {eta:.0f} s left" if math.isfinite(eta) and self.done < self.total else ""))
        self.stream.write(("\r" + text + "   ") if self.tty else text + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_campaign(camp: Campaign, *, workers: int = 1, scheduler: str | None = None,
                 connect_timeout_s: float = 10.0, fresh: bool = False,
                 progress: TextIO | None = sys.stderr,
                 on_start: Callable[[int, int], None] | None = None,
                 on_row: Callable[[dict[str, Any]], None] | None = None,
                 ) -> list[dict[str, Any]]:
    """Run (or resume) a campaign; returns every row, sorted by sample index and kind.

    Parameters
    ----------
    camp : Campaign
        Settings and output directory.
    workers : int
        Local processes (1: in this process); ignored with ``scheduler``.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler to run the tasks on.
    connect_timeout_s : float
        How long to try to reach ``scheduler``, s.
    fresh : bool
        Discard an earlier journal in the output directory instead of resuming it.
    progress : text stream, optional
        Where the progress bar goes (``None``: nowhere).
    on_start : callable, optional
        Called with (runs in all, runs already done) once the banks are designed and the
        scheduler reached, before the first run.
    on_row : callable, optional
        Called with each new row after it is journaled (tests use it to interrupt).

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C; every row finished before it is in the journal.
    """
    client = connect(scheduler, connect_timeout_s) if scheduler is not None else None
    try:
        return _run(camp, client, workers, fresh, progress, on_start, on_row)
    finally:
        if client is not None:
            client.close()


def _run(camp: Campaign, client: Any, workers: int, fresh: bool, progress: TextIO | None,
         on_start: Callable[[int, int], None] | None,
         on_row: Callable[[dict[str, Any]], None] | None) -> list[dict[str, Any]]:
    camp.out_dir.mkdir(parents=True, exist_ok=True)
    banks: dict[str, dict[str, Any]] = {}
    for kind in camp.kinds:
        banks[kind], camp.bank_files[kind] = design_kind(camp.cfg, kind, camp.out_dir)
    hashes = {k: b.get("content_hash") for k, b in banks.items()}
    if fresh:
        camp.journal_path.unlink(missing_ok=True)
    done = camp.read_journal(hashes)
    camp.start_journal(fresh=False)
    tasks = camp.tasks()
    todo = [t for t in tasks if (t.index, t.kind) not in done]
    margins = point_margins(banks["dnrc"]) if "dnrc" in banks else ()
    ctx = CampaignContext(camp.cfg, banks, _profile(camp.profile_name),
                          tuple(_disturbances(camp.disturb)), camp.duration_s, margins,
                          camp.identify)
    if on_start is not None:
        on_start(len(tasks), len(tasks) - len(todo))
    bar = Progress(len(tasks), len(tasks) - len(todo), progress) if progress else None
    if todo:
        if client is not None:
            results: Iterable[dict[str, Any]] = _dask(client, ctx, todo)
        elif workers <= 1 or len(todo) == 1:
            results = _serial(ctx, todo)
        else:
            results = _pool(ctx, todo, min(workers, len(todo)))
        with open(camp.journal_path, "a", encoding="utf-8") as journal:
            for row in results:
                journal.write(json.dumps(row, sort_keys=True) + "\n")
                journal.flush()
                done[(row["index"], row["controller"])] = row
                if bar:
                    bar.step()
                if on_row is not None:
                    on_row(row)
    order = {k: i for i, k in enumerate(camp.kinds)}
    return sorted((done[(t.index, t.kind)] for t in tasks),
                  key=lambda r: (r["index"], order[r["controller"]]))


def _profile(name: str) -> Any:
    from aero_rt.runtime.profiles import make_profile

    return make_profile(name)


def _disturbances(specs: Sequence[str]) -> list[Any]:
    from aero_rt.runtime.profiles import parse_disturbances

    return list(parse_disturbances(list(specs)) or []) if specs else []


# --------------------------------------------------------------------------- aggregates


def _correlation(rows: Sequence[Mapping[str, Any]], key: str) -> tuple[str, float] | None:
    """The spread parameter whose factor correlates most with ``key`` over clean runs."""
    clean = [r for r in rows if r["clean"] and math.isfinite(r[key])]
    if len(clean) < CORRELATION_MIN_RUNS:
        return None
    y = np.array([r[key] for r in clean])
    if np.std(y) == 0.0:
        return None
    best: tuple[str, float] | None = None
    for name in clean[0]["factors"]:
        x = np.array([r["factors"][name] for r in clean])
        if np.std(x) == 0.0:
            continue
        r_xy = float(np.corrcoef(x, y)[0, 1])
        if best is None or abs(r_xy) > abs(best[1]):
            best = (name, r_xy)
    return best


def _spread(values: Iterable[float]) -> dict[str, float]:
    """median / p90 / p95 / max by nearest rank (``nan`` without values)."""
    vals = list(values)
    return {"median": nearest_rank(vals, 50), "p90": nearest_rank(vals, 90),
            "p95": nearest_rank(vals, 95), "max": max(vals) if vals else math.nan}


def summarize_kind(rows: Sequence[Mapping[str, Any]], disturbed: bool = True) -> dict[str, Any]:
    """Aggregates of one kind's rows (SI; see the module docstring).

    ``disturbed``: the scenario has a push, so a recovery is measured (a tripped run's
    recovery then ranks worst; without a push there is none to rank).
    """
    n = len(rows)

    def pct(key: str) -> float:
        return 100.0 * sum(bool(r[key]) for r in rows) / n if n else math.nan

    def worst(key: str) -> list[float]:  # a tripped run ranks worst
        return [float(r[key]) if r["clean"] else math.inf for r in rows]

    out: dict[str, Any] = {"samples": n, "clean_pct": pct("clean"), "bounded_pct": pct("bounded"),
                           "contact_pct": pct("contact")}
    for axis in ("pitch", "yaw"):
        out[f"{axis}_iae_rad_s"] = _spread(worst(f"{axis}_iae_rad_s"))
        rec = [v for v in worst(f"{axis}_recovery_s") if disturbed and not math.isnan(v)]
        out[f"{axis}_recovery_s"] = {"median": nearest_rank(rec, 50), "p90": nearest_rank(rec, 90)}
        for key in (f"{axis}_overshoot_pct", f"{axis}_settling_s", f"{axis}_end_error_rad"):
            out[key] = _spread(v for v in worst(key) if not math.isnan(v))
        corr = _correlation(rows, f"{axis}_iae_rad_s")
        out[f"{axis}_iae_correlation"] = (None if corr is None
                                          else {"parameter": corr[0], "r": corr[1]})
    flying = [float(r["max_abs_pitch_rad"]) for r in rows
              if not math.isnan(float(r["max_abs_pitch_rad"]))]
    out["max_abs_pitch_rad"] = max(flying) if flying else math.nan
    gaps = [r for r in rows if not math.isnan(float(r["nu_gap"]))]
    out["nu_gap"] = None if not gaps else {
        **_spread(float(r["nu_gap"]) for r in gaps),
        "b_min": min(float(r["nu_gap_b"]) for r in gaps),
        "covered_pct": 100.0 * sum(bool(r["covered"]) for r in gaps) / len(gaps)}
    if rows and "identified" in rows[0]:
        out["identified"] = summarize_identified(rows)
    return out


def summarize_identified(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``--identify``: how often and by how much the design at the identified plant beats
    the nominal design, over one kind's rows.

    A plant is a win when the identified design's IAE is no worse than the nominal's on
    both axes (a tripped run is worse than any clean one; two trips tie). The gain on an
    axis is ``1 - identified / nominal`` (a fraction of the nominal IAE; its median over
    the plants where both runs are clean).
    """
    n = len(rows)

    def iae(r: Mapping[str, Any], axis: str) -> float:
        return float(r[f"{axis}_iae_rad_s"]) if r["clean"] else math.inf

    out: dict[str, Any] = {"samples": n}
    both = [True] * n
    for axis in ("pitch", "yaw"):
        no_worse = [iae(r["identified"], axis) <= iae(r, axis) for r in rows]
        both = [a and b for a, b in zip(both, no_worse, strict=True)]
        gains = [1.0 - iae(r["identified"], axis) / iae(r, axis) for r in rows
                 if r["clean"] and r["identified"]["clean"] and iae(r, axis) > 0.0]
        out[axis] = {"wins": sum(no_worse), "median_gain": nearest_rank(gains, 50),
                     "worst_gain": min(gains) if gains else math.nan,
                     "iae_rad_s": _spread(iae(r["identified"], axis) for r in rows)}
    out["wins_both"] = sum(both)
    out["wins_both_pct"] = 100.0 * sum(both) / n if n else math.nan
    out["clean_pct"] = 100.0 * sum(bool(r["identified"]["clean"]) for r in rows) / n if n \
        else math.nan
    errs = [float(r["identified"]["fit_error"]) for r in rows]
    out["fit_error_max"] = max(errs) if errs else math.nan
    settings = [str(r["identified"].get("controller_plant")) for r in rows]
    out["designed_with"] = {k: settings.count(k) for k in sorted(set(settings))}
    return out


def _deg(v: float, digits: int = 1) -> str:
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "trip"
    return f"{math.degrees(v):.{digits}f}"


def _sec(v: float) -> str:
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "not back"
    return f"{v:.2f}"


def _settle(v: float) -> str:
    return "not settled" if math.isinf(v) else _sec(v)


def _pct(v: float) -> str:
    if math.isnan(v):
        return "-"
    return "trip" if math.isinf(v) else f"{v:.1f}"


def _three(d: Mapping[str, float], fmt: Callable[[float], str],
           keys: tuple[str, ...] = ("median", "p95", "max")) -> str:
    return " / ".join(fmt(d[k]) for k in keys)


def format_table(camp: Campaign, summary: Mapping[str, Mapping[str, Any]]) -> str:
    """The side-by-side tables (Markdown) with their header and definitions; degrees here."""
    cfg = camp.cfg
    dist = ", ".join(camp.disturb) or "none"
    lines = [
        f"campaign: {camp.samples} plants ({describe_spreads(camp.spreads)}; seed {camp.seed}), "
        f"flown with the banks designed for the nominal [plant]; scenario: {camp.profile_name} "
        f"profile, disturbance {dist}, {camp.duration_s:g} s, lockstep sim",
        "",
        "| controller | samples | clean (%) | bounded (%) | end-stop contact (%) | pitch IAE "
        "median / p90 / p95 / max (deg s) | yaw IAE median / p90 / p95 / max (deg s) | pitch "
        "recovery median / p90 (s) | max abs pitch (deg) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    all4 = ("median", "p90", "p95", "max")
    for kind, s in summary.items():
        pi, yi, pr = s["pitch_iae_rad_s"], s["yaw_iae_rad_s"], s["pitch_recovery_s"]
        lines.append(
            f"| {kind} | {s['samples']} | {s['clean_pct']:.1f} | {s['bounded_pct']:.1f} | "
            f"{s['contact_pct']:.1f} | {_three(pi, _deg, all4)} | {_three(yi, _deg, all4)} "
            f"| {_sec(pr['median'])} / {_sec(pr['p90'])} | {_deg(s['max_abs_pitch_rad'])} |")
    lines += [
        "",
        "| controller | pitch / yaw worst overshoot, median / p95 / max (%) | pitch / yaw "
        "worst 2 % settling, median / p95 / max (s) | pitch / yaw end error, median / p95 / "
        "max (deg) | nu-gap to the design plant, median / p95 / max, against b | plants "
        "inside b (%) |",
        "|---|---|---|---|---|---|",
    ]
    for kind, s in summary.items():
        gap = s["nu_gap"]
        gap_text = ("- (a baseline: no certificate)" if gap is None else
                    f"{_three(gap, lambda v: f'{v:.3f}')} against b >= {gap['b_min']:.3f}")
        inside = "-" if gap is None else f"{gap['covered_pct']:.1f}"
        lines.append(
            f"| {kind} | {_three(s['pitch_overshoot_pct'], _pct)}; "
            f"{_three(s['yaw_overshoot_pct'], _pct)} | {_three(s['pitch_settling_s'], _settle)}; "
            f"{_three(s['yaw_settling_s'], _settle)} | "
            f"{_three(s['pitch_end_error_rad'], lambda v: _deg(v, 2))}; "
            f"{_three(s['yaw_end_error_rad'], lambda v: _deg(v, 2))} | {gap_text} | {inside} |")
    ident = {k: s["identified"] for k, s in summary.items() if "identified" in s}
    if ident:
        lines += [
            "",
            "identified: per plant, the identification experiment flown on it "
            f"({IDENT_DURATION_S:g} s, lockstep), eq. (14) fitted ({IDENT_MAX_WINDOWS} "
            "windows), each kind designed for the fitted plant (the DNRC with [design] "
            f"controller_plant = {cfg.design.controller_plant}, its u_eq and decoupler "
            "always the fitted plant's; a baseline at the fitted plant), flown in the same "
            "scenario",
            "",
            "| controller | no worse on both axes (plants, %) | no worse on pitch / yaw | "
            "median gain pitch / yaw (%) | worst gain pitch / yaw (%) | identified pitch IAE "
            "median / p95 / max (deg s) | identified yaw IAE median / p95 / max (deg s) | "
            "largest fit error (%) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for kind, d in ident.items():
            p, y = d["pitch"], d["yaw"]
            lines.append(
                f"| {kind} | {d['wins_both']} of {d['samples']} ({d['wins_both_pct']:.1f}) | "
                f"{p['wins']} / {y['wins']} | {100 * p['median_gain']:+.1f} / "
                f"{100 * y['median_gain']:+.1f} | {100 * p['worst_gain']:+.1f} / "
                f"{100 * y['worst_gain']:+.1f} | {_three(p['iae_rad_s'], _deg)} | "
                f"{_three(y['iae_rad_s'], _deg)} | {100 * d['fit_error_max']:.2f} |")
        if "dnrc" in ident:
            counts = ident["dnrc"]["designed_with"].items()
            lines.append("the identified DNRC's controllers designed with ([design] "
                         "controller_plant, or select's choice), plants: "
                         + ", ".join(f"{k} {n}" for k, n in counts))
        lines.append(IDENTIFY_TEXT)
    lines += ["", BOUNDED_TEXT,
              CONTACT_TEXT.format(stop=cfg.sim.pitch_limit_deg,
                                  soft=cfg.safety.pitch_soft_limit_deg),
              QUANTILE_TEXT, TRANSIENT_TEXT, NU_GAP_TEXT]
    corr = []
    for kind, s in summary.items():
        for axis in ("pitch", "yaw"):
            c = s[f"{axis}_iae_correlation"]
            if c is not None:
                corr.append(f"{kind} {axis} {c['parameter']} (r = {c['r']:+.2f})")
    if corr:
        lines.append("IAE's most correlated parameter over the clean runs: " + "; ".join(corr))
    lines.append(tuning_note(camp.cfg, list(summary)))
    return "\n".join(lines)


# --------------------------------------------------------------------------- outputs


def plain(obj: Any) -> Any:
    """JSON-safe: ``nan`` as null, ``inf`` as ``"inf"``, numpy scalars as Python numbers."""
    if isinstance(obj, Mapping):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return None if math.isnan(f) else ("inf" if f == math.inf else
                                           "-inf" if f == -math.inf else f)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def campaign_json(camp: Campaign, rows: Sequence[Mapping[str, Any]],
                  summary: Mapping[str, Any], banks: Mapping[str, Any]) -> str:
    """The JSON file's text: sorted keys, no timings, no output-directory paths."""
    rel = {k: f"banks/{k}.json" for k in camp.kinds}
    replay = shlex.join(["aero-rt", *camp.replay_args("URL", "banks/KIND.json")])
    body = {
        "campaign": {**camp.manifest(), "samples": camp.samples, "controllers": list(camp.kinds),
                     "banks": {k: {"file": rel[k], "content_hash": banks[k]} for k in camp.kinds},
                     "replay": replay + " (from the output directory; URL: a sample's "
                     "driver, KIND: its controller)",
                     "definitions": {"bounded": BOUNDED_TEXT, "quantiles": QUANTILE_TEXT,
                                     "end_stop_contact": CONTACT_TEXT.format(
                                         stop=camp.cfg.sim.pitch_limit_deg,
                                         soft=camp.cfg.safety.pitch_soft_limit_deg),
                                     "note": tuning_note(camp.cfg, camp.kinds)}},
        "summary": summary,
        "samples": [{**{k: v for k, v in r.items() if k != "bank_hash"},
                     "driver": camp.driver_url(r)} for r in rows],
    }
    return json.dumps(plain(body), sort_keys=True, indent=1, allow_nan=False) + "\n"


CSV_FIGURES: tuple[tuple[str, str, float], ...] = (
    # (csv column, row key, factor to the CSV's unit)
    ("pitch_iae_deg_s", "pitch_iae_rad_s", 180.0 / math.pi),
    ("yaw_iae_deg_s", "yaw_iae_rad_s", 180.0 / math.pi),
    ("pitch_end_error_deg", "pitch_end_error_rad", 180.0 / math.pi),
    ("yaw_end_error_deg", "yaw_end_error_rad", 180.0 / math.pi),
    ("pitch_recovery_s", "pitch_recovery_s", 1.0),
    ("yaw_recovery_s", "yaw_recovery_s", 1.0),
    ("pitch_overshoot_pct", "pitch_overshoot_pct", 1.0),
    ("yaw_overshoot_pct", "yaw_overshoot_pct", 1.0),
    ("pitch_settling_s", "pitch_settling_s", 1.0),
    ("yaw_settling_s", "yaw_settling_s", 1.0),
    ("max_abs_pitch_deg", "max_abs_pitch_rad", 180.0 / math.pi),
    ("nu_gap", "nu_gap", 1.0),
    ("nu_gap_b", "nu_gap_b", 1.0),
)

#: the row keys of :data:`CSV_FIGURES` that are the plant's (:func:`plant_nu_gap`), not the
#: run's (:func:`run_figures`)
PLANT_FIGURES: tuple[str, ...] = ("nu_gap", "nu_gap_b")

#: ``--identify``'s CSV columns: (column, figure of the row / of its identified run, factor)
CSV_IDENTIFY: tuple[tuple[str, str, str, float], ...] = (
    ("iae_pitch_nominal", "nominal", "pitch_iae_rad_s", 180.0 / math.pi),
    ("iae_pitch_identified", "identified", "pitch_iae_rad_s", 180.0 / math.pi),
    ("iae_yaw_nominal", "nominal", "yaw_iae_rad_s", 180.0 / math.pi),
    ("iae_yaw_identified", "identified", "yaw_iae_rad_s", 180.0 / math.pi),
    ("clean_identified", "identified", "clean", 1.0),
    ("fit_error_pct", "identified", "fit_error", 100.0),
)


def samples_csv(camp: Campaign, rows: Sequence[Mapping[str, Any]]) -> str:
    """The per-sample CSV: parameters (factors on ``[plant]``), figures (degrees, s) and the
    ``aero-rt run`` command that replays the row."""
    names = [n for n in PLANT_NAMES if n in camp.spreads]
    ident = CSV_IDENTIFY if camp.identify else ()
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "controller", "sim_seed", *[f"scale_{n}" for n in names], "clean",
                "bounded", "contact", *[c for c, _, _ in CSV_FIGURES],
                *[c for c, _, _, _ in ident], "reason", "command"])
    for r in rows:
        w.writerow([r["index"], r["controller"], r["sim_seed"],
                    *[repr(float(r["factors"][n])) for n in names],
                    int(r["clean"]), int(r["bounded"]), int(r["contact"]),
                    *[repr(float(r[key]) * k) for _, key, k in CSV_FIGURES],
                    *[repr(float((r if run == "nominal" else r[run])[key]) * k)
                      for _, run, key, k in ident],
                    r["reason"], camp.replay_command(r)])
    return buf.getvalue()


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def plot_iae(camp: Campaign, rows: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """A PNG of both axes per controller: the pitch and yaw IAE distributions (box plot and
    every clean sample, each box labelled with its median and p5-p95 spread) and the
    pitch against the yaw IAE of every clean sample; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    rng = np.random.default_rng(0)
    clean = {k: [r for r in rows if r["controller"] == k and r["clean"]] for k in camp.kinds}
    for ax, axis in zip(axes[:2], ("pitch", "yaw"), strict=True):
        data, labels = [], []
        for kind in camp.kinds:
            mine = [r for r in rows if r["controller"] == kind]
            vals = [math.degrees(r[f"{axis}_iae_rad_s"]) for r in clean[kind]]
            trips = len(mine) - len(vals)
            data.append(vals)
            spread = (f"\nmedian {nearest_rank(vals, 50):.0f}, p5-p95 "
                      f"{nearest_rank(vals, 5):.0f}-{nearest_rank(vals, 95):.0f}"
                      if vals else "")
            labels.append(kind + spread + (f"\n({trips} tripped)" if trips else ""))
        ax.bxp([{"med": nearest_rank(v, 50), "q1": nearest_rank(v, 25),
                 "q3": nearest_rank(v, 75), "whislo": nearest_rank(v, 5),
                 "whishi": nearest_rank(v, 95), "fliers": []} for v in data],
               showfliers=False)  # nearest-rank quantiles, as in the table
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
        for i, vals in enumerate(data, start=1):
            ax.plot(i + 0.08 * rng.standard_normal(len(vals)), vals, ".", alpha=0.35, ms=4)
        ax.set_title(f"{axis} IAE over {camp.samples} perturbed plants")
        ax.set_ylabel("IAE (deg s)")
        ax.grid(True, axis="y", alpha=0.3)
    ax = axes[2]
    for kind in camp.kinds:
        px = [math.degrees(r["pitch_iae_rad_s"]) for r in clean[kind]]
        yy = [math.degrees(r["yaw_iae_rad_s"]) for r in clean[kind]]
        ax.plot(px, yy, ".", alpha=0.5, ms=5, label=kind)
    ax.set_xlabel("pitch IAE (deg s)")
    ax.set_ylabel("yaw IAE (deg s)")
    ax.set_title("both axes, every clean sample")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"{camp.profile_name} profile, {camp.duration_s:g} s; box: median, "
                 "quartiles, whiskers p5-p95 (nearest rank)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_outputs(camp: Campaign, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Write ``campaign.json``, ``samples.csv``, ``table.md`` and ``iae.png``; returns the
    summary by kind."""
    from aero_rt.controllers.bankfile import load_bank

    summary = {k: summarize_kind([r for r in rows if r["controller"] == k], bool(camp.disturb))
               for k in camp.kinds}
    banks = {k: load_bank(camp.bank_files[k]).data.get("content_hash") for k in camp.kinds}
    out = camp.out_dir
    write_atomic(out / "campaign.json", campaign_json(camp, rows, summary, banks))
    write_atomic(out / "samples.csv", samples_csv(camp, rows))
    write_atomic(out / "table.md", format_table(camp, summary) + "\n")
    plot_iae(camp, rows, out / "iae.png")
    return summary
