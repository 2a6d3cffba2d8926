"""The bank file: round trip, every refusal with its exact one-line message, ensure_bank's
cache."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import aero_rt.controllers.design as design_module
import numpy as np
import pytest
from aero_rt.controllers.bankcache import cache_dir, default_bank_path, ensure_bank
from aero_rt.controllers.bankfile import (
    BankData,
    check_bank_data,
    load_bank,
    save_bank,
)
from aero_rt.controllers.design import content_hash, design_bank
from aero_rt.controllers.errors import BankFileError, DesignError

from aero_rt.model.config import load_config, parse_config

CFG = load_config()
REGEN = "regenerate with `aero-rt design --out FILE`"


@pytest.fixture(scope="module")
def bank() -> dict[str, Any]:
    return design_bank(CFG)


def _write(path: Path, data: dict[str, Any], rehash: bool = True) -> Path:
    d = copy.deepcopy(data)
    if rehash:
        d["content_hash"] = content_hash(d)
    path.write_text(json.dumps(d))
    return path


def test_round_trip(tmp_path: Path, bank: dict[str, Any]) -> None:
    p = save_bank(tmp_path / "sub" / "bank.json", bank)
    b = load_bank(p, expected_period_s=0.02)
    assert isinstance(b, BankData)
    assert b.period_s == 0.02 and b.path == p
    assert b.theta_eq.tolist() == pytest.approx([-1.0, 1.0])
    assert b.pairing == ((0, 0), (1, 1)) and b.selection.tolist() == [[1, 0], [0, 1]]
    assert dict(b) == json.loads(p.read_text())  # a mapping of the file's dict
    assert b["content_hash"] == bank["content_hash"]
    k, j, K = b.points[1].simplified[0]
    assert (k, j) == (0, 0) and K.dt == 0.02
    assert np.array_equal(K.A, np.array(bank["points"][1]["simplified"][0]["A"]))
    assert b.points[0].full.n_inputs == 2 and b.points[0].full.n_outputs == 2
    assert list(tmp_path.joinpath("sub").iterdir()) == [p]  # no temporary left behind


def test_save_recomputes_the_hash(tmp_path: Path, bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["content_hash"] = "sha256:stale"
    d["warnings"] = ["edited"]
    load_bank(save_bank(tmp_path / "b.json", d))


def test_save_refuses_non_finite(tmp_path: Path, bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["points"][0]["eps_max"] = float("nan")
    with pytest.raises(BankFileError) as info:
        save_bank(tmp_path / "b.json", d)
    assert str(info.value) == (
        f"bank file {tmp_path / 'b.json'}: not written, the bank holds non-finite numbers "
        f"(NaN or inf); expected finite controllers"
    )
    assert not (tmp_path / "b.json").exists()


def _edit(key: str) -> Any:
    def set_format(d: dict[str, Any]) -> None:
        d["format"] = "other-bank"

    def set_version(d: dict[str, Any]) -> None:
        d["version"] = 1

    def no_factors(d: dict[str, Any]) -> None:
        del d["points"][1]["factors"]

    def tampered_weight(d: dict[str, Any]) -> None:  # the product no longer matches
        d["points"][0]["factors"]["weights"][1]["D"][0][0] *= 1.001

    def tampered_inf(d: dict[str, Any]) -> None:
        d["points"][1]["factors"]["inf_full"]["C"][0][0] += 0.01

    def proper_weight(d: dict[str, Any]) -> None:
        d["points"][0]["factors"]["weights"][0]["D"] = [[0.0]]

    def bad_b(d: dict[str, Any]) -> None:
        d["points"][1]["simplified"][0]["B"] = d["points"][1]["simplified"][0]["B"][:-1]

    def bad_full_d(d: dict[str, Any]) -> None:
        d["points"][0]["full"]["D"] = [[0.0, 0.0]]

    def unsorted(d: dict[str, Any]) -> None:
        d["points"].reverse()

    def not_permutation(d: dict[str, Any]) -> None:
        d["pairing"] = [[0, 0], [1, 0]]

    def unpaired_element(d: dict[str, Any]) -> None:
        d["points"][0]["simplified"][1]["output"] = 0

    def short_u_eq(d: dict[str, Any]) -> None:
        d["points"][0]["u_eq"] = [6.7726]

    def no_points(d: dict[str, Any]) -> None:
        d["points"] = []

    def missing_continuous(d: dict[str, Any]) -> None:
        del d["points"][0]["full_continuous"]

    def cross_length(d: dict[str, Any]) -> None:
        d["points"][0]["cross_stable"] = [True]

    def no_controller_plant(d: dict[str, Any]) -> None:
        del d["controller_plant"]

    def controller_plant_differs(d: dict[str, Any]) -> None:  # 'plant' must be config.plant
        d["controller_plant"]["plant"]["Kpp"] *= 0.9

    def controller_plant_key(d: dict[str, Any]) -> None:
        del d["controller_plant"]["plant"]["Kpp"]

    def controller_plant_gaps(d: dict[str, Any]) -> None:
        d["controller_plant"]["nu_gap"] = [0.1]

    return {
        "format": set_format, "version": set_version, "dims_B": bad_b, "dims_D": bad_full_d,
        "unsorted": unsorted, "pairing": not_permutation, "unpaired": unpaired_element,
        "u_eq": short_u_eq, "no_points": no_points, "missing": missing_continuous,
        "cross": cross_length, "no_factors": no_factors, "tampered_weight": tampered_weight,
        "tampered_inf": tampered_inf, "proper_weight": proper_weight,
        "no_controller_plant": no_controller_plant,
        "controller_plant_differs": controller_plant_differs,
        "controller_plant_key": controller_plant_key,
        "controller_plant_gaps": controller_plant_gaps,
    }[key]


REFUSALS = [
    ("format", "format is 'other-bank', expected 'aero-rt-bank'"),
    ("version", "version is 1, this aero-rt reads version 4"),
    ("no_controller_plant", "controller_plant is not a record whose 'used' is 'plant' or "
                            "'table1'"),
    ("controller_plant_differs", "controller_plant.used is 'plant' but its parameters differ "
                                 "from config.plant"),
    ("controller_plant_key", "controller_plant.plant is not a table of config.plant's "
                             "parameters (positive numbers)"),
    ("controller_plant_gaps", "controller_plant.nu_gap is not a list of numbers, one per point "
                              "(or empty)"),
    ("no_factors", "points[1].factors is missing (a bank of an older aero-rt)"),
    ("tampered_weight", "points[0].simplified[1] differs from the product of its factors "
                        "(relative {rel}, expected <= 1e-06)"),
    ("tampered_inf", "points[1].full differs from the product of its factors "
                     "(relative {rel}, expected <= 1e-06)"),
    ("proper_weight", "points[0].factors.weights[0] is strictly proper, expected a biproper "
                      "weight (D != 0)"),
    ("dims_B", "points[1].simplified[0].B is {n1}x1, expected {n}x1"),
    ("dims_D", "points[0].full.D is 1x2, expected 2x2"),
    ("unsorted", "points are not sorted by theta_eq ascending"),
    ("pairing", "pairing is not a permutation"),
    ("unpaired", "points[0].simplified[1] is for (1, 0), not a paired element"),
    ("u_eq", "points[0].u_eq is 1x1, expected 1x2"),
    ("no_points", "points is empty, expected at least one equilibrium point"),
    ("missing", "points[0].full_continuous is missing"),
    ("cross", "points[0].cross_stable has not one entry per point"),
]


@pytest.mark.parametrize(("edit", "what"), REFUSALS, ids=[r[0] for r in REFUSALS])
def test_refusals_exact_message(tmp_path: Path, bank: dict[str, Any], edit: str, what: str) -> None:
    d = copy.deepcopy(bank)
    _edit(edit)(d)
    p = _write(tmp_path / "bank.json", d)
    n = len(bank["points"][1]["simplified"][0]["A"])
    with pytest.raises(BankFileError) as info:
        load_bank(p)
    if "{rel}" in what:  # the measured relative difference, a number above the tolerance
        head, tail = (re.escape(f"bank file {p}: {part}") if i == 0 else re.escape(part)
                      for i, part in enumerate(what.split("{rel}")))
        m = re.fullmatch(f"{head}([0-9.e+-]+){tail}; {re.escape(REGEN)}", str(info.value))
        assert m is not None, str(info.value)
        assert float(m.group(1)) > 1e-6
        return
    assert str(info.value) == f"bank file {p}: {what.format(n=n, n1=n - 1)}; {REGEN}"


def test_hash_mismatch_refused(tmp_path: Path, bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["points"][0]["simplified"][0]["D"][0][0] *= 1.0001
    p = _write(tmp_path / "bank.json", d, rehash=False)
    with pytest.raises(BankFileError) as info:
        load_bank(p)
    assert str(info.value) == (
        f"bank file {p}: content hash does not match its content (edited or corrupted); {REGEN}"
    )


def test_period_mismatch_refused(tmp_path: Path, bank: dict[str, Any]) -> None:
    p = save_bank(tmp_path / "bank.json", bank)
    with pytest.raises(BankFileError) as info:
        load_bank(p, expected_period_s=0.01)
    assert str(info.value) == (
        f"bank file {p}: designed for period 0.02 s, the loop runs at 0.01 s; {REGEN}"
    )


def test_missing_and_invalid_json(tmp_path: Path) -> None:
    with pytest.raises(BankFileError) as info:
        load_bank(tmp_path / "none.json")
    assert str(info.value) == f"bank file {tmp_path / 'none.json'}: not found; {REGEN}"
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(BankFileError) as info:
        load_bank(bad)
    assert str(info.value) == (
        f"bank file {bad}: not valid JSON (line 1: Expecting property name enclosed in double "
        f"quotes); {REGEN}"
    )


def test_non_finite_in_file_refused(tmp_path: Path, bank: dict[str, Any]) -> None:
    text = json.dumps(bank).replace('"eps_max": ', '"eps_max": NaN, "x": ', 1)
    p = tmp_path / "bank.json"
    p.write_text(text)
    with pytest.raises(BankFileError, match=r"holds non-finite numbers \(NaN or inf\)"):
        load_bank(p)


def test_bank_file_error_is_a_design_error() -> None:
    assert issubclass(BankFileError, DesignError) and issubclass(BankFileError, ValueError)


def test_check_bank_data_in_memory(bank: dict[str, Any]) -> None:
    b = check_bank_data(bank, expected_period_s=0.02)
    assert b.path is None and len(b.points) == 2


def test_ensure_bank_designs_once_and_caches(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    p = ensure_bank(CFG)
    assert p.parent == tmp_path / "cache" / "aero-rt" == cache_dir()
    assert p == default_bank_path(CFG) and p.name.startswith("bank-")
    load_bank(p, expected_period_s=0.02)

    def boom(cfg: Any) -> dict[str, Any]:
        raise AssertionError("redesigned although the cache is valid")

    monkeypatch.setattr(design_module, "design_bank", boom)
    assert ensure_bank(CFG) == p


def test_ensure_bank_new_config_new_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    other = parse_config("[design]\ngamma_factor = 1.05\n")
    assert ensure_bank(CFG) != ensure_bank(other)
    # sections the bank does not depend on do not change its name
    assert default_bank_path(parse_config("[loop]\nrt = \"none\"\n")) == default_bank_path(CFG)


def test_ensure_bank_redesigns_a_corrupt_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    p = default_bank_path(CFG)
    p.parent.mkdir(parents=True)
    p.write_text("{}")
    assert ensure_bank(CFG) == p
    load_bank(p)


def test_ensure_bank_explicit_path(tmp_path: Path, bank: dict[str, Any]) -> None:
    target = tmp_path / "mine.json"
    assert ensure_bank(CFG, target) == target  # missing: designed there
    load_bank(target)
    target.write_text("{}")
    with pytest.raises(BankFileError, match=r"format is None, expected 'aero-rt-bank'"):
        ensure_bank(CFG, target)  # the user's own file is never overwritten


def test_cache_dir_falls_back_to_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_dir() == tmp_path / ".cache" / "aero-rt"
