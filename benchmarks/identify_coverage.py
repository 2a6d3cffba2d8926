"""Are the identification's standard errors right over the emulator? ``python -m
benchmarks.identify_coverage [--flights N] [--first-seed S]``.

Flies ``N`` identification experiments (``aero-rt identify --fly``, 30 s each, one at a
time, real time) through ``qflex2-serial://`` and a fresh ``aero-rt emulate`` each, with
the perturbed plant and the 0.05 deg sensor noise of ``tests/identify_emulator_test.py``,
but every flight with its own emulator and excitation seed (``S``, ``S + 1``, ...): the
emulator's noise is one fixed sequence per seed, so flights of the same seed repeat much
of their error (over eleven runs of the test's three seeds, seed 3's ``ml2/Jy0`` averaged
-1.8 sigma), and only distinct seeds are independent draws. Then fits each record (8
windows, as the test does) and prints, per record, ``z = (estimate - truth) / stderr`` of
the nine combinations and the joint chi-square ``d' C^-1 d``; and over the records the
2-sigma coverage, the mean ``z^2`` per combination (1 for correct standard errors) and the
mean chi-square (9), each with its expected spread.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCALES = {"Kpp": 0.85, "m": 1.15, "Jy": 0.8, "By": 1.1}
NOISE_DEG = 0.05
SECONDS = 30.0


def _fly(record: Path, seed: int, seconds: float) -> None:
    """One experiment through a fresh emulator of ``seed`` (excitation seed ``seed``)."""
    scales = [a for k, v in SCALES.items() for a in ("--scale", f"{k}={v}")]
    emu = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "emulate", "--seed", str(seed), "--noise-deg",
         str(NOISE_DEG), *scales],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        if " on /dev/" not in line:
            raise SystemExit(f"identify_coverage: aero-rt emulate did not start: {line!r}")
        pty = line.split(" on ", 1)[1].split()[0]
        fly = subprocess.run(
            [sys.executable, "-m", "aero_rt", "identify", "--fly", str(record), "--driver",
             f"qflex2-serial://{pty}?max_bad=50", "--duration", str(seconds), "--seed",
             str(seed), "--config", str(REPO / "tests" / "shared_machine.toml"), "--quiet"],
            capture_output=True, text=True, cwd=REPO, timeout=seconds + 60)
        if fly.returncode != 0 or "experiment ended cleanly" not in fly.stdout:
            raise SystemExit(f"identify_coverage: flight {seed} failed: {fly.stderr[-400:]}")
    finally:
        emu.send_signal(2)
        try:
            emu.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            emu.kill()
            emu.communicate()


def _fit(record: Path) -> tuple[np.ndarray, np.ndarray]:
    """The combinations and their covariance fitted to ``record`` (8 windows)."""
    from aero_rt import identify as ident
    from aero_rt.model.config import load_config

    cfg = load_config()
    res = ident.fit([ident.load_record(record, cfg)], cfg, max_windows=8)
    return res.values, res.cov


def main(argv: list[str] | None = None) -> None:
    from aero_rt import identify as ident
    from aero_rt.model.config import load_config

    p = argparse.ArgumentParser(prog="python -m benchmarks.identify_coverage")
    p.add_argument("--flights", type=int, default=12, metavar="N", help="default 12")
    p.add_argument("--first-seed", type=int, default=11, metavar="S", help="default 11")
    p.add_argument("--seconds", type=float, default=SECONDS, help="per flight (default 30)")
    p.add_argument("--keep", metavar="DIR", help="keep the records here")
    args = p.parse_args(argv)
    if args.flights < 1 or args.first_seed < 0:
        p.error("--flights: expected >= 1; --first-seed: expected >= 0")
    truth = ident.combinations_of(load_config().plant.scaled(**SCALES))
    with tempfile.TemporaryDirectory() as tmp:
        where = Path(args.keep or tmp)
        where.mkdir(parents=True, exist_ok=True)
        records = []
        for k in range(args.flights):
            seed = args.first_seed + k
            records.append(where / f"c{seed}.csv")
            print(f"flight {k + 1}/{args.flights} (seed {seed}) ...", file=sys.stderr,
                  flush=True)
            _fly(records[-1], seed, args.seconds)
        with ProcessPoolExecutor(2) as pool:  # the flights are over: fit side by side
            fits = list(pool.map(_fit, records))
    z, chi = [], []
    print("| seed | " + " | ".join(ident.COMBINATIONS) + " | chi-square |")
    print("|---" * (len(ident.COMBINATIONS) + 2) + "|")
    for k, (values, cov) in enumerate(fits):
        d = values - truth
        z.append(d / np.sqrt(np.diag(cov)))
        chi.append(float(d @ np.linalg.solve(cov, d)))
        print(f"| {args.first_seed + k} | " + " | ".join(f"{x:+.2f}" for x in z[-1])
              + f" | {chi[-1]:.2f} |")
    za = np.array(z)
    n = len(za)
    covered = int(np.count_nonzero(np.abs(za) <= 2.0))
    p2 = math.erf(2.0 / math.sqrt(2.0))
    print(f"\n2-sigma intervals holding the truth: {covered} of {za.size} "
          f"({100 * covered / za.size:.1f} %; {100 * p2:.1f} % for correct standard errors)")
    print("mean z^2 per combination (1 +- " f"{math.sqrt(2.0 / n):.2f}): "
          + ", ".join(f"{name} {v:.2f}" for name, v in zip(ident.COMBINATIONS,
                                                          np.mean(za**2, axis=0),
                                                          strict=True)))
    print(f"mean z^2 over all: {np.mean(za**2):.3f}")
    print(f"mean chi-square {np.mean(chi):.2f} (9 +- {math.sqrt(18.0 / n):.2f} for correct "
          f"covariances, {n} records)")


if __name__ == "__main__":
    main(sys.argv[1:])
