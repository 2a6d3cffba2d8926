"""``aero-rt identify`` end to end over ``qflex2-serial://`` and the emulated AERO.

Real time, real pseudo-terminals, subprocesses: three experiments (``aero-rt identify
--fly``, 30 s each, one at a time), each through a fresh ``aero-rt emulate`` (seeds 1-3)
with the same perturbed plant (``--scale``, not known to the identifier) and 0.05 deg
sensor noise; then ``aero-rt identify`` on each record, validated on the next. About
2.5 min of wall time.

Measured with each sample simulated at its own instant (``ident.IdentRecord.sample_jitter``,
from ``late_us``; ``pytest -s tests/identify_emulator_test.py``, the 2-vCPU machine),
z = (estimate - truth) / stderr per combination (order of ``ident.COMBINATIONS``):

* quiet (124 s): e1 0.53 -0.47 0.55 0.55 1.13 0.96 0.96 1.00 -1.61; e2 0.73 -0.16 0.76
  0.78 1.17 -0.23 -0.31 -0.23 -0.29; e3 0.37 0.89 0.37 0.40 -0.79 1.40 1.41 1.57 -3.49:
  26 of 27 inside 2 sigma, passed;
* a CPU hog beside (``python3 -c 'while 1: pass'``, 175 s): e1 1.29 1.51 1.29 1.25 3.01
  0.48 0.50 0.54 -0.68; e2 0.55 -0.47 0.57 1.14 0.17 -0.33 -0.31 -0.35 0.86; e3 0.69 1.23
  0.65 0.86 0.54 2.22 2.28 2.61 -0.93: 23 of 27, **failed** (the yaw group of e3 again);
* quiet again (a 20 s fit beside at its start, 152 s): e1 -0.10 0.33 -0.10 -0.36 0.19
  -1.12 -1.15 -1.13 0.44; e2 -2.07 0.17 -2.11 -1.76 0.36 -0.23 -0.06 0.18 -0.15; e3 0.78
  -0.51 0.82 0.83 -0.05 0.74 0.77 0.89 -3.80: 24 of 27, **failed**.

So the test does not pass reliably, quiet or loaded. Before the sample timing (samples on
the grid) four runs gave 26, 26 (quiet), 23 (a hog) and 24 (a full ``make test``) of 27.
Why, measured on six more flights with the emulator logging the instant of every SPI
transfer (three quiet, three with a hog; a diagnostic, not part of the test):

* the loop wakes on time on nearly every row (``late_us`` less its median: p99 0.01-0.2
  ms, at most 4.9-8.8 ms), so modelling it moved the z by under 0.5; the true sample
  instants differ from the model by 0.06-0.35 ms (standard deviation; p99 up to 1.2 ms,
  at most 4.3 ms): the emulator's own latency in taking each read request, which the
  record does not hold (the bridge stamps each sample with its clock, ``Measurement.t_s``,
  but the loop records the grid time);
* fitted with the true instants of every sample and every write, the coverage is no
  better: 24 of 27 quiet (e1's yaw group at 2.62, 2.73, 2.65) and 25 of 27 with the hog;
  the chi-square of the nine per record was 15.0, 7.7, 15.3, 10.8, 7.8, 17.0 (mean 12.3,
  9 expected): the standard errors are about 1.2x optimistic over the emulator even with
  exact timing. ``--substeps 4`` gives the same z (not the integration);
* e3 (emulator seed 3, excitation seed 2) has ``ml2/Jy0`` low in all 7 test runs (z
  -1.49, -2.61, -2.44, -1.23, -3.49, -0.93, -3.80; up to -0.7 %); in the two diagnostic
  flights -1.36 and +1.71, and -1.01 and -0.83 with the true timing. The emulator's
  noise is one fixed sequence per seed (two draws a tick, one per SPI transfer, the same
  draws every run), though the closed-loop trajectories of two runs drift apart (up to
  28 pitch and 91 yaw counts between two e3 records), so how far the runs are
  independent draws is not measured. On the lockstep sim (no real time at all; the same
  plant, 0.05 deg noise, 30 s, 8 windows) sim seed 3 gives ``ml2/Jy0`` low with every
  excitation seed tried (0, 1, 2: z -2.98, -2.01, -2.35 at 4096 / 8192 counts): one
  noise realisation can hold a combination 2-3 sigma off whatever the flight, and e3's
  fixed realisation over the emulator (another subsequence of the same seed's draws)
  behaves like that, so its miss need not be the real-time path's. The same six lockstep
  flights (excitation seed 2 with sim seeds 3-6, excitation seeds 0, 1 with sim seed 3)
  covered 51 of 54 at 4096 / 8192 counts and 48 of 54 at the emulated panel's 2048 /
  4096: the coarse panel's quantisation (the 0.05 deg noise is 0.28 pitch counts, a weak
  dither) makes the intervals somewhat optimistic without any real time;
* the criterion itself: the combinations come in groups correlated at 0.99 and more
  (``Kyp/Jy0``, ``Kyy/Jy0``, ``By/Jy0``; ``Kpp/Jtp`` with ``mgl/Jtp``), so they miss
  together. Drawn from the fits' own covariances (the three records of the quiet run,
  200000 draws), a fit whose standard errors are exactly right still covers fewer than
  90 % of the 27 intervals in 22 % of the runs, and in 27 % once e3's ``ml2/Jy0`` is a
  miss (as its noise makes it). So this test, as specified, fails now and then even
  with correct standard errors; more flights (not a looser criterion) would make it
  decisive.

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
