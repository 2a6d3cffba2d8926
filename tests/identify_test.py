"""``aero-rt identify``: the experiment, the output-error fit of eq. (14), the chain to a design.

Golden values are the simulator's known truth: a ``sim://`` plant perturbed by factors the
identifier is not told (:meth:`PlantParams.scaled`), whose identifiable combinations are
:func:`aero_rt.analysis.ident_model.combinations_of` of the perturbed parameters.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aero_rt.controllers.bank import SwitchedBank
from aero_rt.controllers.bankcache import ensure_bank
from aero_rt.controllers.bankfile import load_bank
from aero_rt.drivers.sim import SimDriver

from aero_rt.analysis import ident_model, ident_records, ident_result
from aero_rt.analysis import identify as ident
from aero_rt.analysis.excitation import (
    ExcitedBank,
    IdentProfile,
    MultisineExcitation,
    PrbsExcitation,
    VoltageReplay,
    fly_experiment,
    read_sidecar,
)
from aero_rt.analysis.selection import select_bank
from aero_rt.cli import main
from aero_rt.model.config import load_config
from aero_rt.model.plant import PlantParams
from aero_rt.runtime.loop import driver_context
from aero_rt.runtime.recorder import CsvRecorder

CFG = load_config()


@pytest.fixture(scope="module")
def nominal_bank() -> Any:
    return load_bank(ensure_bank(CFG), expected_period_s=CFG.loop.period_s)


def fly(path: Path, bank_data: Any, scales: dict[str, float], seed: int, duration_s: float,
        noise_deg: float = 0.0, cfg: Any = CFG) -> Any:
    """The experiment on the lockstep sim, recorded to ``path``; returns the loop result."""
    drv = SimDriver.from_context(driver_context(cfg, seed=seed), realtime=False, scales=scales,
                                 noise_std_deg=noise_deg)
    return fly_device(path, drv, bank_data, seed, duration_s, cfg=cfg)


def fly_device(path: Path, drv: Any, bank_data: Any, seed: int, duration_s: float,
               excitation: PrbsExcitation | None = None, cfg: Any = CFG) -> Any:
    """The experiment (PRBS of ``seed`` unless ``excitation``) on the lockstep device
    ``drv`` with the bank ``bank_data``, recorded to ``path``; returns the loop result."""
    bank = SwitchedBank.from_data(bank_data, cfg.bank, cfg.loop.period_s)
    exc = ExcitedBank(bank, excitation or PrbsExcitation(seed=seed), cfg.bank.voltage_limit)
    with CsvRecorder(path) as rec:
        return fly_experiment(drv, exc, IdentProfile(seed=seed), cfg, duration_s, recorder=rec)


@pytest.fixture(scope="module")
def fitted(nominal_bank: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """``fitted(seed, scales)``: the fit (6 windows) of the 30 s experiment of ``seed`` on the
    lockstep sim perturbed by ``scales``, flown and fitted once for the module."""
    done: dict[tuple[int, tuple[tuple[str, float], ...]], Any] = {}

    def get(seed: int, scales: dict[str, float]) -> Any:
        key = (seed, tuple(sorted(scales.items())))
        if key not in done:
            path = tmp_path_factory.mktemp("fit") / "fit.csv"
            fly(path, nominal_bank, scales, seed, 30.0)
            done[key] = ident.fit([ident_records.load_record(path, CFG)], CFG, max_windows=6)
        return done[key]

    return get


def truth(scales: dict[str, float]) -> np.ndarray:
    return ident_model.combinations_of(CFG.plant.scaled(**scales))


# --------------------------------------------------------------------------- the model map


def test_combinations_round_trip_and_eq14_unchanged_by_the_scale() -> None:
    p = CFG.plant.scaled(Kpp=0.9, m=1.1, Jy=0.85)
    c = ident_model.combinations_of(p)
    for scale in (0.05, p.Jp + p.m * p.l**2, 1.0):
        q = ident_model.plant_from_combinations(c, p.g, scale)
        np.testing.assert_allclose(ident_model.combinations_of(q), c, rtol=1e-12)
        # eq. (14) itself is unchanged: the same accelerations at any state and input
        from aero_rt.model.plant import derivatives

        for th, thd, psd, vp, vy in ((0.3, 0.5, -1.2, 7.0, -2.0), (-0.9, -0.2, 2.0, 3.0, 5.0)):
            np.testing.assert_allclose(derivatives(th, thd, psd, vp, vy, q),
                                       derivatives(th, thd, psd, vp, vy, p), rtol=1e-12)
    # at the true J_tp, every parameter comes back
    q = ident_model.plant_from_combinations(c, p.g, p.Jp + p.m * p.l**2)
    for f in dataclasses.fields(PlantParams):
        assert getattr(q, f.name) == pytest.approx(getattr(p, f.name), rel=1e-12), f.name


# --------------------------------------------------------------------------- the experiment


def test_excited_bank_adds_after_the_controller_and_resaturates() -> None:
    class Fixed:
        i_s, fault, switch_count = 2, 0, 5

        def reset(self, y: Any, r: Any) -> None:
            self.was_reset = True

        def step(self, t: float, y: Any, r: Any) -> np.ndarray:
            return np.array([23.0, -1.0])

    exc = PrbsExcitation((2.0, 3.0), 0.1, seed=4, start_s=0.0)
    wb = ExcitedBank(Fixed(), exc, 24.0)
    seen = set()
    for k in range(300):
        t = 0.02 * k
        dp, dy = exc.at(t)
        assert (abs(dp), abs(dy)) == (2.0, 3.0)
        seen.add((dp, dy))
        u = wb.step(t, np.zeros(2), np.zeros(2))
        assert u[0] == min(24.0, 23.0 + dp) and u[1] == -1.0 + dy
    assert len(seen) == 4  # both channels switch, independently
    assert (wb.i_s, wb.fault, wb.switch_count) == (2, 0, 5)


def test_prbs_is_a_maximum_length_sequence_held_per_bit() -> None:
    exc = PrbsExcitation((1.0, 1.0), 0.1, nbits=8, seed=0, start_s=0.0)
    bits = np.array([exc.at(0.1 * k + 0.05) for k in range(exc.length)])
    assert exc.length == 255
    assert abs(bits[:, 0].sum()) == 1.0  # one more +1 than -1 over a period
    # flat spectrum: the circular autocorrelation is -1/N off zero lag, and the two
    # channels are a half-period shift of each other, uncorrelated to 1/N
    ac = [float(np.dot(bits[:, 0], np.roll(bits[:, 0], s))) for s in range(1, 20)]
    assert np.allclose(ac, -1.0)
    assert abs(float(np.dot(bits[:, 0], bits[:, 1]))) == 1.0
    assert exc.at(0.0)[0] == exc.at(0.099)[0]  # held for the bit time
    other = PrbsExcitation((1.0, 1.0), 0.1, nbits=8, seed=1, start_s=0.0)
    assert any(other.at(0.1 * k)[0] != exc.at(0.1 * k)[0] for k in range(20))
    assert PrbsExcitation(start_s=3.0).at(2.99) == (0.0, 0.0)


def test_multisine_puts_its_power_on_its_own_harmonics_only() -> None:
    ms = MultisineExcitation((2.0, 3.0), period_s=25.6, seed=2, start_s=0.0)
    fp, fy = ms.frequencies_hz
    assert set(np.round(fp * 25.6)).isdisjoint(np.round(fy * 25.6))  # orthogonal channels
    assert min(fp.min(), fy.min()) > 0.09 and max(fp.max(), fy.max()) < 4.1
    T = 0.02
    x = np.array([ms.at(k * T) for k in range(round(25.6 / T))])
    assert np.max(np.abs(x[:, 0])) == pytest.approx(2.0, rel=0.02)  # peak = amplitude
    assert np.max(np.abs(x[:, 1])) == pytest.approx(3.0, rel=0.02)
    for j, f in enumerate((fp, fy)):
        spec = np.abs(np.fft.rfft(x[:, j])) ** 2
        bins = np.round(f * 25.6).astype(int)
        assert spec[bins].sum() / spec.sum() > 0.999999
    # Schroeder phases refined by clipping: a crest factor under 3 (measured 2.6-2.8 for
    # seeds 0-2), against sqrt(2 n) = 6.3 for 20 tones in phase
    rms = np.sqrt(np.mean(x**2, axis=0))
    assert np.all(np.array([2.0, 3.0]) / rms < 3.0)


@pytest.mark.parametrize("scales", [
    {},
    {"Kpp": 0.8, "m": 1.2, "Bp": 0.8, "Jp": 1.2},
    {"Kpp": 1.2, "m": 0.8, "Bp": 0.8},
    {"Kyy": 0.8, "By": 0.8, "Jy": 1.2, "Kyp": 1.2},
])
def test_experiment_never_trips_on_the_default_config(nominal_bank: Any, tmp_path: Path,
                                                        scales: dict[str, float]) -> None:
    for seed in (0, 1, 2):
        res = fly(tmp_path / "x.csv", nominal_bank, scales, seed, 60.0)
        run = res.records[: res.run_ticks]
        assert res.clean, res.reason
        lifted = run[run["t_s"] > 3.0]
        margin = CFG.safety.pitch_soft_limit_deg - np.degrees(np.max(np.abs(lifted["theta"])))
        assert margin > 8.0, (scales, seed, margin)  # at least 8 deg inside the soft limit


def test_a_plant_that_cannot_climb_at_24_v_stops_the_experiment(nominal_bank: Any,
                                                                tmp_path: Path) -> None:
    """The corner of the +-20 % box with a weak pitch motor and a heavy long arm (Kpp x 0.8,
    m x 1.2, l x 1.2: 1.8 times the nominal gravity torque per volt, 22.5 V to hover level)
    barely climbs at 24 V: the supervisor's motion rule (a saturated motor that does not
    move its axis 1 deg in 0.8 s) stops the experiment, at 0 V, with that reason. The
    experiment's pitch levels do not adapt to a plant's authority (a known limit)."""
    res = fly(tmp_path / "x.csv", nominal_bank, {"Kpp": 0.8, "m": 1.2, "l": 1.2}, 0, 60.0)
    assert not res.clean and "its way in 0.80 s with the pitch motor at +24.0 V" in res.reason
    assert res.records["v_pitch"][-1] == 0.0


def test_fly_command_records_and_names_the_excitation(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "ident.csv"
    code = main(["identify", "--fly", str(rec), "--lockstep", "--duration", "8", "--seed", "3",
                 "--driver", "sim://?scale_Kpp=0.9", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "prbs +-2 V / +-3 V, bit 0.1 s, seed 3" in out and "ended cleanly" in out
    side = read_sidecar(rec)
    assert side is not None
    assert side["excitation"]["kind"] == "prbs" and side["excitation"]["seed"] == 3
    assert side["profile"]["name"] == "ident" and side["driver"].startswith("sim://?scale_Kpp")
    r = ident_records.load_record(rec, CFG, window_s=2.0)
    assert r.counts_per_rev == (4096, 8192) and r.counts_source == "detected from the record"
    assert len(r.t) == 8 * 50 + 26  # every tick at the loop's rate, ramp-down included


def test_open_loop_voltages_keep_the_supervisor_armed(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    volts = tmp_path / "v.csv"
    volts.write_text("t_s,v_pitch,v_yaw\n0,0,0\n0.5,14,0\n", encoding="utf-8")
    rec = tmp_path / "ol.csv"
    code = main(["identify", "--fly", str(rec), "--voltages", str(volts), "--lockstep",
                 "--duration", "10", "--quiet"])
    out = capsys.readouterr().out
    assert code == 1 and "TRIPPED: pitch" in out and "soft limit" in out  # 14 V lifts too far
    side = read_sidecar(rec)
    assert side is not None and side["open_loop"]["kind"] == "open-loop voltages"
    replay = VoltageReplay(volts, 24.0)
    assert list(replay.step(0.49, np.zeros(2), np.zeros(2))) == [0.0, 0.0]
    assert list(replay.step(0.5, np.zeros(2), np.zeros(2))) == [14.0, 0.0]


# --------------------------------------------------------------------------- the fit


CASES = [  # (seed, perturbation), each within +-20 % and unknown to the identifier
    (1, {"Kpp": 0.85, "m": 1.15, "Bp": 1.2, "Jy": 0.8}),
    (2, {"Kpp": 1.18, "Kyy": 0.83, "By": 1.2, "l": 0.85, "Kpy": 1.2}),
    (3, {"Jp": 1.2, "Jy": 1.15, "Kyp": 0.8, "Bp": 0.82, "m": 0.9, "Kpp": 0.95}),
]


@pytest.mark.parametrize("seed, scales", CASES)
def test_perturbed_sim_combinations_within_3_percent_validation_under_2_counts(
        nominal_bank: Any, fitted: Any, tmp_path: Path, seed: int,
        scales: dict[str, float]) -> None:
    fly(tmp_path / "val.csv", nominal_bank, scales, seed + 100, 15.0)
    val_rec = ident_records.load_record(tmp_path / "val.csv", CFG)
    res = fitted(seed, scales)
    err = res.values / truth(scales) - 1.0
    print("relative errors %:", dict(zip(res.names, np.round(100 * err, 3), strict=True)))
    assert np.all(np.abs(err) < 0.03), dict(zip(res.names, err, strict=True))
    val = ident.validate(val_rec, res.values, CFG, max_windows=4)
    rms = [math.sqrt(np.mean([getattr(w, f"{c}_counts") ** 2 for w in val]))
           for c in ("pitch", "yaw")]
    print("validation RMS counts:", rms)
    assert max(rms) <= 2.0
    # the model fits to the quantisation floor (1/sqrt(12) = 0.29 counts)
    assert max(res.rms_counts()) < 0.35


@pytest.mark.parametrize("seed, counts", [(11, None), (21, (2048, 4096))])
def test_noisy_record_fits_to_the_noise_floor_with_errors_its_standard_errors_cover(
        nominal_bank: Any, tmp_path: Path, seed: int, counts: tuple[int, int] | None) -> None:
    """With 0.05 deg sensor noise and encoder quantisation, at ``[sim]``'s 4096 / 8192
    counts and at the emulated panel's 2048 / 4096 (where the noise is a weak dither, 0.28
    pitch counts), one fixed seed each on the lockstep sim (deterministic): every
    combination within 3 % of the truth; the fit's residual RMS at the noise floor
    ``sqrt(sigma^2 + 1/12)`` counts per axis (``sigma`` the noise in counts; measured
    0.97-1.00 of it), within 20 %, since the standard errors are ``s^2 (J^T J)^-1`` of that
    residual ``s``; and each error within 3 of its standard errors (measured: |z| <= 1.66),
    the joint chi-square of the nine under chi-square(9)'s 99.9 % point, 27.9 (measured
    6.3 and 9.0). The coverage over many seeds is a benchmark's
    (``python -m benchmarks.identify_coverage --lockstep``)."""
    cfg = CFG if counts is None else dataclasses.replace(CFG, sim=dataclasses.replace(
        CFG.sim, pitch_counts_per_rev=counts[0], yaw_counts_per_rev=counts[1]))
    scales = {"Kpp": 0.88, "m": 1.1, "By": 1.15, "Jy": 0.9}
    fly(tmp_path / "n.csv", nominal_bank, scales, seed, 30.0, noise_deg=0.05, cfg=cfg)
    rec = ident_records.load_record(tmp_path / "n.csv", cfg)
    assert rec.counts_per_rev == (cfg.sim.pitch_counts_per_rev, cfg.sim.yaw_counts_per_rev)
    res = ident.fit([rec], cfg, max_windows=6)
    d = res.values - truth(scales)
    z = d / res.stderr
    chi = float(d @ np.linalg.solve(res.cov, d))
    floor = [math.sqrt((0.05 / 360.0 * c) ** 2 + 1.0 / 12.0) for c in rec.counts_per_rev]
    print(f"z {np.round(z, 2).tolist()}, chi-square {chi:.2f}; residual counts "
          f"{np.round(res.rms_counts(), 3).tolist()}, floor {np.round(floor, 3).tolist()}")
    assert np.all(np.abs(res.values / truth(scales) - 1.0) < 0.03)
    np.testing.assert_allclose(res.rms_counts(), floor, rtol=0.2)
    assert np.all(np.abs(z) < 3.0), z
    from scipy.stats import chi2

    assert chi < chi2.ppf(0.999, 9)


# --------------------------------------------------------------------------- bad records


def _write(path: Path, header: list[str], rows: list[list[float]]) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


@pytest.fixture(scope="module")
def good_record(tmp_path_factory: pytest.TempPathFactory, nominal_bank: Any) -> Path:
    path = tmp_path_factory.mktemp("ident") / "good.csv"
    fly(path, nominal_bank, {}, 0, 12.0)
    return path


def _columns(path: Path) -> tuple[list[str], list[list[str]]]:
    """A record's header and rows, its fault names as the integer of their bits."""
    from aero_rt.runtime.faults import fault_bits

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    j = rows[0].index("fault")
    return rows[0], [[str(fault_bits(c)) if i == j else c for i, c in enumerate(r)]
                     for r in rows[1:]]


def test_qflex2_records_are_fitted_with_the_voltages_the_duty_applies(
        good_record: Path, tmp_path: Path) -> None:
    """A qflex2 device applies the command rounded to its PWM duty (0.024 V); the record
    holds the command. The fit takes the device's rounding from the sidecar's driver."""
    from aero_rt.drivers.qflex2_frame import duty_to_volts, volts_to_duty

    from aero_rt.analysis.excitation import write_sidecar

    path = tmp_path / "q.csv"
    path.write_bytes(good_record.read_bytes())
    plain = ident_records.load_record(path, CFG)  # no sidecar: as recorded
    assert plain.v_step == 0.0
    write_sidecar(path, {"driver": "qflex2-serial:///dev/ttyACM0"})
    rec = ident_records.load_record(path, CFG)
    device = np.vectorize(lambda v: duty_to_volts(volts_to_duty(v)))(plain.v)
    assert rec.v_step == pytest.approx(0.024)
    assert np.allclose(rec.v, device, rtol=0.0, atol=1e-12)  # the device's own rounding
    assert np.max(np.abs(rec.v - plain.v)) > 1e-3  # and it did change the voltages
    assert np.array_equal(ident_records.load_record(path, CFG, v_step=0.0).v, plain.v)
    write_sidecar(path, {"driver": "sim://?seed=1"})
    assert ident_records.load_record(path, CFG).v_step == 0.0


@pytest.mark.parametrize("case, expected", [
    ("missing", "missing column(s) v_yaw"),
    ("short", "too short: 2.00 s of consecutive usable ticks"),
    ("flat", "no excitation: v_pitch varies by 0.000 V"),
    ("saturated", "v_pitch saturated throughout (at +-24 V)"),
    ("nofile", "not found; expected a CSV record"),
])
def test_bad_records_one_line_naming_what_is_missing(
        good_record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        case: str, expected: str) -> None:
    header, rows = _columns(good_record)
    path = tmp_path / f"{case}.csv"
    iv = header.index("v_pitch")
    if case == "missing":
        j = header.index("v_yaw")
        _write(path, header[:j] + header[j + 1:], [r[:j] + r[j + 1:] for r in rows])
    elif case == "short":
        _write(path, header, rows[200:300])
    elif case == "flat":
        _write(path, header, [[*r[:iv], "6.5", *r[iv + 1:]] for r in rows])
    elif case == "saturated":
        _write(path, header, [[*r[:iv], "24", *r[iv + 1:]] for r in rows])
    code = main(["identify", str(path), "--out", str(tmp_path / "p.toml")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("aero-rt identify: error: record ")
    assert expected in err, err
    assert not (tmp_path / "p.toml").exists()


# --------------------------------------------------------------------------- the chain


def test_cli_fit_writes_a_plant_table_design_takes(
        nominal_bank: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scales = {"Kpp": 0.85, "m": 1.15, "Jy": 0.8}
    fly(tmp_path / "fit.csv", nominal_bank, scales, 5, 24.0)
    fly(tmp_path / "val.csv", nominal_bank, scales, 6, 12.0)
    out = tmp_path / "plant.toml"
    code = main(["identify", str(tmp_path / "fit.csv"), "--validate", str(tmp_path / "val.csv"),
                 "--out", str(out), "--max-windows", "6"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "window 6/6" in cap.err and "validation window" in cap.err  # progress per window
    assert "Kpp/Jtp" in cap.out and "residual RMS" in cap.out
    cfg = load_config(out)  # the config loader takes the file as it is
    true = CFG.plant.scaled(**scales)
    # J_p is the stated assumption (Table 1's, unperturbed here), so every parameter is back
    for f in ("Jp", "Jy", "Bp", "By", "Kpp", "Kyy", "Kpy", "Kyp", "m", "l"):
        assert getattr(cfg.plant, f) == pytest.approx(getattr(true, f), rel=0.03), f
    np.testing.assert_allclose(ident_model.combinations_of(cfg.plant), truth(scales), rtol=0.03)
    assert "# scale: Jp = 0.0384 (the config's [plant] (Table 1))" in out.read_text()
    # a known mass instead fixes the same plant
    code = main(["identify", str(tmp_path / "fit.csv"), "--out", str(tmp_path / "m.toml"),
                 "--max-windows", "4", "--known", f"m={true.m}"])
    assert code == 0
    assert load_config(tmp_path / "m.toml").plant.Jp == pytest.approx(true.Jp, rel=0.03)


@pytest.mark.slow
def test_identify_design_fly_tracks_like_the_bank_designed_for_the_truth(
        nominal_bank: Any, fitted: Any) -> None:
    """Identify -> design -> fly on the perturbed sim (the paper scenario with its push).

    The identified bank (``aero-rt design`` on the identified plant, ``[design]
    controller_plant = "select"``: here Table 1's controllers, whose nu-gap ball holds this plant,
    with the identified ``u_eq``) must track as well as the bank designed from the true
    (perturbed) parameters, within 1 % pitch IAE, and at least as well as the nominal
    bank. Measured when written: 163.5 against 172.5 deg s (nominal); the paper's
    Algorithm 1 at the identified plant (``controller_plant = "plant"``) gave 195.2
    (``python -m benchmarks.identify_chain``: five plants).
    """
    from aero_rt.controllers.bankfile import check_bank_data
    from aero_rt.controllers.design import design_bank

    from aero_rt.analysis import metrics
    from aero_rt.analysis.scenario import simulate
    from aero_rt.runtime.profiles import DEFAULT_DISTURBANCE, paper_profile, parse_disturbances

    scales = {"Kpp": 0.85, "m": 1.15, "Bp": 1.2, "Jy": 0.8}
    res = fitted(1, scales)  # the fit of CASES[0]'s experiment
    plant, _, _ = ident_result.physical_plant(res, CFG)

    def bank_for(p: PlantParams) -> Any:
        return check_bank_data(design_bank(dataclasses.replace(CFG, plant=p),
                                           select=select_bank), CFG.loop.period_s)

    dist = parse_disturbances([DEFAULT_DISTURBANCE]) or []

    def pitch_iae(bank: Any) -> float:
        r = simulate(CFG, bank, paper_profile(), 30.0, disturbances=dist, scales=scales)
        assert r.clean, r.reason
        rec = r.records[r.records["t_s"] < 30.0 - 1e-9]
        return math.degrees(metrics.summarize(rec, duration_s=30.0)["pitch"].iae)

    identified = pitch_iae(bank_for(plant))
    designed_for_truth = pitch_iae(bank_for(CFG.plant.scaled(**scales)))
    nominal = pitch_iae(nominal_bank)
    print(f"pitch IAE deg s: identified {identified:.1f}, true plant {designed_for_truth:.1f}, "
          f"nominal {nominal:.1f}")
    assert identified == pytest.approx(designed_for_truth, rel=0.01)
    assert identified <= nominal


# --------------------------------------------------------------------------- delay, offset


class _DelayedOffsetSim(SimDriver):
    """A lockstep sim whose voltages act ``delay_s`` after each read (a wire, an amplifier)
    and whose pitch encoder reads ``offset_rad`` high (zeroed at a rest angle that is off)."""

    def __init__(self, *args: Any, delay_s: float, offset_rad: float, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.delay_s, self.offset_rad = delay_s, offset_rad
        self._next_v: tuple[float, float] | None = None

    def _write(self, v_pitch: float, v_yaw: float) -> None:
        self._next_v = (float(v_pitch), float(v_yaw))

    def _read(self) -> Any:
        if self._next_v is not None and not self._fresh:
            self._advance(self._t + self.delay_s)  # the old voltage, for the delay
            self._vc_p, self._vc_y = self._next_v
            self._apply_command()
            self._next_v = None
        m = super()._read()
        return dataclasses.replace(m, theta=m.theta + self.offset_rad)


def test_input_delay_and_pitch_offset_are_identified(nominal_bank: Any, tmp_path: Path) -> None:
    scales = {"Kpp": 0.9, "m": 1.1}
    delay, offset = 0.004, math.radians(0.3)
    drv = _DelayedOffsetSim.from_context(driver_context(CFG, seed=7), realtime=False,
                                         scales=scales, delay_s=delay, offset_rad=offset)
    path = tmp_path / "d.csv"
    assert fly_device(path, drv, nominal_bank, 7, 30.0).clean
    record = ident_records.load_record(path, CFG, counts_per_rev=(4096, 8192))
    fit = ident.fit([record], CFG, max_windows=4)
    print(f"delay {fit.delay_s * 1e3:.3f} +- {fit.delay_stderr_s * 1e3:.3f} ms, offset "
          f"{math.degrees(fit.pitch_offsets[0]):.4f} +- "
          f"{math.degrees(fit.pitch_offset_stderrs[0]):.4f}"
          " deg")
    assert abs(fit.delay_s - delay) < 3 * fit.delay_stderr_s + 1e-5
    assert abs(fit.pitch_offsets[0] - offset) < 3 * fit.pitch_offset_stderrs[0] + 1e-5
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    # without them in the model the residual shows the mismatch
    plain = ident.fit([record], CFG, max_windows=4, fit_delay=False, fit_offset=False)
    assert max(plain.rms_counts()) > 1.5 * max(fit.rms_counts())


def test_each_record_has_its_own_encoder_zero(nominal_bank: Any, tmp_path: Path) -> None:
    """The encoder is zeroed each time the device is opened, so two records of one plant
    can read pitch a count apart: the fit gives each record its own offset, and the
    validation refits the held-out record's (over the emulator, a record zeroed a count
    off doubled the validation residual, 0.41 -> 0.81 pitch counts, when the fit's offset
    was held)."""
    scales = {"Kpp": 0.9, "m": 1.1}
    offsets = (0.0, math.radians(360.0 / 4096))  # one count of [sim]'s pitch encoder
    records = []
    for k, (seed, off) in enumerate(((4, offsets[0]), (5, offsets[1]))):
        drv = _DelayedOffsetSim.from_context(driver_context(CFG, seed=seed), realtime=False,
                                             scales=scales, delay_s=0.0, offset_rad=off)
        path = tmp_path / f"z{k}.csv"
        assert fly_device(path, drv, nominal_bank, seed, 20.0).clean
        records.append(ident_records.load_record(path, CFG, counts_per_rev=(4096, 8192)))
    fit = ident.fit(records, CFG, max_windows=6, fit_delay=False)
    print("offsets deg", [math.degrees(o) for o in fit.pitch_offsets], "+-",
          [math.degrees(e) for e in fit.pitch_offset_stderrs], "residual", fit.rms_counts())
    for got, se, want in zip(fit.pitch_offsets, fit.pitch_offset_stderrs, offsets,
                             strict=True):
        assert abs(got - want) < 3 * se + 1e-5
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    assert max(fit.rms_counts()) < 0.35
    # validated on the other record: its own zero fitted, the residual as on the fit;
    # held at the fit record's zero, the count between them shows
    one = ident.fit([records[0]], CFG, max_windows=4, fit_delay=False)
    own = ident.validate(records[1], one.values, CFG, max_windows=4)
    held = ident.validate(records[1], one.values, CFG, max_windows=4, fit_offset=False)
    print("validation pitch counts: own zero", [w.pitch_counts for w in own], "held",
          [w.pitch_counts for w in held])
    assert max(w.pitch_counts for w in own) < 0.35
    assert min(w.pitch_counts for w in held) > 0.5


@pytest.mark.parametrize("spec", ["Q=2", "Kpp=-1", "Kpp=x", "Kpp"])
def test_emulate_scale_option_one_line(spec: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "--scale", spec]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"--scale '{spec}': expected PARAM=FACTOR" in err


def test_the_fit_uses_the_applied_voltages_through_heavy_saturation(
        nominal_bank: Any, tmp_path: Path) -> None:
    """+-12 V of PRBS saturates the motors on a third of the ticks: the bank's request and
    the applied voltage differ there, and the record holds the applied one."""
    scales = {"Kpp": 0.85, "m": 1.15}
    drv = SimDriver.from_context(driver_context(CFG, seed=3), realtime=False, scales=scales)
    res = fly_device(tmp_path / "s.csv", drv, nominal_bank, 3, 30.0,
                     excitation=PrbsExcitation((12.0, 12.0), seed=3))
    assert res.clean
    r = res.records[: res.run_ticks]
    saturated = float(np.mean(np.abs(r["v_pitch"]) >= CFG.bank.voltage_limit - 1e-9))
    assert saturated > 0.25
    fit = ident.fit([ident_records.load_record(tmp_path / "s.csv", CFG)], CFG, max_windows=4)
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    assert max(fit.rms_counts()) < 0.35


def test_a_window_never_starts_after_a_write_the_device_did_not_acknowledge(
        nominal_bank: Any, tmp_path: Path) -> None:
    """A failed wire transaction records ``nan`` voltages (what the device applied is not
    known) and counts a wire error. With an input delay ``d > 0`` that row's voltage acts
    for the first ``d`` of the next period, so a window may not start right after it:
    one that did simulated from ``nan`` (a diverged window), which made the fit's
    delay column enormous (a "singular" Jacobian) and a validation residual of 3e5
    counts over the emulator."""
    scales = {"Kpp": 0.9, "m": 1.1}
    delay = 0.0004  # the pseudo-terminal's order of magnitude
    drv = _DelayedOffsetSim.from_context(driver_context(CFG, seed=3), realtime=False,
                                         scales=scales, delay_s=delay, offset_rad=0.0)
    path = tmp_path / "w.csv"
    assert fly_device(path, drv, nominal_bank, 3, 20.0).clean
    header, rows = _columns(path)
    col = {h: j for j, h in enumerate(header)}
    failed = set(range(200, len(rows), 200))  # every run of clean ticks begins after one
    errors = 0
    for i, r in enumerate(rows):
        if i in failed:
            errors += 1
            r[col["v_pitch"]] = r[col["v_yaw"]] = "nan"
        r[col["wire_errors"]] = str(errors)
    bad = _write(tmp_path / "bad.csv", header, [[float(x) for x in r] for r in rows])
    record = ident_records.load_record(bad, CFG, counts_per_rev=(4096, 8192))
    windows = ident_records.make_windows([record], 3.0)
    assert windows and all(np.all(np.isfinite(record.v[w.start - 1])) for w in windows)
    fit = ident.fit([record], CFG, max_windows=4)
    print(f"delay {fit.delay_s * 1e3:.3f} +- {fit.delay_stderr_s * 1e3:.3f} ms, residual "
          f"{fit.rms_counts()}")
    assert abs(fit.delay_s - delay) < 3 * fit.delay_stderr_s + 1e-5
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    assert max(fit.rms_counts()) < 0.35
    val = ident.validate(record, fit.values, CFG, delay_s=fit.delay_s)
    assert max(max(w.pitch_counts, w.yaw_counts) for w in val) < 0.35


class _JitteredSim(_DelayedOffsetSim):
    """A lockstep sim whose voltages take effect a different time after each read: row
    ``i``'s write ``delays_s[i]`` after its sample (the loop writes once before row 0)."""

    def __init__(self, *args: Any, delays_s: np.ndarray, **kw: Any) -> None:
        super().__init__(*args, delay_s=0.0, offset_rad=0.0, **kw)
        self.delays_s, self.row = delays_s, -1

    def _read(self) -> Any:
        if self._next_v is not None and not self._fresh:  # a write takes effect now
            self.delay_s = float(self.delays_s[max(self.row, 0)])
            self.row += 1
        return super()._read()


def test_the_write_timing_of_each_tick_is_taken_from_a_real_time_record(
        nominal_bank: Any, tmp_path: Path) -> None:
    """A clock-paced record says when each write was issued (``late_us + write_us`` after
    the deadline), and the fit simulates each write from then: here the sim applies each
    write 0.5-6 ms after its read and the record's columns say so, as a real-time loop's
    would. The fit uses them, not the write's return (``compute_us``), which a reply held
    up on the way back makes late without the write being late. A record without
    ``write_us`` (before schema 5) falls back to the return."""
    scales = {"Kpp": 0.9, "m": 1.1}
    rng = np.random.default_rng(5)
    delays = 0.0005 + rng.choice([0.0, 0.0055], size=2000, p=[0.9, 0.1])  # 10 % slow writes
    drv = _JitteredSim.from_context(driver_context(CFG, seed=5), realtime=False, scales=scales,
                                    delays_s=delays)
    path = tmp_path / "j.csv"
    assert fly_device(path, drv, nominal_bank, 5, 20.0).clean
    header, rows = _columns(path)
    col = {h: j for j, h in enumerate(header)}
    held_up = rng.random(2000) < 0.1  # replies 5 ms late on their way back
    paced = []
    for i, r in enumerate(rows):  # the columns a clock-paced loop writes
        r[col["late_us"]] = "5.0"
        r[col["write_us"]] = str(1e6 * delays[i] - 5.0)
        r[col["compute_us"]] = str(1e6 * delays[i] - 5.0 + 300.0 + 5000.0 * held_up[i])
        r[col["period_us"]] = "0" if i == 0 else "20000"
        paced.append([float(x) for x in r])
    record = ident_records.load_record(_write(tmp_path / "paced.csv", header, paced), CFG,
                               counts_per_rev=(4096, 8192))
    assert record.write_jitter is not None
    assert np.allclose(record.write_jitter[: len(paced)], delays[: len(paced)] - 0.0005)
    fit = ident.fit([record], CFG, max_windows=4)
    print(f"delay {fit.delay_s * 1e3:.3f} ms, residual {fit.rms_counts()}")
    assert abs(fit.delay_s - 0.0005) < 3 * fit.delay_stderr_s + 1e-5
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    assert max(fit.rms_counts()) < 0.35  # the quantisation floor: the timing is modelled
    # the same record without its timing (a lockstep record's host times): the slow
    # writes are not modelled and the residual shows them
    grid = ident_records.load_record(path, CFG, counts_per_rev=(4096, 8192))
    assert grid.write_jitter is not None and not np.any(grid.write_jitter)
    plain = ident.fit([grid], CFG, max_windows=4)
    assert max(plain.rms_counts()) > 1.5 * max(fit.rms_counts())
    # an older record, without write_us: the return it has is late where a reply was
    # held up, and the fit, taking it for the write, shows the error
    keep = [j for j, h in enumerate(header) if h != "write_us"]
    old = ident_records.load_record(_write(tmp_path / "old.csv", [header[j] for j in keep],
                                   [[r[j] for j in keep] for r in paced]), CFG,
                            counts_per_rev=(4096, 8192))
    assert old.write_jitter is not None and old.v_known is not None
    on_time = old.v_known[: len(paced)] & ~held_up[: len(paced)]
    assert np.allclose(old.write_jitter[: len(paced)][on_time],
                       delays[: len(paced)][on_time] - 0.0005)
    returned = ident.fit([old], CFG, max_windows=4)
    print(f"from the returns: residual {returned.rms_counts()}")
    assert max(returned.rms_counts()) > 1.5 * max(fit.rms_counts())


class _LateSampleSim(SimDriver):
    """A lockstep sim that takes row ``i``'s sample ``late_s[i]`` after its grid time
    ``i T`` (a tick that woke late reads the device late) and applies each write
    ``delay_s`` after its sample."""

    def __init__(self, *args: Any, late_s: np.ndarray, delay_s: float, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.late_s, self.delay_s = late_s, delay_s
        self._next_v: tuple[float, float] | None = None
        self.row = -1

    def _write(self, v_pitch: float, v_yaw: float) -> None:
        self._next_v = (float(v_pitch), float(v_yaw))

    def _read(self) -> Any:
        if self._next_v is not None:  # the last write takes effect delay_s after its sample
            if self.row >= 0:
                self._advance(self._t + self.delay_s)
            self._vc_p, self._vc_y = self._next_v
            self._apply_command()
            self._next_v = None
        self.row += 1
        t = self.row * self.period_s + float(self.late_s[self.row])
        if t > self._t:
            self._advance(t)
        self._fresh = True  # the base class then samples here, without advancing
        return super()._read()


def test_each_sample_is_simulated_at_its_own_instant_on_a_real_time_record(
        nominal_bank: Any, tmp_path: Path) -> None:
    """A clock-paced tick that wakes ``late_us`` after its deadline reads the device then:
    its angles are the plant's at that instant, not at the grid time. Here 15 % of the
    samples are taken 6 ms late and each write acts 0.5 ms after its sample; the record's
    columns say so, as a real-time loop's would, and the fit uses them."""
    scales = {"Kpp": 0.9, "m": 1.1}
    rng = np.random.default_rng(6)
    late = 0.0002 + rng.choice([0.0, 0.006], size=2000, p=[0.85, 0.15])
    drv = _LateSampleSim.from_context(driver_context(CFG, seed=6), realtime=False,
                                      scales=scales, late_s=late, delay_s=0.0005)
    path = tmp_path / "s.csv"
    assert fly_device(path, drv, nominal_bank, 6, 20.0).clean
    header, rows = _columns(path)
    col = {h: j for j, h in enumerate(header)}
    T = CFG.loop.period_s
    n = len(rows)
    # the record's rows are the sim's samples after the first (the loop reads once before
    # row 0): device times (k + 1) T + late_k+1, less row 0's
    t_dev = np.array([float(r[col["t_s"]]) for r in rows])
    tick = np.array([int(r[col["tick"]]) for r in rows])
    late = late[1:]
    assert np.allclose(t_dev - tick * T, late[:n] - late[0], atol=1e-9)

    def paced(late_us: np.ndarray, name: str) -> Any:
        out = []
        for i, r in enumerate(rows):  # the columns a clock-paced loop writes
            r = list(r)
            r[col["t_s"]] = repr(float(tick[i] * T))
            r[col["late_us"]] = str(late_us[i])
            r[col["write_us"]] = str(1e6 * (late[i] + 0.0005) - late_us[i])  # write issued
            r[col["compute_us"]] = str(1e6 * (late[i] + 0.0005) - late_us[i] + 100.0)
            r[col["period_us"]] = "0" if i == 0 else "20000"
            out.append([float(x) for x in r])
        return ident_records.load_record(_write(tmp_path / name, header, out), CFG,
                                 counts_per_rev=(4096, 8192))

    record = paced(1e6 * late[:n], "paced.csv")
    assert record.sample_jitter is not None and record.write_jitter is not None
    assert np.allclose(record.sample_jitter, late[:n] - 0.0002)
    assert np.allclose(record.write_jitter, late[:n] - 0.0002)
    fit = ident.fit([record], CFG, max_windows=4)
    print(f"delay {fit.delay_s * 1e3:.3f} ms, residual {fit.rms_counts()}")
    assert abs(fit.delay_s - 0.0005) < 3 * fit.delay_stderr_s + 1e-5
    assert np.all(np.abs(fit.values / truth(scales) - 1.0) < 0.03)
    assert max(fit.rms_counts()) < 0.35  # the quantisation floor: the timing is modelled
    # the same writes, but the lateness not in late_us (samples put on the grid, only
    # the writes' timing known, as before): the residual shows the late samples
    grid = paced(np.full(n, 200.0), "writes_only.csv")
    assert grid.sample_jitter is not None and not np.any(grid.sample_jitter)
    assert np.allclose(grid.write_jitter, record.write_jitter)
    plain = ident.fit([grid], CFG, max_windows=4)
    print(f"samples on the grid: residual {plain.rms_counts()}")
    assert max(plain.rms_counts()) > 1.5 * max(fit.rms_counts())
