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
(validation), but only 6 of 9 combinations inside their 2-sigma intervals (|z| up to 3.7,
``Bp/Jtp``): on the real-time path the standard errors are optimistic, because of effects
the fit does not model (not yet pinned down; candidates: a sample-to-voltage delay that
varies from tick to tick, where the fit has one constant delay, and the 0.024 V
resolution of the motor duty). So the coverage is asserted on the lockstep sim only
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


#: (emulator seed, excitation seed) of each 30 s experiment, flown one at a time
FLIGHTS = ((1, 0), (2, 1), (3, 2))
SECONDS = 30.0


def _flight(tmp_path: Path, emu_seed: int, fly_seed: int) -> Path:
    """One experiment through a fresh emulator; the record's path."""
    record = tmp_path / f"e{emu_seed}.csv"
    emu, pty = _emulate(emu_seed)
    try:
        p = _fly(pty, record, SECONDS, fly_seed)
        o, e = finish(p)
    finally:
        emu.send_signal(2)
        finish(emu, 10)
    assert p.returncode == 0, o[-800:] + e[-400:]
    assert "experiment ended cleanly" in o, o  # never tripped
    return record


def _identify(record: Path, validate: Path, out: Path) -> tuple[dict[str, Any], str]:
    r = subprocess.run(
        [sys.executable, "-m", "aero_rt", "identify", str(record), "--validate", str(validate),
         "--out", str(out), "--json", "--max-windows", "8"],
        capture_output=True, text=True, cwd=REPO, timeout=180,
    )
    assert r.returncode == 0, r.stderr[-1500:]
    return json.loads(r.stdout), r.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_identify_through_the_emulator_over_qflex2_serial(tmp_path: Path) -> None:
    # one flight at a time: two real-time flights and two emulators on two cores at once
    # put jitter and failed wire transactions into the records (a failed write records nan
    # voltages: a window right after one made the fit singular before make_windows kept
    # windows off them)
    records = [_flight(tmp_path, emu_seed, fly_seed) for emu_seed, fly_seed in FLIGHTS]
    side = json.loads(records[0].with_suffix(".csv.json").read_text())
    assert side["driver"].startswith("qflex2-serial:///dev/") and side["excitation"]["seed"] == 0

    cfg = load_config()
    truth = ident.combinations_of(cfg.plant.scaled(**SCALES))
    z_all = []
    for k, record in enumerate(records):
        # each record fitted, the next one held out for validation
        out = tmp_path / f"plant{k}.toml"
        doc, log = _identify(record, records[(k + 1) % len(records)], out)
        assert "2048/4096 counts/rev (detected from the record)" in log
        assert "voltages rounded to 24 mV (the resolution of qflex2-serial://" in log
        got = np.array([doc["combinations"][n]["value"] for n in ident.COMBINATIONS])
        se = np.array([doc["combinations"][n]["stderr"] for n in ident.COMBINATIONS])
        err = got / truth - 1.0
        z = (got - truth) / se
        z_all.append(z)
        print(f"{record.name}: relative errors %", np.round(100 * err, 3).tolist())
        print(f"{record.name}: z", np.round(z, 2).tolist(), f"max |z| {np.abs(z).max():.2f}")
        print(f"{record.name}: residual counts", doc["residual_counts"], "delay",
              doc["delay_s"], "offset", doc["pitch_offset_rad"])
        assert np.all(np.abs(err) < 0.03)
        assert max(doc["residual_counts"]["validation"]) <= 2.0
        assert max(doc["residual_counts"]["fit"]) <= 2.0
        assert load_config(out).plant.Kpp == pytest.approx(cfg.plant.Kpp * SCALES["Kpp"],
                                                           rel=0.03)
    # the standard errors cover the truth: the reported 2-sigma intervals of all nine
    # combinations over the seeds, the lockstep test's criterion (identify_test.py)
    z_all_a = np.array(z_all)
    covered = float(np.mean(np.abs(z_all_a) <= 2.0))
    print(f"2-sigma coverage {covered:.3f} of {z_all_a.size}; max |z| "
          f"{np.abs(z_all_a).max():.2f}")
    assert covered >= 0.9  # nominal 95 %
    # and the errors are not so small that the intervals are uselessly wide
    assert np.std(z_all_a) > 0.4
