"""Design plant versus flown plant ([sim.scale]) and ``aero-rt campaign``: spreads, seeds,
figures, resume, replay of a CSV row, and the same JSON on one process, a process pool and
a Dask cluster."""

from __future__ import annotations

import csv
import json
import math
import shlex
from pathlib import Path
from typing import Any

import aero_rt.controllers.design as design_module
import numpy as np
import pytest
from aero_rt.controllers.bankcache import ensure_bank
from aero_rt.drivers.registry import open_driver
from hosts import free_port

from aero_rt.analysis import campaign as cp
from aero_rt.analysis import campaign_report as crep
from aero_rt.analysis import campaign_runs as cr
from aero_rt.analysis import metrics
from aero_rt.analysis import spreads as sp
from aero_rt.analysis.selection import select_bank
from aero_rt.cli import main
from aero_rt.model.config import ConfigError, PlantScale, load_config, parse_config
from aero_rt.model.kinds import kind_names
from aero_rt.model.plant import PlantParams
from aero_rt.runtime.errors import AeroRtError
from aero_rt.runtime.faults import FAULT_PITCH_LIMIT
from aero_rt.runtime.loop import driver_context
from aero_rt.runtime.record import RECORD_DTYPE
from aero_rt.runtime.recorder import read_record

CFG = load_config()
#: a short scenario that still holds the default push (17 s) and its recovery
DURATION = "20"


# --------------------------------------------------------------------------- [sim.scale]


def test_plant_scale_has_one_factor_per_table1_parameter() -> None:
    assert [f for f in PlantScale.__dataclass_fields__] == [
        f for f in PlantParams.__dataclass_fields__]
    assert CFG.sim.scale.factors() == {}
    cfg = parse_config("[sim.scale]\nm = 1.1\nKpp = 0.9\n")
    assert cfg.sim.scale.factors() == {"Kpp": 0.9, "m": 1.1}
    assert cfg.plant == CFG.plant  # the design plant is untouched


@pytest.mark.parametrize(("text", "message"), [
    ("[sim.scale]\nm = -1.0\n",
     "config key 'sim.scale.m': expected a number > 0 and <= 1000, got -1.0"),
    ("[sim.scale]\nmass = 1.1\n", "config key 'sim.scale.mass': unknown key in [sim.scale]"),
    ("[sim.scale]\nJp = 'x'\n", "config key 'sim.scale.Jp': expected a number, got 'x'"),
])
def test_plant_scale_refused_in_one_line(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(text)
    assert str(exc.value).startswith(message)
    assert "\n" not in str(exc.value)


def test_sim_flies_config_scale_times_url_scale() -> None:
    cfg = parse_config("[sim.scale]\nm = 1.1\nJp = 0.8\n")
    d = open_driver("sim://?realtime=0&scale_m=1.5&scale_Bp=0.5", driver_context(cfg))
    p = d.params  # type: ignore[attr-defined]
    nominal = CFG.plant
    assert p.m == pytest.approx(nominal.m * 1.1 * 1.5, rel=1e-15)
    assert p.Jp == pytest.approx(nominal.Jp * 0.8, rel=1e-15)
    assert p.Bp == pytest.approx(nominal.Bp * 0.5, rel=1e-15)
    assert p.Kpp == nominal.Kpp
    assert open_driver("sim://?realtime=0").params == nominal  # type: ignore[attr-defined]


def test_sim_perturbation_reuses_the_bank_plant_change_redesigns(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    calls: list[Any] = []
    real = design_module.design_bank

    def counting(cfg: Any, *a: Any, **kw: Any) -> dict[str, Any]:
        calls.append(cfg.plant)
        return real(cfg, *a, **kw)

    monkeypatch.setattr(design_module, "design_bank", counting)
    nominal = ensure_bank(CFG)
    assert len(calls) == 1
    flown = parse_config("[sim]\nnoise_std_deg = 0.1\n[sim.scale]\nm = 1.2\nKpp = 0.8\n")
    assert design_module.design_hash(flown) == design_module.design_hash(CFG)
    assert ensure_bank(flown) == nominal and len(calls) == 1  # cached bank, no redesign
    changed = parse_config("[plant]\nm = 1.5\n")
    other = ensure_bank(changed, select=select_bank)
    assert other != nominal and len(calls) == 2 and calls[-1].m == 1.5


def _run_lines(capsys: pytest.CaptureFixture[str], *argv: str) -> list[str]:
    rc = main(["run", "--lockstep", "--no-telemetry", "--quiet", "--duration", "0.2",
               "--disturb", "none", *argv])
    assert rc == 0
    return capsys.readouterr().out.splitlines()


def test_run_says_when_the_flown_plant_differs(capsys: pytest.CaptureFixture[str],
                                               tmp_path: Path) -> None:
    note = "run: the flown plant differs from the bank's design plant"
    assert not [ln for ln in _run_lines(capsys) if note in ln]
    lines = [ln for ln in _run_lines(capsys, "--driver", "sim://?scale_Kpp=0.9") if note in ln]
    assert lines == [f"{note}: Kpp x0.9 (the bank is not redesigned for it)"]
    cfg = tmp_path / "c.toml"
    cfg.write_text("[sim.scale]\nm = 1.2\n")
    lines = [ln for ln in _run_lines(capsys, "--config", str(cfg), "--driver",
                                     "sim://?scale_m=0.5") if note in ln]
    assert lines == [f"{note}: m x0.6 (the bank is not redesigned for it)"]
    redesign = "run: the bank is designed for this config's [plant], not Table 1's"
    assert not [ln for ln in _run_lines(capsys, "--config", str(cfg)) if redesign in ln]
    cfg.write_text("[plant]\nm = 1.4\n")
    lines = _run_lines(capsys, "--config", str(cfg))
    assert [ln for ln in lines if redesign in ln] and not [ln for ln in lines if note in ln]


# --------------------------------------------------------------------------- spreads, seeds


def test_default_spread_is_20_percent_uniform_on_all_but_g() -> None:
    spreads = sp.parse_spreads(None)
    assert list(spreads) == [n for n in sp.PLANT_NAMES if n != "g"]
    assert set(spreads.values()) == {sp.Spread("uniform", 0.2)}
    s = sp.parse_spreads(["all=normal:0.05", "Kpp=uniform:0.3", "l=fixed", "g=uniform:0.01"])
    assert s["Kpp"] == sp.Spread("uniform", 0.3) and s["m"] == sp.Spread("normal", 0.05)
    assert "l" not in s and s["g"] == sp.Spread("uniform", 0.01)


@pytest.mark.parametrize("spec", ["m", "m=", "mass=uniform:0.1", "m=uniform:1.0",
                                  "m=uniform:0", "m=normal:0.4", "m=uniform", "m=lognormal:0.1",
                                  "m=uniform:x"])
def test_bad_spread_is_one_line_naming_it(spec: str) -> None:
    with pytest.raises(AeroRtError) as exc:
        sp.parse_spreads([spec])
    assert str(exc.value).startswith(f"--spread {spec!r}: expected PARAM=uniform:W")
    assert "\n" not in str(exc.value)


def test_draws_follow_their_distribution() -> None:
    rng = np.random.default_rng(1)
    u = np.array([sp.Spread("uniform", 0.2).draw(rng) for _ in range(4000)])
    assert u.min() >= 0.8 and u.max() <= 1.2
    assert u.min() < 0.81 and u.max() > 1.19 and abs(u.mean() - 1.0) < 0.01
    assert abs(u.std() - 0.4 / math.sqrt(12)) < 0.005
    n = np.array([sp.Spread("normal", 0.1).draw(rng) for _ in range(4000)])
    assert n.min() >= 0.7 and n.max() <= 1.3
    assert abs(n.mean() - 1.0) < 0.01 and abs(n.std() - 0.1) < 0.005


def test_a_sample_depends_on_the_seed_and_its_index_only() -> None:
    spreads = sp.parse_spreads(None)
    a = [sp.draw_sample(7, i, spreads) for i in range(5)]
    assert [sp.draw_sample(7, i, spreads) for i in range(3)] == a[:3]
    assert len({seed for seed, _ in a}) == 5
    assert sp.draw_sample(8, 0, spreads) != a[0]
    # the i-th child of SeedSequence(seed).spawn: the same stream, whatever N
    child = np.random.SeedSequence(7).spawn(5)[3]
    assert child.spawn_key == np.random.SeedSequence(7, spawn_key=(3,)).spawn_key


# --------------------------------------------------------------------------- figures


def test_nearest_rank_quantiles_rank_a_trip_worst() -> None:
    xs = [3.0, 1.0, 2.0, math.inf]
    assert metrics.nearest_rank(xs, 50) == 2.0
    assert metrics.nearest_rank(xs, 90) == math.inf
    assert metrics.nearest_rank([5.0], 90) == 5.0
    assert math.isnan(metrics.nearest_rank([], 50))


def _records(theta_deg: np.ndarray) -> np.ndarray:
    """10 s of records: pitch reference -25 deg, then -20 deg from 5 s (two levels, so the
    last is not cut short); yaw reference and yaw 0."""
    rec = np.zeros(len(theta_deg), dtype=RECORD_DTYPE)
    rec["t_s"] = np.arange(len(theta_deg)) * 0.02
    rec["theta"] = np.radians(theta_deg)
    rec["theta_ref"] = np.radians(np.where(rec["t_s"] < 5.0 - 1e-9, -25.0, -20.0))
    return rec


def _tracking() -> np.ndarray:
    return np.concatenate([np.full(250, -25.0), np.full(250, -20.0)])


def test_contact_and_max_pitch_count_after_lift_off_only() -> None:
    q = 360.0 / CFG.sim.pitch_counts_per_rev
    theta = _tracking()
    theta[:50] = round(-60.0 / q) * q  # resting on the lower stop, as the sim reads it
    theta[50:100] = np.linspace(-59.0, -25.5, 50)  # the climb to the first reference
    f = cr.run_figures(_records(theta), None, CFG, 10.0, clean=True, fault=0)
    assert not f["contact"] and f["bounded"] and f["clean"]
    assert math.degrees(f["max_abs_pitch_rad"]) == pytest.approx(25.0)  # the climb left out
    over = theta.copy()
    over[150] = -31.0  # overshoot below the reference, once it was reached
    f = cr.run_figures(_records(over), None, CFG, 10.0, clean=True, fault=0)
    assert math.degrees(f["max_abs_pitch_rad"]) == pytest.approx(31.0)
    hit = theta.copy()
    hit[300] = round(60.0 / q) * q
    f = cr.run_figures(_records(hit), None, CFG, 10.0, clean=True, fault=0)
    assert f["contact"] and math.degrees(f["max_abs_pitch_rad"]) == pytest.approx(60.0, abs=q)
    near = theta.copy()
    near[300] = 59.0  # close, not at the stop
    assert not cr.run_figures(_records(near), None, CFG, 10.0, clean=True, fault=0)["contact"]
    tripped = cr.run_figures(_records(theta), None, CFG, 10.0, clean=False,
                             fault=FAULT_PITCH_LIMIT)
    assert tripped["contact"] and not tripped["bounded"]


def test_run_figures_hold_the_worst_level_overshoot_and_settling() -> None:
    """A synthetic pitch step from -25 to -20 deg at 5 s: 1 deg past the new level (20 % of
    the 5 deg step), back inside the 2 % band (0.1 deg) from 6.0 s on: 1.0 s settling."""
    theta = _tracking()
    theta[250:275] = -19.0  # 0.5 s, 1 deg beyond -20
    theta[275:300] = -20.2  # outside the 0.1 deg band until 6.0 s
    f = cr.run_figures(_records(theta), None, CFG, 10.0, clean=True, fault=0)
    assert f["pitch_overshoot_pct"] == pytest.approx(20.0)
    assert f["pitch_settling_s"] == pytest.approx(1.0)
    assert math.isnan(f["yaw_overshoot_pct"]) and math.isnan(f["yaw_settling_s"])  # no step


def test_nu_gap_to_the_design_plant_against_the_certificates_b() -> None:
    """Per plant: the largest nu-gap over the points between the flown shaped plants of the
    design plant and of the plant, beside the bank's certificate ``b`` at that point."""
    from aero_rt.controllers.bankfile import load_bank

    bank = dict(load_bank(ensure_bank(CFG)).data)
    margins = cr.point_margins(bank)
    assert [b for _, b in margins] == bank["certificate"]["b_points"]
    same = cr.plant_nu_gap(CFG, bank, margins, CFG.plant)
    assert same["nu_gap"] == pytest.approx(0.0, abs=1e-9) and same["covered"]
    near = cr.plant_nu_gap(CFG, bank, margins, cr.flown_params(CFG, {"Kpp": 1.1}))
    far = cr.plant_nu_gap(CFG, bank, margins, cr.flown_params(CFG, {"Kpp": 0.5, "Bp": 1.5}))
    assert 0.0 < near["nu_gap"] < near["nu_gap_b"] and near["covered"]
    assert far["nu_gap"] > far["nu_gap_b"] and not far["covered"]  # outside the ball
    assert far["nu_gap_b"] in [b for _, b in margins]
    assert cr.point_margins({"points": bank["points"]}) == ()  # no certificate, no gap


def test_bounded_is_5_deg_pitch_and_10_deg_yaw_at_level_ends() -> None:
    def bounded(rec: np.ndarray) -> bool:
        return bool(cr.run_figures(rec, None, CFG, 10.0, clean=True, fault=0)["bounded"])

    theta = _tracking()
    assert bounded(_records(theta))
    theta[240:250] = -25.0 + 4.9  # the first level's last 0.2 s
    assert bounded(_records(theta))
    theta[245] = -25.0 + 5.1
    assert not bounded(_records(theta))
    rec = _records(_tracking())
    rec["psi_ref"] = math.radians(9.5)  # yaw 9.5 deg off at every level's end
    assert bounded(rec)
    rec["psi_ref"] = math.radians(10.5)
    assert not bounded(rec)
    assert not cr.run_figures(_records(_tracking()), None, CFG, 10.0, clean=False,
                              fault=0)["bounded"]
    # yaw held for the whole run (one level, cut short): its error at the run's end counts
    rec = _records(_tracking())
    rec["psi"][-5:] = math.radians(11.0)
    f = cr.run_figures(rec, None, CFG, 10.0, clean=True, fault=0)
    assert not f["bounded"] and math.degrees(f["yaw_end_error_rad"]) == pytest.approx(11.0)


ROW: dict[str, Any] = {
    "clean": True, "bounded": True, "contact": False, "pitch_iae_rad_s": 1.0,
    "yaw_iae_rad_s": 2.0, "pitch_recovery_s": 1.0, "yaw_recovery_s": math.nan,
    "pitch_end_error_rad": 0.01, "yaw_end_error_rad": 0.02, "pitch_overshoot_pct": 5.0,
    "yaw_overshoot_pct": math.nan, "pitch_settling_s": 2.0, "yaw_settling_s": math.nan,
    "max_abs_pitch_rad": 0.5, "nu_gap": 0.1, "nu_gap_b": 0.3, "covered": True,
    "factors": {"m": 1.0}}


def test_summary_counts_a_tripped_run_as_worst() -> None:
    row = ROW
    trip = {**row, "clean": False, "bounded": False, "contact": True, "pitch_iae_rad_s": 0.1}
    s = crep.summarize_kind([row, row, trip])
    assert s["clean_pct"] == pytest.approx(200 / 3) and s["contact_pct"] == pytest.approx(100 / 3)
    assert s["pitch_iae_rad_s"] == {"median": 1.0, "p90": math.inf, "p95": math.inf,
                                    "max": math.inf}
    assert s["pitch_recovery_s"] == {"median": 1.0, "p90": math.inf}
    assert s["pitch_overshoot_pct"] == {"median": 5.0, "p90": math.inf, "p95": math.inf,
                                        "max": math.inf}
    assert s["yaw_overshoot_pct"]["max"] == math.inf  # no yaw step, but the trip ranks
    assert s["nu_gap"] == {"median": 0.1, "p90": 0.1, "p95": 0.1, "max": 0.1, "b_min": 0.3,
                           "covered_pct": 100.0}
    baseline = {**row, "nu_gap": math.nan, "nu_gap_b": math.nan, "covered": None}
    assert crep.summarize_kind([baseline])["nu_gap"] is None  # no certificate to measure
    quiet = crep.summarize_kind([row, row, trip], disturbed=False)  # no push: no recovery
    assert math.isnan(quiet["pitch_recovery_s"]["median"])
    assert math.isnan(quiet["pitch_recovery_s"]["p90"])


# --------------------------------------------------------------------------- the CLI


def _csv_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "samples.csv", encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(("argv", "message"), [
    (["--samples", "0"], "--samples '0': expected an integer >= 1"),
    (["--samples", "many"], "--samples 'many': expected an integer >= 1"),
    (["--workers", "0"], "--workers '0': expected an integer >= 1"),
    (["--duration", "-1"], "argument --duration: expected a number of seconds > 0 and <= 86400, "
                           "got '-1'"),
    (["--controllers", "dnrc,mpc"], "--controllers 'dnrc,mpc': unknown controller kind 'mpc'"),
    (["--spread", "m=wide"], "--spread 'm=wide': expected PARAM=uniform:W"),
    (["--scheduler", "localhost:8786"], "--scheduler 'localhost:8786': expected tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "--workers: not with --scheduler"),
])
def test_campaign_usage_errors_are_one_line_exit_2(argv: list[str], message: str,
                                                    capsys: pytest.CaptureFixture[str],
                                                    tmp_path: Path) -> None:
    assert main(["campaign", "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aero-rt campaign: error: {message}")
    assert err.count("\n") == 1


def test_unreachable_scheduler_is_one_line_exit_2(capsys: pytest.CaptureFixture[str],
                                                  tmp_path: Path) -> None:
    addr = f"tcp://127.0.0.1:{free_port()}"
    assert main(["campaign", "--samples", "1", "--duration", "1", "--out", str(tmp_path),
                 "--scheduler", addr, "--connect-timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aero-rt campaign: error: --scheduler {addr}: cannot reach a Dask "
                          "scheduler within 1 s")
    assert err.count("\n") == 1


@pytest.mark.parametrize("kind", kind_names())
def test_every_kind_flies_a_campaign(kind: str, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "--samples", "1", "--duration", "6", "--controllers", kind,
                 "--workers", "1", "--quiet", "--out", str(tmp_path)]) == 0
    table = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(f"| {kind} |")]
    assert len(table) == 2 and table[0].split(" | ")[1] == "1"  # tracking, then transients
    assert ("a baseline: no certificate" in table[1]) == (kind != "dnrc")
    assert (tmp_path / "banks" / f"{kind}.json").is_file()


#: every registered kind
KINDS = kind_names()
CAMPAIGN = ["campaign", "--samples", "3", "--duration", DURATION, "--seed", "5", "--quiet",
            "--controllers", ",".join(KINDS)]


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small campaign on one process (the reference the other executors must match)."""
    out = tmp_path_factory.mktemp("serial")
    assert main([*CAMPAIGN, "--workers", "1", "--out", str(out)]) == 0
    return out


def test_campaign_writes_its_files(serial: Path) -> None:
    assert (serial / "iae.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _csv_rows(serial)
    assert [(r["index"], r["controller"]) for r in rows] == [
        (str(i), k) for i in range(3) for k in KINDS]
    assert all(r["clean"] == "1" for r in rows)
    for k in KINDS:
        assert f"| {k} | 3 |" in (serial / "table.md").read_text()
    text = (serial / "campaign.json").read_text()
    assert str(serial) not in text  # no output-directory path: identical wherever written
    assert "timing" not in text and "elapsed" not in text


def test_pool_and_dask_cluster_write_the_same_json(serial: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    reference = (serial / "campaign.json").read_bytes()
    pool = tmp_path / "pool"
    assert main([*CAMPAIGN, "--workers", "2", "--out", str(pool)]) == 0
    assert (pool / "campaign.json").read_bytes() == reference
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1", dashboard_address=None
                                  ) as cluster:
        dask_out = tmp_path / "dask"
        assert main([*CAMPAIGN, "--scheduler", cluster.scheduler_address, "--out",
                     str(dask_out)]) == 0
    assert (dask_out / "campaign.json").read_bytes() == reference


@pytest.mark.parametrize("kind", KINDS)
def test_a_csv_row_replayed_with_aero_rt_run_gives_its_metrics(kind: str, serial: Path,
                                                               tmp_path: Path) -> None:
    row = next(r for r in _csv_rows(serial) if r["index"] == "1" and r["controller"] == kind)
    argv = shlex.split(row["command"])
    assert argv[:2] == ["aero-rt", "run"]
    rec_path, twin_path = tmp_path / "run.csv", tmp_path / "twin.csv"
    assert main([*argv[1:], "--quiet", "--record", str(rec_path)]) == (0 if row["clean"] == "1"
                                                                      else 1)
    i = argv.index("--disturb")
    twin_argv = [*argv[1:i], "--disturb", "none", *argv[i + 2:]]
    assert main([*twin_argv, "--quiet", "--record", str(twin_path)]) == 0
    rec = read_record(rec_path)
    fault = int(np.bitwise_or.reduce(rec["fault"]))
    f = cr.run_figures(rec, read_record(twin_path), CFG, float(DURATION),
                       clean=row["clean"] == "1", fault=fault)
    for key in ("bounded", "contact"):
        assert int(f[key]) == int(row[key]), key
    # the record CSV keeps 10 significant digits (about 1e-10 rad on an angle): equal to
    # that precision (0.1 % more mass moves the IAE by 0.01 deg s or more)
    for column, key, k in crep.CSV_FIGURES:
        if key in crep.PLANT_FIGURES:  # of the plant, not of the record
            continue
        assert float(row[column]) == pytest.approx(f[key] * k, rel=1e-8, abs=1e-6,
                                                   nan_ok=True), column
    assert float(row["pitch_recovery_s"]) > 0  # the push did move it: a real comparison


#: record columns the lockstep loop takes from the host's clock, not from the flight
WALL_CLOCK = ("late_us", "compute_us", "write_us", "period_us")


@pytest.mark.parametrize("kind", KINDS)
def test_the_twin_flies_only_as_far_as_the_recovery_reads(kind: str, tmp_path: Path) -> None:
    from aero_rt.analysis.metrics import twin_ticks
    from aero_rt.analysis.scenario import simulate, simulate_twin
    from aero_rt.runtime.profiles import DEFAULT_DISTURBANCE

    # sample 0 in the default scenario: the paper profile, the push at 17 s, 60 s
    camp = cp.Campaign(cfg=CFG, samples=1, seed=5, kinds=(kind,), spreads=sp.parse_spreads(None),
                       profile_name="paper", disturb=(DEFAULT_DISTURBANCE,), duration_s=60.0,
                       out_dir=tmp_path)
    bank = cr.design_kind(CFG, kind, tmp_path)[0]
    ctx = cr.CampaignContext(CFG, {kind: bank}, cp._profile("paper"),
                             tuple(cp._disturbances(camp.disturb)), 60.0)
    (task,) = camp.tasks()
    row = cr.run_task(ctx, task)
    kw: dict[str, Any] = {"seed": task.sim_seed, "noise_deg": CFG.sim.noise_std_deg,
                          "scales": dict(task.factors)}
    res = simulate(CFG, bank, ctx.profile, 60.0, disturbances=ctx.disturbances, twin=True,
                   **kw)
    full = simulate(CFG, bank, ctx.profile, 60.0, **kw)  # the twin of old: 60 s from t = 0
    n = twin_ticks(res.records, 60.0)
    assert n == round(27.5 / CFG.period_s)  # the end of the yaw level after the push's
    forked = res.extra["twin"].records  # forked from the run before the push (the campaign's)
    short = simulate_twin(CFG, bank, ctx.profile, res.records, 60.0, **kw).records  # from 0
    for twin in (forked, short):
        assert len(twin) < len(full.records) / 2
        for name in RECORD_DTYPE.names or ():  # the same flight, bit for bit, as far as it goes
            if name not in WALL_CLOCK:
                assert twin[name][:n].tobytes() == full.records[name][:n].tobytes(), name
    figures = cr.run_figures(res.records, full.records, CFG, 60.0, clean=res.clean,
                             fault=res.fault)
    assert json.dumps({k: row[k] for k in figures}) == json.dumps(figures)
    assert row["pitch_recovery_s"] > 0 and row["yaw_recovery_s"] > 0  # a real comparison


def test_interrupted_campaign_resumes_to_the_same_json(serial: Path, tmp_path: Path) -> None:
    out = tmp_path / "resume"
    seen: list[int] = []

    def interrupt(row: dict[str, Any]) -> None:
        seen.append(row["index"])
        if len(seen) == 4:
            raise KeyboardInterrupt

    camp = _campaign(out)
    with pytest.raises(KeyboardInterrupt):
        cp.run_campaign(camp, progress=None, on_row=interrupt)
    lines = (out / "samples.jsonl").read_text().splitlines()
    assert len(lines) == 5  # the manifest and four finished runs
    with open(out / "samples.jsonl", "a", encoding="utf-8") as fh:
        fh.write('{"index": 2, "controller": "dn')  # torn by the interrupt
    seen.clear()
    camp = _campaign(out)
    rows = cp.run_campaign(camp, progress=None, on_row=lambda r: seen.append(r["index"]))
    assert len(seen) == 3 * len(KINDS) - 4  # only the unfinished runs ran
    crep.write_outputs(camp, rows)
    assert (out / "campaign.json").read_bytes() == (serial / "campaign.json").read_bytes()
    other = _campaign(out, seed=6)
    with pytest.raises(AeroRtError, match=r"holds a campaign with other settings \(differs in "
                                          r"seed\); use another --out, or --fresh"):
        cp.run_campaign(other, progress=None)
    identify = _campaign(out)
    identify.identify = True  # an --identify campaign never resumes a plain one
    with pytest.raises(AeroRtError, match=r"\(differs in identify\)"):
        cp.run_campaign(identify, progress=None)


def _campaign(out: Path, seed: int = 5) -> cp.Campaign:
    return cp.Campaign(cfg=CFG, samples=3, seed=seed, kinds=KINDS,
                       spreads=sp.parse_spreads(None), profile_name="paper",
                       disturb=("17,pitch_torque,-3,0.5",), duration_s=float(DURATION),
                       out_dir=out)


def test_a_run_stopped_by_a_signal_is_not_a_result() -> None:
    from types import SimpleNamespace

    from aero_rt.runtime.faults import FAULT_SIGNAL

    cr.check_not_interrupted(SimpleNamespace(operator_stop=False, fault=0))
    for stopped in (SimpleNamespace(operator_stop=True, fault=0),  # Ctrl-C: an orderly stop
                    SimpleNamespace(operator_stop=False, fault=FAULT_SIGNAL)):  # a second one
        with pytest.raises(cr.RunInterrupted):
            cr.check_not_interrupted(stopped)


# --------------------------------------------------------------------------- --identify


def test_identified_summary_counts_wins_on_both_axes() -> None:
    """A plant is a win when the identified design is no worse on both axes; the gain is
    1 - identified / nominal, its median over the plants with two clean runs."""
    def row(p: float, y: float, ip: float, iy: float, clean: bool = True) -> dict[str, Any]:
        ident = {**ROW, "pitch_iae_rad_s": ip, "yaw_iae_rad_s": iy, "clean": clean,
                 "fit_error": 0.01, "controller_plant": "plant" if ip < p else "table1"}
        return {**ROW, "pitch_iae_rad_s": p, "yaw_iae_rad_s": y, "identified": ident}

    rows = [row(1.0, 2.0, 0.9, 1.8),  # wins: 10 % on both
            row(1.0, 2.0, 1.0, 2.0),  # a tie is no worse: wins, 0 %
            row(1.0, 2.0, 0.8, 2.2),  # better pitch, worse yaw: no win
            row(1.0, 2.0, 0.5, 1.0, clean=False)]  # a trip: worse than any clean run
    s = crep.summarize_kind(rows)["identified"]
    assert s["wins_both"] == 2 and s["wins_both_pct"] == 50.0 and s["samples"] == 4
    assert s["pitch"]["wins"] == 3 and s["yaw"]["wins"] == 2
    assert s["pitch"]["median_gain"] == pytest.approx(0.1)  # of 0.1, 0.0, 0.2
    assert s["yaw"]["median_gain"] == pytest.approx(0.0)  # of 0.1, 0.0, -0.1
    assert s["yaw"]["worst_gain"] == pytest.approx(-0.1)
    assert s["clean_pct"] == 75.0
    assert s["designed_with"] == {"plant": 3, "table1": 1}


def test_identify_campaign_writes_both_designs(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """``--identify`` on two plants: the CSV has the nominal and identified IAE columns, the
    table the win count that the CSV's figures give, and the fit is close to the truth
    (``controller_plant = "table1"``: one design a plant; ``select`` has its own tests)."""
    config = tmp_path / "table1.toml"
    config.write_text('[design]\ncontroller_plant = "table1"\n', encoding="utf-8")
    assert main(["campaign", "--identify", "--samples", "2", "--duration", "8", "--quiet",
                 "--workers", "1", "--disturb", "none", "--config", str(config),
                 "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    rows = _csv_rows(tmp_path / "out")
    assert len(rows) == 2
    for r in rows:
        for col in ("iae_pitch_nominal", "iae_pitch_identified", "iae_yaw_nominal",
                    "iae_yaw_identified", "nu_gap", "nu_gap_b", "pitch_overshoot_pct",
                    "yaw_settling_s"):
            assert math.isfinite(float(r[col])) or col.endswith("settling_s"), col
        assert float(r["iae_pitch_nominal"]) == float(r["pitch_iae_deg_s"])
        assert float(r["fit_error_pct"]) < 3.0
    wins = sum(float(r["iae_pitch_identified"]) <= float(r["iae_pitch_nominal"])
               and float(r["iae_yaw_identified"]) <= float(r["iae_yaw_nominal"]) for r in rows)
    line = next(ln for ln in out.splitlines() if ln.startswith("| dnrc | ") and " of 2 " in ln)
    assert line.split(" | ")[1].startswith(f"{wins} of 2 ")
    journal = json.loads((tmp_path / "out" / "samples.jsonl").read_text().splitlines()[0])
    assert journal["identify"]["experiment_s"] == cr.IDENT_DURATION_S


def test_the_tuning_note_names_the_configuration_the_dnrc_was_designed_by() -> None:
    from aero_rt.analysis.campaign_report import tuning_note
    from aero_rt.model.config import load_config

    assert tuning_note(load_config(None), ["dnrc"]) == "the DNRC is the paper's design, untuned"
    tuned = tuning_note(load_config("tuned"), ["dnrc", "pid"])
    assert tuned.startswith("the LQR-I and PID baselines were tuned on the nominal scenario; ")
    assert "paper's" not in tuned and "-25, 0, 25 deg" in tuned
