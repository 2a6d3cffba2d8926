"""The result of a run: how it ended, what it recorded, its timing."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aero_rt.model.rig import DEFAULT_PERIOD_S
from aero_rt.runtime.timing import LateCauses, TimingStats, late_causes, timing_stats

__all__ = ["LoopResult"]


@dataclass
class LoopResult:
    """How a run ended and what it recorded: ``clean`` without a trip (its duration reached
    or an operator's stop, then ``operator_stop``), ``reason`` in one line, ``fault`` the
    bits of :mod:`aero_rt.runtime.faults`, ``records`` the filled rows, of which the first
    ``run_ticks`` are the controlled run (the rest: its ramp-down, or its stop's row at 0 V);
    ``ref_clamped`` ticks had their pitch reference clamped; ``period_s`` is the loop's
    period, s; ``t0_ns`` its grid's origin (deadline 0) on its clock, ns."""

    clean: bool
    reason: str
    fault: int
    records: np.ndarray
    run_ticks: int
    grid_ticks: int
    late_ticks: int
    missed: int
    rt_policy: str
    exception: BaseException | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    operator_stop: bool = False
    ref_clamped: int = 0
    period_s: float = DEFAULT_PERIOD_S
    #: which bank flew from when (:attr:`aero_rt.runtime.operator.BankSwap.history`)
    banks: list[dict[str, Any]] = field(default_factory=list)
    t0_ns: int = 0

    @property
    def exit_code(self) -> int:
        """0 when the run ended cleanly (an operator's stop included), 1 when it tripped."""
        return 0 if self.clean else 1

    @property
    def ticks(self) -> int:
        return len(self.records)

    def timing(self) -> TimingStats:
        return timing_stats(self.records, self.late_ticks)

    def late_causes(self) -> LateCauses:
        """What the run's late wake-ups met (:func:`late_causes`)."""
        return late_causes(self.records, self.period_s)
