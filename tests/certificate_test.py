"""The certificate of the loop that flies (aero_rt.controllers.certificate) and the bank loader's
checks before a bank flies (aero_rt.controllers.bankfile).

Golden values: issue 22's independent computation of the paper's bank (b of the flown
loop, with the static decoupler, 0.373-0.398 over +-50 deg of pitch; b of the loop
without it 0.250 / 0.270 at the two points).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aero_rt.controllers.bankfile import check_bank_data, content_hash, load_bank, save_bank
from aero_rt.controllers.certificate import flown_shaped_plant
from aero_rt.controllers.design import design, design_bank
from aero_rt.controllers.errors import BankFileError
from aero_rt.controllers.statespace import StateSpace, assemble, series

from aero_rt.cli import main
from aero_rt.model.config import load_config, parse_config

CFG = load_config()


@pytest.fixture(scope="module")
def bank() -> dict[str, Any]:
    return design_bank(CFG)


def _rehashed(data: dict[str, Any]) -> dict[str, Any]:
    d = copy.deepcopy(data)
    d["content_hash"] = content_hash(d)
    return d


def test_b_min_of_the_flown_loop_over_the_scheduled_range(bank: dict[str, Any]) -> None:
    cert = bank["certificate"]
    assert cert["range_deg"] == [-50.0, 50.0] and cert["decouple"] == "static"
    grid = np.array(cert["grid_deg"])
    assert grid[0] == -50.0 and grid[-1] == 50.0 and len(grid) == len(cert["b"]) == 101
    assert 0.37 <= cert["b_min"] <= 0.40  # issue 22: 0.373-0.398 with the decoupler
    assert max(cert["b"]) <= 0.40
    assert cert["b_min"] == min(cert["b"]) and cert["below_floor"] is False
    assert cert["b_min_at_deg"] == grid[int(np.argmin(cert["b"]))]


def test_without_the_decoupler_b_at_the_points_is_the_designed_loops() -> None:
    cfg = parse_config('[bank]\ndecouple = "none"\n')
    cert = design_bank(cfg)["certificate"]
    assert cert["b_points"] == pytest.approx([0.250, 0.270], abs=5e-4)  # issue 22
    assert cert["below_floor"] is True and cert["b_min"] < 0.3
    gap = cert["nu_gaps"][0]
    assert gap["covered"] == [False, False] and gap["nu_gap"][0] > max(gap["b"])


def test_flown_shaped_plant_without_decoupler_is_the_designed_shaped_plant() -> None:
    cfg = parse_config('[bank]\ndecouple = "none"\n')
    b = design(cfg)
    w = np.logspace(-2, 3, 50)
    for p in b.points:
        flown = flown_shaped_plant(cfg.plant, p.theta_eq, cfg, b.pairing)
        assert np.allclose(flown.freqresp(w), p.shaped.freqresp(w), rtol=1e-9, atol=0.0)
    dec = flown_shaped_plant(CFG.plant, b.points[0].theta_eq, CFG, b.pairing)
    assert not np.allclose(dec.freqresp(w), b.points[0].shaped.freqresp(w), rtol=1e-3)


def test_sampled_phase_margin_is_below_the_continuous(bank: dict[str, Any]) -> None:
    """The hold and the discrete controller cost phase: on every channel of every point."""
    for m in bank["certificate"]["margins"]:
        for c, s in zip(m["continuous"]["channels"], m["sampled"]["channels"], strict=True):
            assert c["channel"] == s["channel"]
            assert s["phase_margin_deg"] < c["phase_margin_deg"]
            assert s["disk_margin"] < c["disk_margin"]
    pitch2 = bank["certificate"]["margins"][1]
    # issue 22: 51.0 deg continuous, 41.2 sampled (its loop had the yaw loop open)
    assert pitch2["continuous"]["channels"][0]["phase_margin_deg"] == pytest.approx(51.0, abs=0.5)
    assert pitch2["sampled"]["channels"][0]["phase_margin_deg"] == pytest.approx(41.2, abs=0.5)


def test_disk_margin_is_python_controls() -> None:
    import control
    from aero_rt.controllers.certificate import disk_margin

    w = np.logspace(-2, 2, 400)
    for L in (control.tf([2.0], [1.0, 1.0, 0.5]), control.tf([30.0, 3.0], [1.0, 4.0, 0.0])):
        assert disk_margin(L(1j * w)) == pytest.approx(control.disk_margins(L, w), rel=1e-9)


def test_json_report_has_the_certificate(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b.json"
    assert main(["design", "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    cert = rep["certificate"]
    for key in ("b_min", "b_min_at_deg", "grid_deg", "b", "b_points", "nu_gaps", "margins",
                "b_floor", "below_floor", "stable", "coordinates", "loop", "warnings"):
        assert key in cert, key
    for m in cert["margins"]:
        for kind in ("continuous", "sampled"):
            names = [c["channel"] for c in m[kind]["channels"]]
            assert names == ["pitch", "yaw"]
            for c in m[kind]["channels"]:
                for key in ("gain_margin_db", "phase_margin_deg", "disk_margin"):
                    assert key in c
    assert json.loads(out.read_text())["certificate"] == cert  # stored in the bank file


def test_strict_refuses_a_design_below_the_floor(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "floor.toml"
    cfg.write_text("[design]\nb_floor = 0.5\n")
    out = tmp_path / "b.json"
    assert main(["design", "--config", str(cfg), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "BELOW THE FLOOR b_floor = 0.5" in text
    assert "warning: certificate: b_min = 0.373 at 0.0 deg" in text
    out.unlink()
    assert main(["design", "--config", str(cfg), "--out", str(out), "--strict"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "design --strict: refused, b_min = 0.373 at 0.0 deg is below [design] b_floor = 0.5" \
        in err
    assert not out.exists()
    assert main(["design", "--out", str(out), "--strict"]) == 0  # the paper's is above 0.3


def test_baseline_certificate_has_sampled_margins_and_no_b() -> None:
    for kind in ("lqri", "pid"):
        cert = design_bank(CFG, method=kind)["certificate"]
        assert cert["kind"] == kind and cert["b_min"] is None and "DNRC" in cert["b_note"]
        assert cert["stable"] == [True, True]
        for m in cert["margins"]:
            assert "continuous" not in m
            assert [c["channel"] for c in m["sampled"]["channels"]] == ["pitch", "yaw"]
            assert all(c["phase_margin_deg"] > 0 for c in m["sampled"]["channels"])


# ------------------------------------------------------------------ the loader's checks


def test_the_papers_bank_passes(tmp_path: Path, bank: dict[str, Any]) -> None:
    p = save_bank(tmp_path / "bank.json", bank)
    assert load_bank(p, expected_period_s=0.02)["certificate"]["b_min"] == bank[
        "certificate"]["b_min"]


def _move_weight_pole(data: dict[str, Any], z: float) -> dict[str, Any]:
    """Point 0's pitch weight with its integrator (z = 1) moved to ``z``, and the stored
    products (the simplified element, the full K_f) rebuilt from the factors, so that only
    the stability check can tell."""
    d = copy.deepcopy(data)
    T = d["period_s"]
    pt = d["points"][0]
    fac = pt["factors"]
    W = StateSpace.from_dict(fac["weights"][0], T)
    vals, vecs = np.linalg.eig(W.A)
    k = int(np.argmin(np.abs(vals - 1.0)))
    assert abs(vals[k] - 1.0) < 1e-9
    vals[k] = z
    A = np.real(vecs @ np.diag(vals) @ np.linalg.inv(vecs))
    W2 = StateSpace(A, W.B, W.C, W.D, T)
    fac["weights"][0].update(W2.to_dict())
    inf = StateSpace.from_dict(fac["inf_simplified"][0], T)
    pt["simplified"][0].update(series(inf, W2).to_dict())
    ws = [StateSpace.from_dict(w, T) for w in fac["weights"]]
    Kd = assemble(tuple((w["input"], w["output"], s) for w, s in zip(
        fac["weights"], ws, strict=True)), 2, 2)
    pt["full"] = series(StateSpace.from_dict(fac["inf_full"], T), Kd).to_dict()
    return _rehashed(d)


def test_a_weight_pole_outside_the_unit_circle_is_refused(bank: dict[str, Any]) -> None:
    with pytest.raises(BankFileError) as exc:
        check_bank_data(_move_weight_pole(bank, 1.3))
    msg = str(exc.value)
    assert "\n" not in msg
    assert "points[0].simplified[0] has a pole at |z| = 1.3, outside the unit circle" in msg
    check_bank_data(_move_weight_pole(bank, 1.0))  # the rebuilt products alone pass


def test_a_bank_claiming_instability_is_refused(bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["points"][1]["stable"] = False
    with pytest.raises(BankFileError, match=r"points\[1\] is marked unstable \(stable: False"):
        check_bank_data(_rehashed(d))
    d = copy.deepcopy(bank)
    d["certificate"]["stable"][0] = False
    with pytest.raises(BankFileError, match=r"points\[0\] is marked unstable .*certificate: "
                                            r"False"):
        check_bank_data(_rehashed(d))


def test_a_certificate_inconsistent_with_the_bank_is_refused(bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["certificate"]["b_points"][1] = 0.45
    with pytest.raises(BankFileError, match=r"certificate.b_points\[1\] is 0.45, recomputed "
                                            r"0.3979"):
        check_bank_data(_rehashed(d))
    d = copy.deepcopy(bank)
    d["certificate"]["b_min"] = 0.5
    with pytest.raises(BankFileError, match=r"certificate\.b_min is 0\.5, not the least of its b"):
        check_bank_data(_rehashed(d))
    d = copy.deepcopy(bank)
    del d["certificate"]
    with pytest.raises(BankFileError, match="certificate is missing"):
        check_bank_data(_rehashed(d))


def test_an_unstable_sampled_loop_is_refused(bank: dict[str, Any]) -> None:
    """Stable controllers, a plant they do not stabilise: the pitch motor 30 times weaker
    in the bank's config (the one the check linearises), the controllers unchanged."""
    d = copy.deepcopy(bank)
    d["config"]["plant"]["Kpp"] = bank["config"]["plant"]["Kpp"] / 30.0
    d["controller_plant"]["plant"] = dict(d["config"]["plant"])
    with pytest.raises(BankFileError, match=r"points\[1\]: the sampled closed loop with its "
                                            r"model at 57.3 deg is unstable"):
        check_bank_data(_rehashed(d))


def test_a_baseline_bank_is_checked_too() -> None:
    data = design_bank(CFG, method="pid")
    check_bank_data(data)
    d = copy.deepcopy(data)
    A = np.array(d["points"][0]["controller"]["A"])
    A[0, 0] = 1.3
    d["points"][0]["controller"]["A"] = A.tolist()
    with pytest.raises(BankFileError, match=r"points\[0\].controller has a pole at \|z\| = "):
        check_bank_data(_rehashed(d))


def test_an_old_bank_is_refused_with_the_command_to_regenerate(bank: dict[str, Any]) -> None:
    d = copy.deepcopy(bank)
    d["version"] = 3
    del d["certificate"]
    with pytest.raises(BankFileError, match=r"version is 3, this aero-rt reads version 4; "
                                            r"regenerate with `aero-rt design --out FILE`"):
        check_bank_data(_rehashed(d))


def test_grid_includes_the_points_inside_the_range() -> None:
    cfg = dataclasses.replace(CFG, design=dataclasses.replace(
        CFG.design, certificate_range_deg=(-60.0, 60.0), certificate_step_deg=7.0))
    from aero_rt.controllers.certificate import pitch_grid

    deg = np.degrees(pitch_grid(cfg))
    assert deg[0] == pytest.approx(-60.0) and deg[-1] == pytest.approx(60.0)
    assert any(math.isclose(t, 57.29577951308232) for t in deg)
    assert np.all(np.diff(deg) > 0)


def test_a_run_that_flies_another_loop_than_the_certified_one_says_so(
        bank: dict[str, Any], tmp_path: Path) -> None:
    """`aero-rt run --bank FILE` with a [bank] decoupler or feedforward other than the one
    the bank's certificate is of prints a warning; the certified settings print none."""
    from aero_rt.commands.run import bank_file_data, certificate_note

    data = bank_file_data(str(save_bank(tmp_path / "paper.json", bank)))
    assert certificate_note(data, CFG.bank) == ""
    other = dataclasses.replace(CFG.bank, decouple="none", u_eq="design")
    note = certificate_note(data, other)
    assert note.startswith("WARNING: this run flies a loop the bank's certificate does not cover")
    assert "decouple = 'none' (certified: 'static')" in note
    assert "u_eq = 'design' (certified: 'reference')" in note
