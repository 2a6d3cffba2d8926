"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, real pseudo-terminals, subprocesses: three experiments (``aero-rt identify
--fly``, 30 s each, one at a time), each through a fresh ``aero-rt emulate`` (seeds 1-3)
with the same perturbed plant (``--scale``, not known to the identifier) and 0.05 deg
sensor noise; then ``aero-rt identify`` on each record, validated on the next. About
2.5 min of wall time.

Measured when written (``pytest -s tests/identify_emulator_test.py``, the 2-vCPU machine),
z = (estimate - truth) / stderr per combination (order of ``ident.COMBINATIONS``):

* quiet (a fit running beside for part of it): e1 -1.21 -0.70 -1.20 -1.26 1.50 0.52 0.52
  0.44 -0.73; e2 -0.04 -0.46 -0.02 0.09 2.62 1.10 0.99 1.20 0.91; e3 -0.11 -0.18 -0.11
  -0.09 1.35 0.93 0.87 0.80 -1.49: 26 of 27 inside 2 sigma, max |z| 2.62;
* quiet: e1 -0.71 -0.92 -0.70 -0.78 0.02 0.60 0.63 0.69 -0.61; e2 -0.06 -0.66 -0.05 -0.12
  -0.57 1.66 1.52 1.58 1.93; e3 -1.30 0.20 -1.32 -1.44 -0.59 -0.83 -0.83 -0.78 -2.61:
  26 of 27, max |z| 2.61;
* a CPU hog beside (``python3 -c 'while 1: pass'``): e1 0.85 1.97 0.81 0.78 0.19 -0.87
  -0.92 -0.91 0.25; e2 1.30 0.37 1.31 1.41 1.11 -0.71 -0.79 -0.89 1.37; e3 0.91 1.24 0.93
  0.84 -0.23 2.39 2.32 2.31 -2.44: 23 of 27, **the test failed**. The four misses are one
  event, the yaw group of e3 (its chi-square 17.3 on 9), the record with the worst timing
  (a wake-up 14.8 ms late, a tick 60 ms long): each sample is taken when the tick's read
  reaches the device, which the fit puts on the tick grid (only the writes' timing is
  modelled), so under load the coverage is not yet shown;
* in a full ``make test`` (8 min): e1 -0.95 -1.41 -0.96 -0.83 1.38 -0.76 -0.89 -0.91
  -0.93; e2 -0.62 -0.24 -0.63 -0.73 1.02 -2.53 -2.45 -2.51 0.85; e3 -0.41 -0.08 -0.45
  -0.29 -0.28 -1.09 -1.01 -0.99 -1.23: 24 of 27, **failed** again on a yaw group
  (``Kyp/Jy0``, ``Kyy/Jy0``, ``By/Jy0`` move together). Over the four runs that group
  was outside 2 sigma in 2 of 12 records, where 5 % is nominal: its standard errors are
  still somewhat optimistic over the real-time path.

Every combination within 1.6 % of the truth, residuals 0.46-0.48 (pitch) and 0.66-0.83
(yaw) counts, validation <= 0.85, at 2048 / 4096 counts per revolution (detected).

Why the voltages are rounded (``ident.voltage_step``): before, 6 of 9 inside 2 sigma (|z|
up to 3.7). Lockstep flights with the emulator's effects switched on one at a time (10
seeds each, 2048 / 4096 counts, 0.05 deg noise, 8 windows) gave a mean chi-square of the
nine (expected 9) of 10.0 with none, 9.9 with the emulator's double rounding of the
angles (the simulator's 4096 / 8192 counts rounded again to the panel's), 10.9 with the
write and sample timing logged from an emulator flight, and 16.2 with the qflex2 duty's
0.024 V rounding of the voltages (84 of 90 covered), 8.8 once the fit rounds them too
(7.6-9.9 with the timing of three flights beside). On nine emulator records the rounding
took the chi-square from 13-51 to 7.5-53 (five of nine under 12); the residuals are white
(autocorrelation under 0.09 at lags 1-20), so ``s^2 (J^T J)^-1`` is kept.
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
