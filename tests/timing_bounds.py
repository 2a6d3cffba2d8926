"""The bounds a fair wall-clock timing test asserts on a shared, noisy CI machine.

From the project's real-time notes (held in every measured run of 1500 ticks): tick count
exact, end drift < 2 periods, mean period within 0.1 %, median lateness < 10 % of the
period, fewer than 1 % of ticks later than half a period.

The loop skips a deadline that passed without a tick (``missed`` in the record) instead of
catching up in a burst, so "tick count exact" is asserted on the deadline grid: every
deadline either ran (a row with that tick number) or is counted as skipped in the row
after it, with nothing lost and nothing counted twice. A skipped deadline is a deadline
served more than a period late, so it counts against the 1 % budget of late deadlines,
together with the ticks that ran more than half a period late. One rare stall of the
shared machine therefore passes; a loop that skips or drifts systematically does not. The
deadlines the loop's own accounting gives to the host (its CPU's steal time, or time the
thread spent neither running, queued nor asleep) are not counted against that budget:
nothing a test flies can cause them.

Every run the tests make here covers at least 500 deadlines, so the 1 % budget is an
allowance of a few late deadlines, never of zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aero_rt.runtime.timing import late_cause_masks

__all__ = ["SHARED_MACHINE_CONFIG", "assert_fair_timing", "assert_grid_exact", "late_deadlines"]

#: The config for end-to-end real-time runs whose subject is not the supervisor's limits:
#: the defaults with the overrun and stale-timestamp limits raised past the host stalls of a
#: shared machine (the file says why, and where each limit is tested instead).
SHARED_MACHINE_CONFIG = str(Path(__file__).with_name("shared_machine.toml"))


def late_deadlines(rec: np.ndarray, period_s: float, *, host: bool = True) -> int:
    """Deadlines served more than half a period late: late ticks plus skipped deadlines.
    ``host=False`` leaves out the rows whose lateness the loop's own accounting gives to
    the host (steal time, a stopped CPU: :func:`aero_rt.runtime.timing.late_cause_masks`)."""
    late = (rec["late_us"] > 0.5 * period_s * 1e6).astype(np.int64) + rec["missed"]
    if not host:
        causes = late_cause_masks(rec, period_s)
        late = np.where(causes["steal"] | causes["stopped"], 0, late)
    return int(np.sum(late))


def assert_grid_exact(rec: np.ndarray, deadlines: int | None = None) -> int:
    """Every deadline of the grid either ran or is counted as skipped; returns the grid's
    length. ``deadlines``, when given, is the exact length of the run's grid (a run without
    a ramp-down): its rows end on its last deadline, or, when a wait woke past it, the one
    row after them is the stop's, at 0 V, and counts the deadlines skipped up to it."""
    tick = rec["tick"].astype(np.int64)
    missed = rec["missed"].astype(np.int64)
    assert len(rec) >= 2, "a timing record needs at least two ticks"
    # tick 0 first, and each gap is exactly the deadlines recorded as skipped
    assert tick[0] == 0 and missed[0] == 0, (tick[0], missed[0])
    bad = np.flatnonzero(np.diff(tick) != 1 + missed[1:])
    assert bad.size == 0, f"tick gaps not matched by the skip count at rows {bad[:5] + 1}"
    n_grid = int(tick[-1]) + 1
    assert n_grid == len(rec) + int(missed.sum())
    if deadlines is not None:
        past = np.flatnonzero(tick >= deadlines)
        if past.size:  # the stop's row: the last, alone past the grid, at 0 V
            assert past.tolist() == [len(rec) - 1], (tick[past[:5]], deadlines)
            assert rec["v_pitch"][-1] == 0.0 == rec["v_yaw"][-1], rec[-1]
            return deadlines
        assert n_grid == deadlines, (n_grid, deadlines)
    return n_grid


def assert_fair_timing(rec: np.ndarray, period_s: float, deadlines: int | None = None) -> None:
    """Assert the fair timing bounds on a record of a real-time run (``period_s`` in s).

    ``deadlines``, when given, is the exact length of the run's deadline grid: the last
    row's tick must be its last deadline.
    """
    T_us = period_s * 1e6
    n_grid = assert_grid_exact(rec, deadlines)
    # end drift: the last wake-up against its own deadline
    assert rec["late_us"][-1] < 2 * T_us, rec["late_us"][-1]
    # mean period on the grid: wake-to-wake time over the deadlines it crossed
    span_us = float(np.sum(rec["period_us"][1:]))
    mean_us = span_us / float(rec["tick"][-1] - rec["tick"][0])
    assert abs(mean_us - T_us) < 1e-3 * T_us, mean_us
    assert np.median(rec["late_us"]) < 0.1 * T_us, np.median(rec["late_us"])
    late, ours = late_deadlines(rec, period_s), late_deadlines(rec, period_s, host=False)
    assert ours < 0.01 * n_grid, (f"{late} of {n_grid} deadlines served > T/2 late, "
                                  f"{late - ours} of them the host's")
