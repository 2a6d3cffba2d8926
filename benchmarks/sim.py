"""Lockstep speed of the simulated AERO: 60 s of simulated time at 50 Hz.

Target: at least 500x faster than real time, i.e. 60 s in under 0.12 s, with the
integrator's default settings (RK4, 4 substeps per 20 ms period). The figure is reported,
never asserted. Printed as a markdown table (the one in docs/sim.md): the cost of each
setting (the Python kernel among them), then where a default tick's time goes (the RK4
steps with eq. 14 in their stages, :func:`aero_rt.model.plant.rk4_fn`, compiled by numba
when it is installed; the driver's read/write).

Run: ``python -m benchmarks.sim [--repeats N]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable, Sequence

from aero_rt.drivers.base import Disturbance
from aero_rt.drivers.registry import open_driver
from aero_rt.drivers.sim import SimDriver

from aero_rt.model.plant import equilibrium, rk4_fn, rk4_kernel

__all__ = ["main", "run_lockstep"]

SIM_SECONDS = 60.0
TARGET_FACTOR = 500.0
#: Default settings, starting at the paper's point 1 (theta_eq = -1 rad = -57.29578 deg).
URL = "sim://?realtime=0&theta0_deg=-57.29577951308232"


def run_lockstep(options: str = "", kernel: str | None = None,
                 **context: object) -> tuple[float, int]:
    """Fly ``SIM_SECONDS`` lockstep from the paper's point 1 (-1 rad) under its u_eq plus
    a 1 Hz wiggle; extra URL ``options`` (``&key=value...``); ``kernel`` replaces the RK4
    kernel ``[sim] kernel`` chose. Returns (seconds, ticks)."""
    d = open_driver(f"{URL}{options}", **context)
    assert isinstance(d, SimDriver)
    if kernel is not None:
        d._rk4 = rk4_fn(d.params, kernel)
    n = round(SIM_SECONDS / d.period_s)
    u_eq = equilibrium(-1.0, d.params)[1]
    vp0, vy0 = float(u_eq[0]), float(u_eq[1])
    wiggle = [0.5 * math.sin(2.0 * math.pi * k * d.period_s) for k in range(n)]
    with d:
        d.activate()
        d.read()
        t0 = time.perf_counter()
        for k in range(n):
            d.write(vp0 + wiggle[k], vy0)
            d.read()
        elapsed = time.perf_counter() - t0
    return elapsed, n


def _best_and_median(fn: Callable[[], float], repeats: int) -> tuple[float, float]:
    times = [fn() for _ in range(repeats)]
    return min(times), statistics.median(times)


def _time_integrator(ticks: int) -> float:
    d = SimDriver(realtime=False, theta0=-1.0)
    d.open()
    t0 = time.perf_counter()
    for _ in range(ticks):
        d._integrate(d.period_s)  # the RK4 loop alone, no read/write
    return time.perf_counter() - t0


def main(argv: Sequence[str] | None = None) -> None:
    """Print the lockstep speed as a markdown table: one row per setting (per-tick best and
    median, the median's real-time factor against the target), then the share of a
    default tick that the RK4 loop alone takes."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim")
    ap.add_argument("--repeats", type=int, default=7, metavar="N",
                    help="runs of each setting (default 7)")
    args = ap.parse_args(argv)
    repeats = args.repeats
    _, ticks = run_lockstep()
    print(f"lockstep {URL}, {SIM_SECONDS:g} s simulated at 50 Hz ({ticks} ticks), "
          f"best and median of {repeats} runs per setting; target: the default at least "
          f"{TARGET_FACTOR:g}x real time on the median")
    print()
    print("| setting | per tick, best (us) | per tick, median (us) | real time x, median |")
    print("|---|---|---|---|")
    variants: list[tuple[str, str, dict[str, object]]] = [
        (f"default: RK4, 4 substeps, {rk4_kernel()[1]} kernel", "", {}),
        ("the Python RK4 kernel", "", {"kernel": "python"}),
        ("noise_deg=0.05", "&noise_deg=0.05", {}),
        ("lag_s=0.01", "&lag_s=0.01", {}),
        ("substeps=8", "&substeps=8", {}),
        ("a pulse pending at t = 59 s", "",
         {"disturbances": [Disturbance("pitch_torque", 0.1, 0.5, t_s=59.0)]}),
    ]
    default_best = math.nan
    for name, opts, ctx in variants:

        def one(o: str = opts, c: dict[str, object] = ctx) -> float:
            return run_lockstep(o, **c)[0]  # type: ignore[arg-type]

        best, med = _best_and_median(one, repeats)
        if math.isnan(default_best):
            default_best = best
        print(f"| {name} | {best / ticks * 1e6:.1f} | {med / ticks * 1e6:.1f} "
              f"| {SIM_SECONDS / med:.0f} |")
    t_i, _ = _best_and_median(lambda: _time_integrator(ticks), repeats)
    print()
    print(f"of a default tick (best of each): the RK4 steps on eq. (14) with the stop checks "
          f"{100 * t_i / default_best:.0f} %, read() and write() through the contract and "
          f"the sensor model {100 * (default_best - t_i) / default_best:.0f} %")


if __name__ == "__main__":
    main()
