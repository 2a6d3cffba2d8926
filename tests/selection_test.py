"""``[design] controller_plant = "select"``: the candidate whose bank flies best on
``[plant]``'s model (aero_rt.analysis.selection)."""

from __future__ import annotations

import dataclasses
import math

import pytest
from aero_rt.controllers.bankfile import check_bank_data
from aero_rt.controllers.design import design, design_bank
from aero_rt.controllers.errors import DesignError

from aero_rt.analysis import selection
from aero_rt.model.config import load_config

CFG = load_config()


def test_table1_plant_is_the_papers_design_nothing_flown(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_flight(*_a: object, **_k: object) -> None:
        raise AssertionError("flown")

    monkeypatch.setattr(selection, "_fly", no_flight)
    assert CFG.design.controller_plant == "select"
    data = design_bank(CFG, select=selection.select_bank)
    paper = design_bank(dataclasses.replace(
        CFG, design=dataclasses.replace(CFG.design, controller_plant="plant")))
    assert [p["simplified"] for p in data["points"]] == [p["simplified"] for p in
                                                          paper["points"]]
    assert "selection" not in data["controller_plant"]


def test_select_flies_each_candidate_and_keeps_the_best_on_both_axes() -> None:
    """Stronger pitch motors (K_pp x 1.3): Algorithm 1 at the plant flies the pitch better
    than Table 1's controllers (the issue measured 103.5 against 119.7 deg s on the
    perturbed sim) and the yaw no worse, so it is chosen; the record holds every
    candidate's flight, and the bank is the chosen candidate's, with the select config."""
    cfg = dataclasses.replace(CFG, plant=CFG.plant.scaled(Kpp=1.3))
    data = design_bank(cfg, select=selection.select_bank)
    check_bank_data(data, cfg.period_s)  # a bank the loader takes
    rec = data["controller_plant"]
    sel = rec["selection"]
    assert rec["setting"] == "select" and set(sel["iae_rad_s"]) == {
        *selection.CANDIDATES, selection.REFERENCE}
    iae = {n: tuple(v) for n, v in sel["iae_rad_s"].items()}
    best = min(selection.CANDIDATES, key=lambda n: selection.selection_score(iae, n))
    assert sel["chosen"] == best == "plant"
    assert iae["plant"][0] < iae["table1"][0] and iae["plant"][1] <= iae["table1"][1]
    assert rec["used"] == "plant" and data["config"]["design"]["controller_plant"] == "select"
    chosen = design_bank(dataclasses.replace(
        cfg, design=dataclasses.replace(cfg.design, controller_plant="plant")))
    assert [p["simplified"] for p in data["points"]] == [p["simplified"] for p in
                                                          chosen["points"]]


def test_the_best_on_its_worse_axis_against_the_design_for_table1() -> None:
    def chosen(iae: dict[str, tuple[float, float]]) -> str:
        return min(selection.CANDIDATES, key=lambda n: selection.selection_score(iae, n))

    iae = {selection.REFERENCE: (1.0, 1.0), "table1": (1.001, 0.98), "plant": (0.5, 1.01),
           "shape": (0.9, 0.95)}
    assert chosen(iae) == "shape"  # better than the reference on both axes, by 5 % at worst
    iae["shape"] = (0.9, math.inf)  # a tripped flight never wins
    assert chosen(iae) == "table1"  # 0.1 % worse on pitch: the least bad
    iae["plant"] = (1.001, 0.9)
    assert chosen(iae) == "table1"  # a tie goes to the first in order


def test_design_alone_refuses_select_off_table1() -> None:
    cfg = dataclasses.replace(CFG, plant=CFG.plant.scaled(Kpp=1.1))
    with pytest.raises(DesignError, match="chooses among whole banks"):
        design(cfg)
