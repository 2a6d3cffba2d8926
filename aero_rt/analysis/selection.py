"""Where the DNRC's controllers are designed, chosen by flight (``[design] controller_plant =
"select"``, the default).

When ``[plant]`` is not Table 1 (an identified helicopter, say), three designs compete:

``table1``
    Table 1's controllers ``K_d``, ``K_inf`` (the loop the weights were chosen for) with
    ``[plant]``'s ``u_eq`` (eq. 19) and decoupler;
``plant``
    Algorithm 1 at ``[plant]``;
``shape``
    Algorithm 1 at ``[plant]`` with each weight scaled to keep Table 1's shaped gain at
    its crossover (:func:`aero_rt.controllers.design.loop_shape_scales`).

Each candidate's bank, and the reference (the bank designed for Table 1, ``u_eq`` and
decoupler included: what the weights give without ``[plant]``), flies the selection
scenario (:data:`SCENARIO`: the paper profile with the default push, 60 s, lockstep, no
sensor noise) on ``[plant]``'s model, with the config's ``[bank]``, ``[loop]`` and
``[safety]`` and the default ``[sim]`` (no ``[sim.scale]``: the model, not a perturbed
plant). The chosen candidate has the smallest ``max(IAE_pitch / IAE_pitch(reference),
IAE_yaw / IAE_yaw(reference))`` (a tripped flight scores ``inf``; the first in the order
above on a tie): the one predicted to beat the design for Table 1 by the most on its
worse axis. With ``[plant]`` = Table 1 the candidates are one design, the paper's, and
nothing is flown.

Why (docs/campaign.md, ``python -m benchmarks.controller_plant``): on 24 identified
perturbed plants no single candidate is no worse than the nominal bank on both axes on
nearly all of them under both shipped configurations (``table1`` with the paper's
weights, ``plant`` with the tuned ones), and which one wins depends on the weights and
the plant; the flight on the identified model picks it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from aero_rt.analysis.metrics import summarize
from aero_rt.analysis.scenario import simulate
from aero_rt.controllers.bankfile import content_hash, design_hash
from aero_rt.controllers.design import TABLE1, dnrc_bank
from aero_rt.model.config import SimConfig, config_to_dict
from aero_rt.runtime.profiles import make_profile, parse_disturbances

__all__ = ["CANDIDATES", "REFERENCE", "SCENARIO", "select_bank", "selection_score"]

#: the settings that compete, in tie-breaking order
CANDIDATES: tuple[str, ...] = ("table1", "plant", "shape")

#: the flight that chooses: (profile, disturbance spec, duration s)
SCENARIO: tuple[str, str, float] = ("paper", "17,pitch_torque,-3,0.5", 60.0)


#: the key of the reference flight (the bank designed for Table 1) in the record
REFERENCE = "reference"


def selection_score(iae: dict[str, tuple[float, float]], name: str) -> float:
    """``max`` over the axes of candidate ``name``'s IAE relative to :data:`REFERENCE`'s."""
    p, y = iae[name]
    p0, y0 = iae[REFERENCE]
    return max(p / p0, y / y0)


def _fly(cfg: Any, bank: dict[str, Any]) -> tuple[float, float]:
    """Pitch and yaw IAE (rad s) of ``bank`` in :data:`SCENARIO` on ``cfg.plant``'s model;
    ``inf`` for a flight that did not end cleanly."""
    profile, disturb, duration = SCENARIO
    model = dataclasses.replace(cfg, sim=SimConfig())
    res = simulate(model, bank, make_profile(profile), duration,
                   disturbances=parse_disturbances([disturb]) or [])
    if not res.clean:
        return math.inf, math.inf
    s = summarize(res.records, duration_s=duration)
    return float(s["pitch"].iae), float(s["yaw"].iae)


def select_bank(cfg: Any, blas_threads: int | None = 1) -> dict[str, Any]:
    """The bank file's content for ``controller_plant = "select"`` (see the module
    docstring): the chosen candidate's bank, its ``controller_plant`` record holding
    ``setting = "select"`` and ``selection`` (the scenario, the pitch and yaw IAE in rad s
    of each candidate and of the reference, and the chosen one), its config and hashes
    those of ``cfg``."""
    if cfg.design.controller_plant != "select" or cfg.plant == TABLE1:
        return dnrc_bank(cfg, blas_threads)
    banks: dict[str, dict[str, Any]] = {}
    iae: dict[str, tuple[float, float]] = {}
    table1 = dataclasses.replace(cfg, plant=TABLE1, design=dataclasses.replace(
        cfg.design, controller_plant="plant"))
    iae[REFERENCE] = _fly(cfg, dnrc_bank(table1, blas_threads))
    for name in CANDIDATES:
        ccfg = dataclasses.replace(
            cfg, design=dataclasses.replace(cfg.design, controller_plant=name))
        banks[name] = dnrc_bank(ccfg, blas_threads)
        iae[name] = _fly(ccfg, banks[name])
    chosen = min(CANDIDATES, key=lambda n: selection_score(iae, n))
    data = dict(banks[chosen])
    profile, disturb, duration = SCENARIO
    data["controller_plant"] = {
        **data["controller_plant"], "setting": "select",
        "selection": {"scenario": {"profile": profile, "disturb": disturb,
                                   "duration_s": duration},
                      "iae_rad_s": {n: [x if math.isfinite(x) else None for x in v]
                                    for n, v in iae.items()},
                      "chosen": chosen}}
    data["config"] = config_to_dict(cfg)
    data["design_hash"] = design_hash(cfg, "dnrc")
    data.pop("content_hash", None)
    data["content_hash"] = content_hash(data)
    return data
