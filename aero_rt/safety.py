"""The safety supervisor: when to leave the loop for the safe state, and why.

The safe state is 0 V on both motors and the amplifiers off (the driver's
``deactivate()``). The supervisor decides and keeps the books; the loop
(:mod:`aero_rt.loop`) acts on its verdicts at once. Trips:

==========================  ===================================================  ===========
cause                       rule                                                 bit
==========================  ===================================================  ===========
pitch soft limit            ``|theta| > safety.pitch_soft_limit_deg``, armed     FAULT_PITCH_LIMIT
                            once the pitch has been inside the limit (the AERO
                            rests on its end stop, beyond the limit, before
                            lift-off); off during the final ramp-down
stale measurement           the driver timestamp has not advanced for            FAULT_STALE
                            ``safety.stale_ticks`` ticks
measurement not finite      NaN/inf pitch or yaw                                 FAULT_MEASUREMENT
controller fault            the bank's ``fault`` bits are non-zero (kept in      FAULT_CONTROLLER
                            the low bits of the record's ``fault``)
controller output           a non-finite voltage                                 FAULT_COMMAND
overruns                    ``loop.max_consecutive_misses`` late or skipped      FAULT_OVERRUN
                            deadlines in a row
driver error / timeout      any :class:`drivers.errors.DriverError`              FAULT_DRIVER
SIGINT / SIGTERM            ramp the voltages to 0 over ``safety.rampdown_s``,   FAULT_SIGNAL
                            then stop; a second signal stops at once
any other exception         0 V at once, the exception is the reason             FAULT_EXCEPTION
==========================  ===================================================  ===========

A run that ends by its duration or by a ``stop`` command also ramps down, and is
*clean* (exit code 0); every trip above makes the run not clean (exit code 1). Bits
0-7 of the record's ``fault`` are the controller's own
(``controllers.bank.FAULT_MEASUREMENT`` = 1, ``FAULT_STATE`` = 2).
"""

from __future__ import annotations

import math
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from aero_rt.config import SafetyConfig

__all__ = [
    "FAULT_COMMAND",
    "FAULT_CONTROLLER",
    "FAULT_DRIVER",
    "FAULT_EXCEPTION",
    "FAULT_MEASUREMENT",
    "FAULT_OVERRUN",
    "FAULT_PITCH_LIMIT",
    "FAULT_SIGNAL",
    "FAULT_STALE",
    "Supervisor",
    "describe_fault",
]

FAULT_PITCH_LIMIT = 1 << 8
FAULT_STALE = 1 << 9
FAULT_MEASUREMENT = 1 << 10
FAULT_CONTROLLER = 1 << 11
FAULT_COMMAND = 1 << 12
FAULT_OVERRUN = 1 << 13
FAULT_DRIVER = 1 << 14
FAULT_SIGNAL = 1 << 15
FAULT_EXCEPTION = 1 << 16

_NAMES = {
    1: "controller: measurement",
    2: "controller: state",
    FAULT_PITCH_LIMIT: "pitch limit",
    FAULT_STALE: "stale measurement",
    FAULT_MEASUREMENT: "measurement not finite",
    FAULT_CONTROLLER: "controller fault",
    FAULT_COMMAND: "controller output",
    FAULT_OVERRUN: "overruns",
    FAULT_DRIVER: "driver",
    FAULT_SIGNAL: "signal",
    FAULT_EXCEPTION: "exception",
}


def describe_fault(bits: int) -> str:
    """Names of the set fault bits, comma-separated (``"none"`` for 0)."""
    names = [name for bit, name in _NAMES.items() if bits & bit]
    return ", ".join(names) if names else "none"


class Supervisor:
    """Trip rules and trip bookkeeping for one run (see the module docstring).

    Parameters
    ----------
    cfg : aero_rt.config.SafetyConfig
        Soft pitch limit, stale-tick count, ramp-down time.
    max_consecutive_misses : int
        Late or skipped deadlines in a row that trip (``loop.max_consecutive_misses``).
    """

    def __init__(self, cfg: SafetyConfig, max_consecutive_misses: int = 5) -> None:
        self.cfg = cfg
        self.max_consecutive_misses = int(max_consecutive_misses)
        self.pitch_limit_rad = math.radians(cfg.pitch_soft_limit_deg)
        self.tripped = False
        self.fault = 0
        self.reasons: list[str] = []
        self.stop_reason = ""
        self.signal_name = ""
        self.signal_count = 0
        self.armed = False
        self._last_t = -math.inf
        self._stale = 0

    @property
    def reason(self) -> str:
        """One line: the trip reasons in order, or the reason of a clean stop."""
        if self.reasons:
            return "; then ".join(self.reasons)
        return self.stop_reason

    def trip(self, bits: int, reason: str) -> int:
        """Record a trip (the loop goes to the safe state); returns ``bits``."""
        self.tripped = True
        self.fault |= bits
        if reason not in self.reasons:
            self.reasons.append(reason)
        return bits

    def stopping(self, reason: str) -> None:
        """Record the reason of an orderly (clean) stop; a trip's reason takes precedence."""
        self.stop_reason = self.stop_reason or reason

    def check_measurement(
        self, theta: float, psi: float, t_dev: float, *, limits: bool = True
    ) -> int:
        """Finiteness, the stale-timestamp watchdog and the soft pitch limit; trip bits or 0."""
        if not (math.isfinite(theta) and math.isfinite(psi)):
            return self.trip(
                FAULT_MEASUREMENT, f"measurement not finite (pitch {theta!r}, yaw {psi!r})"
            )
        if t_dev > self._last_t:
            self._last_t = t_dev
            self._stale = 0
        else:
            self._stale += 1
            if self._stale >= self.cfg.stale_ticks:
                return self.trip(
                    FAULT_STALE,
                    f"stale measurement: driver timestamp stuck at {t_dev:.6f} s for "
                    f"{self._stale} ticks (limit {self.cfg.stale_ticks})",
                )
        lim = self.pitch_limit_rad
        if abs(theta) <= lim:
            self.armed = True
        elif limits and self.armed:
            return self.trip(
                FAULT_PITCH_LIMIT,
                f"pitch {math.degrees(theta):.1f} deg beyond the soft limit "
                f"+-{self.cfg.pitch_soft_limit_deg:g} deg",
            )
        return 0

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.signal_name = signal.Signals(signum).name
        self.signal_count += 1

    @contextmanager
    def signals(self) -> Iterator[None]:
        """Catch SIGINT and SIGTERM for the duration (main thread only; elsewhere a no-op).

        The handler only sets :attr:`signal_name`; the loop turns it into a ramp-down at
        its next tick (a sleep interrupted by the signal resumes to its deadline).
        """
        old: dict[signal.Signals, Any] = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, self._on_signal)
        except ValueError:  # not the main thread
            pass
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
