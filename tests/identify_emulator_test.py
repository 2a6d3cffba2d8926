"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, real pseudo-terminals, subprocesses: two ``aero-rt emulate`` with the same
perturbed plant (``--scale``, not known to the identifier), a fit experiment and a
validation experiment flown side by side with ``aero-rt identify --fly``, then
``aero-rt identify`` on the two records. About 35 s of wall time.

Measured when written (SCHED_FIFO, a loaded 2-vCPU machine). Without sensor noise, two
runs: every combination within 0.6 % and 0.2 % of the truth, |z| <= 1.64 in the second;
residuals 0.39-0.68 counts (fit) and 0.40-0.47 (validation), at 2048 / 4096 counts per
revolution (detected from the record); input delay 0.1-0.5 ms; pitch encoder offset
0.165-0.17 deg (the emulator's encoder preset at the rest angle, rounded to counts). With
0.05 deg sensor noise (as now): within 1.24 %, residuals 0.50 / 0.88 (fit) and 0.50 / 0.68
(validation). Whether the standard errors cover the truth on this path is not asserted
here: since the fit rounds the voltages to the qflex2 duty's 0.024 V and places each sample
and write at its own instant, a three-seed version of this test covered 26, 23 and 24 of 27
(quiet, a CPU hog beside, quiet) against the 90 % asked on the lockstep sim; since the
emulator's panel rounds each angle once (it rounded them twice), eight runs of nine passed
(27 of 27 in five, 26 in two, 25 in one), one failed: it is left out of the suite until
that holds (docs/identify.md; `git show
b6309b1:tests/identify_emulator_test.py`). The coverage is asserted on the lockstep sim
(``identify_test.py``).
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


def _emulate(seed: int) -> tuple[subprocess.Popen[str], str]:
    args = [a for k, v in SCALES.items() for a in ("--scale", f"{k}={v}")]
    return start_emulator("--seed", str(seed), "--noise-deg", str(NOISE_DEG), *args)


def _fly(pty: str, record: Path, seconds: float, seed: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "identify", "--fly", str(record), "--driver",
         f"qflex2-serial://{pty}?max_bad=50", "--duration", str(seconds), "--seed", str(seed),
         "--config", SHARED_MACHINE_CONFIG, "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )


@pytest.mark.slow
@pytest.mark.realtime
def test_identify_through_the_emulator_over_qflex2_serial(tmp_path: Path) -> None:
    fit_csv, val_csv = tmp_path / "fit.csv", tmp_path / "val.csv"
    flights, outs = [], []
    # one flight at a time: two real-time flights and two emulators on two cores at once
    # put jitter and failed wire transactions into the records (a failed write records nan
    # voltages: a window right after one made the fit singular before make_windows kept
    # windows off them)
    for seed, record, seconds, fly_seed in ((1, fit_csv, 30.0, 0), (2, val_csv, 15.0, 2)):
        emu, pty = _emulate(seed)
        try:
            flights.append(_fly(pty, record, seconds, fly_seed))
            outs.append(finish(flights[-1]))
        finally:
            emu.send_signal(2)
            finish(emu, 10)
    for p, (o, e) in zip(flights, outs, strict=True):
        assert p.returncode == 0, o[-800:] + e[-400:]
        assert "experiment ended cleanly" in o, o  # never tripped
    side = json.loads((tmp_path / "fit.csv.json").read_text())
    assert side["driver"].startswith("qflex2-serial:///dev/") and side["excitation"]["seed"] == 0

    out = tmp_path / "plant.toml"
    r = subprocess.run(
        [sys.executable, "-m", "aero_rt", "identify", str(fit_csv), "--validate", str(val_csv),
         "--out", str(out), "--json", "--max-windows", "8"],
        capture_output=True, text=True, cwd=REPO, timeout=180,
    )
    assert r.returncode == 0, r.stderr[-1500:]
    assert "2048/4096 counts/rev (detected from the record)" in r.stderr
    doc: dict[str, Any] = json.loads(r.stdout)
    cfg = load_config()
    truth = ident.combinations_of(cfg.plant.scaled(**SCALES))
    got = np.array([doc["combinations"][n]["value"] for n in ident.COMBINATIONS])
    se = np.array([doc["combinations"][n]["stderr"] for n in ident.COMBINATIONS])
    err = got / truth - 1.0
    print("relative errors %:", dict(zip(ident.COMBINATIONS, np.round(100 * err, 3),
                                         strict=True)))
    print("z:", np.round((got - truth) / se, 2))
    print("residual counts:", doc["residual_counts"], "delay", doc["delay_s"],
          "offset", doc["pitch_offset_rad"])
    assert np.all(np.abs(err) < 0.03)
    # not asserted: the 2-sigma coverage, which the real-time path makes optimistic
    # (module docstring)
    assert max(doc["residual_counts"]["validation"]) <= 2.0
    assert max(doc["residual_counts"]["fit"]) <= 2.0
    assert load_config(out).plant.Kpp == pytest.approx(cfg.plant.Kpp * SCALES["Kpp"], rel=0.03)
