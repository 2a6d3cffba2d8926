"""Marginal speed of ``aero-rt run --lockstep``: a long run against a short one.

Target (issue 12): at least 1000x real time at 50 Hz, measured as the marginal speed of a
long run, so that start-up cancels: 540 s of run (``--duration 600`` minus ``--duration
60``) over the difference of the two commands' times. Each is a whole ``aero-rt run``
process (the default scenario: the paper profile, the push at 17 s and its undisturbed
twin, flown to the end of the level after the push in both, so it cancels; telemetry and
the control socket on, nobody connected). The two take turns, so that a drift in the
machine's speed hits both; medians of ``REPEATS`` pairs. Also printed: the start-up
(``--duration 1 --disturb none``: imports, config, the cached bank, the sockets, the
compiled RK4's cache). The figures are reported, never asserted.

Run: ``python -m benchmarks.lockstep [REPEATS]``.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

__all__ = ["main", "timed"]

SHORT_S, LONG_S = 60.0, 600.0
TARGET_FACTOR = 1000.0
REPEATS = 7


def timed(*args: str) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, the child's own) of ``aero-rt run --lockstep
    --quiet ARGS`` in a fresh interpreter."""
    cmd = [sys.executable, "-m", "aero_rt", "run", "--lockstep", "--quiet", *args]
    before = os.times()
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = os.times()
    cpu = (after.children_user - before.children_user) + (
        after.children_system - before.children_system)
    return wall, cpu


def main(repeats: int = REPEATS) -> None:
    timed("--duration", "1", "--disturb", "none")  # warm the bank and kernel caches
    short, long_ = [], []
    for _ in range(repeats):
        short.append(timed("--duration", f"{SHORT_S:g}"))
        long_.append(timed("--duration", f"{LONG_S:g}"))
    run_s = LONG_S - SHORT_S
    print(f"aero-rt run --lockstep --quiet: --duration {LONG_S:g} against {SHORT_S:g}, "
          f"{repeats} pairs taking turns, medians (min-max):")
    for k, name in ((0, "wall"), (1, "cpu")):
        a = [x[k] for x in long_]
        b = [x[k] for x in short]
        marginal = [run_s / (x - y) for x, y in zip(a, b, strict=True) if x > y]
        print(f"  {name:4s} {statistics.median(a):6.3f} s against {statistics.median(b):6.3f} s: "
              f"{run_s:g} s of run in {statistics.median(a) - statistics.median(b):.3f} s, "
              f"{statistics.median(marginal):.0f}x real time per pair "
              f"({min(marginal):.0f}-{max(marginal):.0f})")
    best = statistics.median(run_s / (x[0] - y[0]) for x, y in zip(long_, short, strict=True)
                             if x[0] > y[0])
    verdict = "met" if best >= TARGET_FACTOR else "NOT met"
    print(f"  target >= {TARGET_FACTOR:g}x on the wall median per pair: {verdict}")
    starts = [timed("--duration", "1", "--disturb", "none") for _ in range(repeats)]
    print(f"start-up (--duration 1 --disturb none): "
          f"{statistics.median(s[0] for s in starts):.2f} s wall, "
          f"{statistics.median(s[1] for s in starts):.2f} s CPU (medians of {repeats})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else REPEATS)
