"""Cost of one switched-bank step (``SwitchedBank.step``), median and p99 in microseconds.

The paper's bank (designed from the default config), driven by a pitch that sweeps across
the switching boundary and a moving yaw, so the run includes switching ticks. Side by
side, in the same process: the fused product alone (``np.dot(M, v, out=...)``) and the
same update done as separate ``A x``, ``B e``, ``C x``, ``D e`` products, the figure the
fused layout is meant to beat. Target: p99 of a step under 20 us.

Run: ``python -m benchmarks.bank_step``.
"""

from __future__ import annotations

import gc
import math
import time

import numpy as np

__all__ = ["main", "measure"]


def _percentiles(ns: np.ndarray) -> tuple[float, float]:
    us = ns * 1e-3
    return float(np.median(us)), float(np.percentile(us, 99))


def measure(n: int = 50_000) -> dict[str, tuple[float, float]]:
    """Median and p99 (us) of a bank step, of switching steps alone, and of the products."""
    from aero_rt.controllers.bank import SwitchedBank
    from aero_rt.controllers.design import design_bank

    from aero_rt.model.config import load_config

    cfg = load_config(None)
    bank = SwitchedBank.from_data(design_bank(cfg), cfg.bank, cfg.period_s)
    t = np.arange(n) * cfg.period_s
    ys = np.column_stack([0.3 * np.sin(2 * math.pi * t / 4.0), 0.5 * np.sin(t / 3.0)])
    r = np.array([0.1, 0.2])
    times = np.empty(n, dtype=np.int64)
    switched = np.zeros(n, dtype=bool)
    bank.reset(ys[0], r)
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(n):
            y = ys[k]
            tk = float(t[k])
            t0 = clock()
            bank.step(tk, y, r)
            times[k] = clock() - t0
            switched[k] = bank.switched
        # the same per-tick linear algebra, fused versus separate products
        M = bank._M[0][0]  # controller 1 active, no motor saturated
        v = np.zeros(M.shape[1])
        w = np.zeros(M.shape[0])
        rl = bank.realisations[0]
        x = np.zeros(rl.n_states)
        e = np.zeros(2)
        fused = np.empty(n, dtype=np.int64)
        separate = np.empty(n, dtype=np.int64)
        for k in range(n):
            t0 = clock()
            np.dot(M, v, out=w)
            fused[k] = clock() - t0
            t0 = clock()
            x = rl.A @ x + rl.B @ e
            _ = rl.C @ x + rl.D @ e
            separate[k] = clock() - t0
    finally:
        gc.enable()
    return {
        "step": _percentiles(times),
        "step (ticks without a switch)": _percentiles(times[~switched]),
        "step (switching ticks only)": _percentiles(times[switched]),
        "fused product np.dot(M, v, out=)": _percentiles(fused),
        "separate A x + B e, C x + D e": _percentiles(separate),
        "_meta": (float(switched.sum()), float(M.shape[0] * 1000 + M.shape[1])),
    }


def main() -> None:
    fig = measure()
    switches, shape = fig.pop("_meta")
    rows, cols = divmod(int(shape), 1000)
    print(f"paper bank, 2 points, fused matrix {rows}x{cols}; {int(switches)} switching ticks "
          f"of 50000")
    for name, (med, p99) in fig.items():
        print(f"{name:40s} median {med:6.2f} us   p99 {p99:6.2f} us")
    med, p99 = fig["step"]
    print(f"target p99 < 20 us: {'met' if p99 < 20.0 else 'NOT met'} ({p99:.2f} us)")


if __name__ == "__main__":
    main()
