"""Small test doubles for the loop's own logic: a fake clock, a fake driver, a fake bank.

They are honest for the loop's scheduling and safety logic, which is what the tests that
use them assert; the real sim driver and switched bank are exercised by the CLI tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from aero_rt.drivers.base import AeroDriver, Disturbance, Measurement

__all__ = ["ConstantProfile", "FakeBank", "FakeClock", "FakeDriver"]


class FakeClock:
    """Deterministic clock: time only moves when the loop sleeps or a stall advances it.

    ``wake_latency_ns`` is added to every wake-up (a fixed, known lateness).
    """

    def __init__(self, start_ns: int = 1_000_000_000, wake_latency_ns: int = 0) -> None:
        self.t = start_ns
        self.wake_latency_ns = wake_latency_ns
        self.sleeps: list[int] = []

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.sleeps.append(deadline_ns)
        self.t = max(self.t, deadline_ns) + self.wake_latency_ns

    def advance(self, ns: int) -> None:
        self.t += ns


class FakeDriver(AeroDriver):
    """A device whose measurements come from a function of the read count.

    ``on_read(n)`` may stall (advance the fake clock), raise, or return a
    ``(theta, psi, t_s)`` override; by default the pitch follows ``theta_fn(n)`` and the
    timestamp advances 0.02 s per read.
    """

    scheme = "fake"

    def __init__(
        self,
        theta_fn: Callable[[int], float] = lambda n: 0.0,
        on_read: Callable[[int], tuple[float, float, float] | None] | None = None,
        lockstep: bool = False,
        supports_disturbances: bool = True,
    ) -> None:
        super().__init__(24.0)
        self.theta_fn = theta_fn
        self.on_read = on_read
        self.lockstep = lockstep
        self.supports_disturbances = supports_disturbances
        self.reads = 0
        self.writes: list[tuple[float, float]] = []
        self.amps: list[bool] = []
        self.injected: list[tuple[int, Disturbance]] = []  # (reads so far, disturbance)
        self.write_error: Exception | None = None

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read(self) -> Measurement:
        n = self.reads
        self.reads += 1
        theta, psi, t_s = self.theta_fn(n), 0.0, 0.02 * n
        if self.on_read is not None:
            out = self.on_read(n)
            if out is not None:
                theta, psi, t_s = out
        return Measurement(theta=theta, psi=psi, t_s=t_s)

    def _write(self, v_pitch: float, v_yaw: float) -> None:
        if self.write_error is not None and self.amps and self.amps[-1]:
            raise self.write_error
        self.writes.append((v_pitch, v_yaw))

    def _set_amplifiers(self, on: bool) -> None:
        self.amps.append(on)

    def _inject(self, disturbance: Disturbance) -> None:
        self.injected.append((self.reads, disturbance))


class FakeBank:
    """Returns a constant voltage (or a per-step function); ``fault_at`` sets a fault."""

    def __init__(self, volts: tuple[float, float] = (5.0, -1.0), fault_at: int = -1) -> None:
        self.u = np.zeros(2)
        self.volts = volts
        self.i_s = 1
        self.fault = 0
        self.fault_at = fault_at
        self.steps = 0
        self.reset_calls = 0
        self.refs: list[tuple[float, float]] = []

    def reset(self, y: np.ndarray, r: np.ndarray) -> None:
        self.reset_calls += 1

    def step(self, t_s: float, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        self.refs.append((float(r[0]), float(r[1])))
        if self.steps == self.fault_at:
            self.fault = 1
            self.u[:] = 0.0
        else:
            self.u[0], self.u[1] = self.volts
        self.steps += 1
        return self.u


class ConstantProfile:
    def __init__(self, theta: float = 0.1, psi: float = 0.0) -> None:
        self.theta, self.psi = theta, psi

    def at(self, t_s: float) -> tuple[float, float]:
        return self.theta, self.psi


def nan_after(n0: int) -> Callable[[int], float]:
    return lambda n: math.nan if n >= n0 else 0.0
