"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, real pseudo-terminals, subprocesses: three experiments (``aero-rt identify
--fly``, 30 s each, one at a time), each through a fresh ``aero-rt emulate`` (seeds 1-3)
with the same perturbed plant (``--scale``, not known to the identifier) and 0.05 deg
sensor noise before the panel's 2048 / 4096 counts; then ``aero-rt identify`` on each
record, validated on the next. About 2.5-3 min of wall time.

Per record: every combination within 3 % of the truth, residuals <= 2 counts on the fit
and on the held-out record, the experiment never tripped, the sidecar names the driver
and the excitation.

Over the three records, that the standard errors cover the truth, by two statistics
whose distribution under correct standard errors is known, each failing a correct fit
with probability 0.001 (real time makes the flights differ run to run, so the bound is a
false-failure rate, not a measured value):

* the 2-sigma intervals of the 27 (combination, record) pairs: the number that hold the
  truth must not fall below its 0.1 % quantile for correct standard errors, drawn in the
  test from the fits' own correlations (:func:`coverage_quantile`). Not "90 % of the 27",
  the lockstep test's criterion over 72 (``identify_test.py``): the combinations come in
  groups correlated at 0.99 (the yaw group ``Kyp/Jy0``, ``Kyy/Jy0``, ``By/Jy0``; ``Kpp/Jtp``
  with ``mgl/Jtp``) that miss together, so correct standard errors cover fewer than 90 %
  of the 27 in 22 % of the runs (drawn from the covariances of three records of this
  test), and the old three-seed test's failures (one run in nine since the emulator's
  double rounding was fixed) were of that kind;
* the chi-square ``d' C^-1 d`` of the nine per record (``d`` the error, ``C`` the reported
  covariance), summed: chi-square with 27 degrees of freedom for correct errors; it must
  stay under its 99.9 % point (55.5).

Drawn from the covariances of three records of this test (200000 sets): correct standard
errors fail one bound or the other 0.23 % of the time; standard errors 1.2x too small
7.6 %, 1.5x 60 %, 2x 98 % (the chi-square does nearly all of it: the coverage bound alone
1.0 %, 7 %, 31 %). So it guards against a gross error (an input left unmodelled, as the
qflex2 duty's rounding was: chi-square 16 a record, 1.33x), not a fine calibration; that
is measured over many runs (docs/identify.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from emulated import finish, start_emulator
from scipy.stats import chi2
from timing_bounds import SHARED_MACHINE_CONFIG

from aero_rt import identify as ident
from aero_rt.model.config import load_config

REPO = Path(__file__).resolve().parents[1]
SCALES = {"Kpp": 0.85, "m": 1.15, "Jy": 0.8, "By": 1.1}
NOISE_DEG = 0.05  # sensor noise of the emulated plant, before the panel's encoder counts
#: (emulator seed, excitation seed) of each 30 s experiment, flown one at a time
FLIGHTS = ((1, 0), (2, 1), (3, 2))
SECONDS = 30.0
#: probability that each coverage statistic fails a fit whose standard errors are right
FALSE_FAILURE = 0.001


def coverage_quantile(covs: list[np.ndarray], q: float, draws: int = 200_000,
                      seed: int = 0) -> int:
    """The ``q`` quantile of the number of 2-sigma intervals holding the truth, over
    records with these covariances, when the errors are drawn from them (correct standard
    errors): a Monte Carlo of ``draws`` sets, one multivariate normal per record."""
    rng = np.random.default_rng(seed)
    covered = np.zeros(draws, dtype=np.int64)
    for c in covs:
        s = np.sqrt(np.diag(c))
        z = rng.multivariate_normal(np.zeros(len(s)), c / np.outer(s, s), size=draws)
        covered += np.count_nonzero(np.abs(z) <= 2.0, axis=1)
    return int(np.quantile(covered, q, method="lower"))


def test_coverage_quantile_matches_independent_intervals() -> None:
    """Golden values for uncorrelated intervals: the count is binomial(n, 0.9545), whose
    1 % and 50 % points for n = 27 are 23 and 26 (scipy.stats.binom.ppf); the nine
    intervals of a record correlated fully miss all together, so the count is 9 times
    binomial(3, 0.9545), whose 1 % point is 2 (18)."""
    from scipy.stats import binom, norm

    p = 2.0 * norm.cdf(2.0) - 1.0
    eye = [np.diag([4.0, 1.0, 0.25] * 3)] * 3  # the scale of each combination is irrelevant
    assert coverage_quantile(eye, 0.01) == int(binom.ppf(0.01, 27, p)) == 23
    assert coverage_quantile(eye, 0.5) == int(binom.ppf(0.5, 27, p)) == 26
    assert coverage_quantile([np.ones((9, 9))] * 3, 0.01) == 9 * int(binom.ppf(0.01, 3, p))
    assert 9 * int(binom.ppf(0.01, 3, p)) == 18


def _emulate(seed: int) -> tuple[subprocess.Popen[str], str]:
    args = [a for k, v in SCALES.items() for a in ("--scale", f"{k}={v}")]
    return start_emulator("--seed", str(seed), "--noise-deg", str(NOISE_DEG), *args)


def _flight(tmp_path: Path, emu_seed: int, fly_seed: int) -> Path:
    """One experiment through a fresh emulator; the record's path."""
    record = tmp_path / f"e{emu_seed}.csv"
    emu, pty = _emulate(emu_seed)
    try:
        p = subprocess.Popen(
            [sys.executable, "-m", "aero_rt", "identify", "--fly", str(record), "--driver",
             f"qflex2-serial://{pty}?max_bad=50", "--duration", str(SECONDS), "--seed",
             str(fly_seed), "--config", SHARED_MACHINE_CONFIG, "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        )
        o, e = finish(p)
    finally:
        emu.send_signal(2)
        finish(emu, 10)
    assert p.returncode == 0, o[-800:] + e[-400:]
    assert "experiment ended cleanly" in o, o  # never tripped
    return record


def _identify(record: Path, validate: Path, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "identify", str(record), "--validate", str(validate),
         "--out", str(out), "--json", "--max-windows", "8"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )


@pytest.mark.slow
@pytest.mark.realtime
def test_identify_through_the_emulator_over_qflex2_serial(tmp_path: Path) -> None:
    # one flight at a time: two real-time flights and two emulators on two cores at once
    # put jitter and failed wire transactions into the records (a failed write records nan
    # voltages: a window right after one made the fit singular before make_windows kept
    # windows off them)
    records = [_flight(tmp_path, emu_seed, fly_seed) for emu_seed, fly_seed in FLIGHTS]
    for record, (_, fly_seed) in zip(records, FLIGHTS, strict=True):
        side = json.loads(record.with_suffix(".csv.json").read_text())
        assert side["driver"].startswith("qflex2-serial:///dev/")
        assert side["excitation"]["seed"] == fly_seed

    cfg = load_config()
    truth = ident.combinations_of(cfg.plant.scaled(**SCALES))
    z_all, chi, covs = [], [], []
    # each record fitted, the next one held out for validation; the fits side by side (the
    # flights are over: nothing real-time left to disturb)
    outs = [tmp_path / f"plant{k}.toml" for k in range(len(records))]
    fits = [_identify(r, records[(k + 1) % len(records)], out)
            for k, (r, out) in enumerate(zip(records, outs, strict=True))]
    for record, out, proc in zip(records, outs, fits, strict=True):
        stdout, log = finish(proc, 240)
        assert proc.returncode == 0, log[-1500:]
        doc: dict[str, Any] = json.loads(stdout)
        assert "2048/4096 counts/rev (detected from the record)" in log
        assert "voltages rounded to 24 mV (the resolution of qflex2-serial://" in log
        got = np.array([doc["combinations"][n]["value"] for n in ident.COMBINATIONS])
        se = np.array([doc["combinations"][n]["stderr"] for n in ident.COMBINATIONS])
        cov = np.array(doc["covariance"])
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), se, rtol=1e-12)
        err, z = got / truth - 1.0, (got - truth) / se
        z_all.append(z)
        covs.append(cov)
        chi.append(float((got - truth) @ np.linalg.solve(cov, got - truth)))
        print(f"{record.name}: relative errors %", np.round(100 * err, 3).tolist())
        print(f"{record.name}: z", np.round(z, 2).tolist(), f"chi-square {chi[-1]:.2f}")
        print(f"{record.name}: residual counts", doc["residual_counts"], "delay",
              doc["delay_s"], "offset", doc["pitch_offset_rad"])
        assert np.all(np.abs(err) < 0.03)
        assert max(doc["residual_counts"]["validation"]) <= 2.0
        assert max(doc["residual_counts"]["fit"]) <= 2.0
        assert load_config(out).plant.Kpp == pytest.approx(cfg.plant.Kpp * SCALES["Kpp"],
                                                           rel=0.03)
    # the standard errors cover the truth (module docstring)
    z_a = np.array(z_all)
    covered = int(np.count_nonzero(np.abs(z_a) <= 2.0))
    floor = coverage_quantile(covs, FALSE_FAILURE)
    dof = z_a.size
    ceiling = float(chi2.ppf(1.0 - FALSE_FAILURE, dof))
    print(f"2-sigma intervals holding the truth: {covered} of {dof} (at least {floor} "
          f"for correct standard errors, 99.9 % of the time); max |z| "
          f"{np.abs(z_a).max():.2f}; chi-square {sum(chi):.1f} on {dof} (under {ceiling:.1f})")
    assert covered >= floor
    assert sum(chi) < ceiling
