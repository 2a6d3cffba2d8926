"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, real pseudo-terminals, subprocesses: three experiments (``aero-rt identify
--fly``, 30 s each, one at a time), each through a fresh ``aero-rt emulate`` (seeds 1-3)
with the same perturbed plant (``--scale``, not known to the identifier) and 0.05 deg
sensor noise before the panel's 2048 / 4096 counts; then ``aero-rt identify`` on each
record, validated on the next. About 2.5-3 min of wall time.

Per record: every combination within 3 % of the truth, residuals <= 2 counts on the fit
and on the held-out record, the experiment never tripped, the sidecar names the driver
and the excitation.

Over the three records, that the standard errors cover the truth: the reported 2-sigma
interval of each combination holds it as often as correct standard errors would, by two
statistics of the 27 (combination, record) pairs whose distribution for correct standard
errors is drawn in the test from the fits' own correlations (:func:`null_bounds`; real
time makes the flights differ run to run, so each bound is set by a false-failure rate,
0.1 %, not by a measured value):

* the number of intervals holding the truth must not fall below its 0.1 % quantile;
* the sum of the 27 ``z^2`` (``z`` the error over its standard error) must stay under
  its 99.9 % quantile.

Not "90 % of the 27", the lockstep test's criterion over 72 deterministic intervals
(``identify_test.py``): the combinations come in groups correlated at 0.99 (the yaw
group ``Kyp/Jy0``, ``Kyy/Jy0``, ``By/Jy0``; ``Kpp/Jtp`` with ``mgl/Jtp``) that miss
together, so correct standard errors cover fewer than 90 % of the 27 in 22 % of the runs,
and the earlier three-seed test failed one run in nine that way. Drawn from the
covariances of three records of this test (400000 sets), correct standard errors fail
either bound 0.11 % of the time; standard errors 1.2x too small 1.6 %, 1.5x 13 %, 2x 52 %.
A guard against a gross error, then: the calibration is measured over many flights
(docs/identify.md; eleven runs of this test: 284 of 297 intervals, 95.6 %).

The joint chi-square ``d' C^-1 d`` of the nine (``d`` the error, ``C`` the reported
covariance) is printed, not asserted: over those eleven runs it averaged 11.4 a record
against 9 (the lockstep sim: 9.35), and one run's sum, 56.1, was over chi-square(27)'s
99.9 % point (a first version of this test asserted it). Runs of the same three seeds
repeat much of their error (the emulator's noise is one sequence per seed), so that
average is not over independent draws; ``python -m benchmarks.identify_coverage`` flies
distinct seeds: 36 of them, since the fit takes each write at its issue (``write_us``),
300 of 324 intervals, mean chi-square 9.71 (docs/identify.md). These three seeds'
realisations sit high on it (two runs since: 43.3 and 46.0 on 27).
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
from timing_bounds import SHARED_MACHINE_CONFIG

from aero_rt import identify as ident
from aero_rt.model.config import load_config

REPO = Path(__file__).resolve().parents[1]
SCALES = {"Kpp": 0.85, "m": 1.15, "Jy": 0.8, "By": 1.1}
NOISE_DEG = 0.05  # sensor noise of the emulated plant, before the panel's encoder counts
#: (emulator seed, excitation seed) of each 30 s experiment, flown one at a time
FLIGHTS = ((1, 0), (2, 1), (3, 2))
SECONDS = 30.0
#: probability that each coverage bound fails a fit whose standard errors are right
FALSE_FAILURE = 0.001


def null_bounds(covs: list[np.ndarray], false_failure: float, draws: int = 200_000,
                seed: int = 0) -> tuple[int, float]:
    """For records with these covariances and correct standard errors (each record's
    errors drawn from its covariance; a Monte Carlo of ``draws`` sets): the fewest 2-sigma
    intervals holding the truth, and the largest sum of ``z^2``, that each happen with
    probability ``false_failure`` or more (the ``false_failure`` and ``1 - false_failure``
    quantiles)."""
    rng = np.random.default_rng(seed)
    covered = np.zeros(draws, dtype=np.int64)
    sumsq = np.zeros(draws)
    for c in covs:
        s = np.sqrt(np.diag(c))
        z = rng.multivariate_normal(np.zeros(len(s)), c / np.outer(s, s), size=draws)
        covered += np.count_nonzero(np.abs(z) <= 2.0, axis=1)
        sumsq += np.einsum("ij,ij->i", z, z)
    return (int(np.quantile(covered, false_failure, method="lower")),
            float(np.quantile(sumsq, 1.0 - false_failure)))


def test_null_bounds_match_the_independent_and_the_fully_correlated_cases() -> None:
    """Golden values (scipy.stats). Uncorrelated intervals: the count is binomial(27,
    0.9545), whose 1 % point is 23, and the sum of z^2 chi-square(27), 99 % point 46.96.
    The nine of a record correlated fully miss all together: the count is 9 times
    binomial(3, 0.9545) (1 % point 2: 18), the sum 9 times chi-square(3) (99 %: 102.1)."""
    from scipy.stats import binom, chi2, norm

    p = 2.0 * norm.cdf(2.0) - 1.0
    eye = [np.diag([4.0, 1.0, 0.25] * 3)] * 3  # the scale of each combination is irrelevant
    floor, ceiling = null_bounds(eye, 0.01)
    assert floor == int(binom.ppf(0.01, 27, p)) == 23
    assert ceiling == pytest.approx(chi2.ppf(0.99, 27), rel=0.02)
    floor, ceiling = null_bounds([np.ones((9, 9))] * 3, 0.01)
    assert floor == 9 * int(binom.ppf(0.01, 3, p)) == 18
    assert ceiling == pytest.approx(9 * chi2.ppf(0.99, 3), rel=0.02)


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
    sumsq = float(np.sum(z_a**2))
    floor, ceiling = null_bounds(covs, FALSE_FAILURE)
    print(f"2-sigma intervals holding the truth: {covered} of {z_a.size} (at least {floor}); "
          f"sum of z^2 {sumsq:.1f} (under {ceiling:.1f}); max |z| {np.abs(z_a).max():.2f}; "
          f"joint chi-square {sum(chi):.1f} on {z_a.size} (not asserted)")
    assert covered >= floor
    assert sumsq < ceiling
