"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, a real pseudo-terminal, subprocesses: one experiment (``aero-rt identify --fly``,
24 s, the eight windows of 3 s the fit takes, emulator seed 2, excitation seed 1) through
``aero-rt emulate`` with a perturbed plant (``--scale``, not known to the identifier) and
0.05 deg sensor noise before the panel's 2048 / 4096 counts; then ``aero-rt identify`` on
the record. About 30 s of wall time.

Asserted, with bounds a real-time flight on a loaded machine meets by a wide margin (no
statistics: real time makes every flight differ): the experiment never tripped, the
sidecar names the driver and the excitation, the fit detected the panel's counts and the
wire's voltage resolution, every combination within 3 % of the truth (measured: within
1.0 %, with a CPU hog beside), and the fit's residual RMS at the noise floor (the noise and
the quantisation, ``sqrt(sigma^2 + 1/12)`` counts per axis; measured 0.96-1.03 of it),
within 50 %. Whether the reported standard errors cover the truth is measured over many
flights of distinct seeds by ``python -m benchmarks.identify_coverage`` (docs/identify.md).
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from emulated import finish, start_emulator
from timing_bounds import SHARED_MACHINE_CONFIG

from aero_rt.analysis import ident_model
from aero_rt.model.config import load_config

REPO = Path(__file__).resolve().parents[1]
SCALES = {"Kpp": 0.85, "m": 1.15, "Jy": 0.8, "By": 1.1}
NOISE_DEG = 0.05  # sensor noise of the emulated plant, before the panel's encoder counts
EMULATOR_SEED, EXCITATION_SEED = 2, 1
SECONDS = 24.0  # 8 windows of 3 s (--max-windows 8 below)


def _coverage_benchmark() -> Any:
    """``benchmarks/identify_coverage.py`` (the benchmarks are a folder of the repository,
    not an installed package)."""
    name = "benchmarks.identify_coverage"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, REPO / "benchmarks" / "identify_coverage.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_null_bounds_match_the_independent_and_the_fully_correlated_cases() -> None:
    """Golden values (scipy.stats). Uncorrelated intervals: the count is binomial(27,
    0.9545), whose 1 % point is 23, and the sum of z^2 chi-square(27), 99 % point 46.96.
    The nine of a record correlated fully miss all together: the count is 9 times
    binomial(3, 0.9545) (1 % point 2: 18), the sum 9 times chi-square(3) (99 %: 102.1).
    (The benchmark's bounds for the coverage it measures over many flights.)"""
    from scipy.stats import binom, chi2, norm

    null_bounds = _coverage_benchmark().null_bounds

    p = 2.0 * norm.cdf(2.0) - 1.0
    eye = [np.diag([4.0, 1.0, 0.25] * 3)] * 3  # the scale of each combination is irrelevant
    floor, ceiling = null_bounds(eye, 0.01, draws=50_000)
    assert floor == int(binom.ppf(0.01, 27, p)) == 23
    assert ceiling == pytest.approx(chi2.ppf(0.99, 27), rel=0.02)
    floor, ceiling = null_bounds([np.ones((9, 9))] * 3, 0.01, draws=50_000)
    assert floor == 9 * int(binom.ppf(0.01, 3, p)) == 18
    assert ceiling == pytest.approx(9 * chi2.ppf(0.99, 3), rel=0.02)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.alone  # the fit's bias grows with what else the machine runs
def test_identify_through_the_emulator_over_qflex2_serial(tmp_path: Path) -> None:
    record, out = tmp_path / "e.csv", tmp_path / "plant.toml"
    scales = [a for k, v in SCALES.items() for a in ("--scale", f"{k}={v}")]
    emu, pty = start_emulator("--seed", str(EMULATOR_SEED), "--noise-deg", str(NOISE_DEG),
                              *scales)
    try:
        fly = subprocess.Popen(
            [sys.executable, "-m", "aero_rt", "identify", "--fly", str(record), "--driver",
             f"qflex2-serial://{pty}?max_bad=50", "--duration", str(SECONDS), "--seed",
             str(EXCITATION_SEED), "--config", SHARED_MACHINE_CONFIG, "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        )
        o, e = finish(fly, SECONDS + 60)
    finally:
        emu.send_signal(2)
        finish(emu, 10)
    assert fly.returncode == 0, o[-800:] + e[-400:]
    assert "experiment ended cleanly" in o, o  # never tripped
    side = json.loads(record.with_suffix(".csv.json").read_text())
    assert side["driver"].startswith("qflex2-serial:///dev/")
    assert side["excitation"]["seed"] == EXCITATION_SEED

    fit = subprocess.run(
        [sys.executable, "-m", "aero_rt", "identify", str(record), "--out", str(out),
         "--json", "--max-windows", "8"],
        capture_output=True, text=True, cwd=REPO, timeout=240,
    )
    assert fit.returncode == 0, fit.stderr[-1500:]
    assert "2048/4096 counts/rev (detected from the record)" in fit.stderr
    assert "voltages rounded to 24 mV (the resolution of qflex2-serial://" in fit.stderr
    doc: dict[str, Any] = json.loads(fit.stdout)
    cfg = load_config()
    truth = ident_model.combinations_of(cfg.plant.scaled(**SCALES))
    got = np.array([doc["combinations"][n]["value"] for n in ident_model.COMBINATIONS])
    se = np.array([doc["combinations"][n]["stderr"] for n in ident_model.COMBINATIONS])
    np.testing.assert_allclose(np.sqrt(np.diag(doc["covariance"])), se, rtol=1e-12)
    err = got / truth - 1.0
    residual = doc["residual_counts"]["fit"]
    floor = [math.sqrt((NOISE_DEG / 360.0 * c) ** 2 + 1.0 / 12.0) for c in (2048, 4096)]
    print("relative errors %", np.round(100 * err, 3).tolist(), "z",
          np.round((got - truth) / se, 2).tolist(), "(not asserted)")
    print("residual counts", residual, "noise floor", np.round(floor, 3).tolist(), "delay",
          doc["delay_s"], "offset", doc["pitch_offset_rad"])
    assert np.all(np.abs(err) < 0.03), err
    np.testing.assert_allclose(residual, floor, rtol=0.5)
    assert load_config(out).plant.Kpp == pytest.approx(cfg.plant.Kpp * SCALES["Kpp"], rel=0.03)
