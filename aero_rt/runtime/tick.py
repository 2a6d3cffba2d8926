"""The phases of one tick (:class:`TickPhases`), in order: wait for the deadline, read,
orders, guard, control, write, record, chores; :class:`aero_rt.runtime.loop.ControlLoop`
runs them."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from aero_rt.drivers.base import Disturbance
from aero_rt.drivers.errors import DriverError
from aero_rt.runtime.events import EventLog
from aero_rt.runtime.faults import (
    FAULT_COMMAND,
    FAULT_CONTROLLER,
    FAULT_DRIVER,
    FAULT_EXCEPTION,
    FAULT_OVERRUN,
    FAULT_RECORD,
    FAULT_SIGNAL,
    STOP_COMMAND,
    STOP_SIGNAL,
)
from aero_rt.runtime.operator import BankSwap, Operator, Reference
from aero_rt.runtime.safety import Supervisor
from aero_rt.runtime.timing import ThreadAccount

__all__ = ["MODE_RAMP", "MODE_RUN", "Bank", "TickPhases"]


class Bank(Protocol):
    """The part of :class:`aero_rt.controllers.bank.SwitchedBank` the loop uses."""

    i_s: int
    fault: int

    def reset(self, y: np.ndarray, r: np.ndarray) -> None: ...

    def step(self, t_s: float, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The volts ``(V_mp, V_my)`` as a ``(2,)`` float array; ``y``, ``r`` are ``(2,)``
        float arrays (rad)."""
        ...


_UNKNOWN = (math.nan, math.nan)


class _TripError(Exception):
    """Internal: the supervisor tripped during a tick; ``fault`` holds its bits."""

    def __init__(self, fault: int = 0) -> None:
        super().__init__(fault)
        self.fault = fault


class _StopError(Exception):
    """Internal: an orderly stop with nothing left to ramp."""


#: The loop's modes: flying the run, ramping down to its stop.
MODE_RUN, MODE_RAMP = 0, 1


class TickPhases:
    """The tick's phases (see the module docstring), on the state of a
    :class:`~aero_rt.runtime.loop.ControlLoop`, which sets every attribute below."""

    # -- what the run flies and with what
    driver: Any
    bank: Bank
    supervisor: Supervisor
    reference: Reference
    operator: Operator
    banks: BankSwap
    clock: Any
    publisher: Any
    control: Any
    recorder: Any
    status: Callable[[Any], None] | None
    events: EventLog
    # -- the run's settings, in ticks where they are counted
    period_s: float
    period_ns: int
    lockstep: bool
    ramp_ticks: int
    flush_every: int
    status_every: int
    # -- the record buffer, its column views, the tick's vectors and the stream's extras
    buffer: np.ndarray
    y: np.ndarray
    r: np.ndarray
    extra: dict[str, Any]
    _cols: dict[str, np.ndarray]
    _pending: list[Disturbance]
    # -- live state
    n: int
    n_grid: int
    t_s: float
    n_run: int
    late_ticks: int
    missed: int
    _paced: bool
    _record_error: str
    _unmeasured: int
    _flushed: int
    # -- the tick's own state, carried from one tick to the next
    _mode: int
    _ramp_left: int
    _streak: int
    _sig_seen: int
    _stop_bits: int
    _t_last: float
    _prev_wake: int
    _last_applied: tuple[float, float]
    _write_ns: int
    _t0: int
    _t_dev0: float
    _account: bool
    _acct: ThreadAccount

    def _tick(self, i: int, deadline: int) -> tuple[int, tuple[float, float], bool]:
        """Read, orders, guard, control and write for row ``i``: ``(fault, volts, done)``.

        A trip or an orderly stop with nothing to ramp ends the tick at once, at 0 V (a trip
        deactivates the driver before anything else).
        """
        drv, sup = self.driver, self.supervisor
        self._write_ns = -1  # no write issued yet this tick
        try:
            m = self._read(i, deadline)
            self._orders(i)
            self._guard(m)
            vp, vy = self._control()
            applied = self._write(vp, vy)
            # a write the device did not acknowledge: what it applied is not known
            recorded = applied if getattr(drv, "write_confirmed", True) else _UNKNOWN
            done = self._mode == MODE_RAMP and self._ramp_left <= 0
            self._ramp_left -= 1
            return 0, recorded, done
        except _TripError as trip:
            drv.deactivate()  # 0 V, amplifiers off, before anything else
            return trip.fault, (0.0, 0.0), True
        except _StopError:
            return 0, (0.0, 0.0), True
        except Exception as exc:
            drv.deactivate()
            return sup.trip(FAULT_EXCEPTION, f"{type(exc).__name__}: {exc}"), (0.0, 0.0), True

    # ---- wait for the deadline
    def _wait(self, i: int, k: int) -> tuple[int, int, int]:
        """Wait for deadline ``k``: ``(k, deadline, wake)`` in monotonic ns, lateness and
        skips into row ``i``. The tick is late when its deadline passed before the wait or
        it woke a whole period late; whole periods passed are skipped, not caught up."""
        T, clock, c = self.period_ns, self.clock, self._cols
        if self._paced:
            return self._wait_device(i, k)
        if self.lockstep:  # no grid: the device sets the pace, never late (0 in the row)
            wake = clock.now_ns()
            c["tick"][i] = k
            c["period_us"][i] = (wake - self._prev_wake) * 1e-3 if i else 0.0
            self._prev_wake = wake
            self._streak = 0
            return k, wake, wake
        deadline = self._t0 + k * T
        missed = 0
        late_tick = False
        now = clock.now_ns()
        if now > deadline:
            late_tick = True  # the previous tick ran into this period
        else:
            clock.sleep_until_ns(deadline)
            now = clock.now_ns()
        if now - deadline >= T:
            missed = (now - deadline) // T
            k += missed
            deadline += missed * T
            late_tick = True
        return self._note_wait(i, k, deadline, now, missed, late_tick)

    def _wait_device(self, i: int, k: int) -> tuple[int, int, int]:
        """:meth:`_wait` on a device-paced clock: wait for the device's sample ``k``; a
        wake-up a whole period or more behind skips to the newest sample's deadline."""
        T, clock = self.period_ns, self.clock
        late_tick = clock.now_ns() > clock.deadline_ns(k)  # the previous tick ran into it
        wake = clock.wait_sample(k)
        deadline = clock.deadline_ns(k)
        missed = 0
        if wake - deadline >= T:
            missed = (wake - deadline) // T
            k += missed
            wake = clock.wait_sample(k)  # the samples between are in: no wait
            deadline = clock.deadline_ns(k)
            late_tick = True
        return self._note_wait(i, k, deadline, wake, missed, late_tick)

    def _note_wait(self, i: int, k: int, deadline: int, wake: int, missed: int,
                   late_tick: bool) -> tuple[int, int, int]:
        """The wait's counts and row ``i``'s timing columns; ``(k, deadline, wake)``."""
        c = self._cols
        if late_tick:
            self.late_ticks += 1
            self.missed += missed
            self._streak += missed + 1
        else:
            self._streak = 0
        c["tick"][i] = k
        c["late_us"][i] = (wake - deadline) * 1e-3
        c["period_us"][i] = (wake - self._prev_wake) * 1e-3 if i else 0.0
        c["missed"][i] = missed
        self._prev_wake = wake
        return k, deadline, wake

    # ---- read
    def _read(self, i: int, deadline: int) -> Any:
        """Read the device into ``y`` and row ``i``, the loop's time from the grid (lockstep:
        from the device). A failed read records NaN angles and trips."""
        c, r = self._cols, self.r
        try:
            m = self.driver.read()
        except DriverError as exc:
            t_s = (self._t_last + self.period_s if self.lockstep
                   else (deadline - self._t0) * 1e-9)
            c["t_s"][i], c["theta"][i], c["psi"][i] = t_s, math.nan, math.nan
            c["theta_ref"][i], c["psi_ref"][i] = r[0], r[1]
            self._unmeasured = 1
            raise _TripError(self.supervisor.trip(FAULT_DRIVER, f"driver read failed: {exc}")
                             ) from None
        if self.lockstep:
            if i == 0:
                self._t_dev0 = m.t_s
            t_s = m.t_s - self._t_dev0
        elif self._paced:  # the device's grid
            t_s = float(c["tick"][i]) * self.period_s
        else:
            t_s = (deadline - self._t0) * 1e-9
        self.t_s = self.operator.t_s = self._t_last = t_s
        self.y[0], self.y[1] = m.theta, m.psi
        c["t_s"][i], c["theta"][i], c["psi"][i], c["d_pitch"][i] = t_s, m.theta, m.psi, m.d_pitch
        c["d_yaw"][i], c["kick"][i] = m.d_yaw, m.kick
        return m

    # ---- orders: scheduled disturbances, the reference, signals and stop requests
    def _orders(self, i: int) -> None:
        """This tick's disturbances and reference; a wait that woke past the run's last
        deadline, a signal, a stop request or a failed record turns the run into an orderly
        ramp-down (or ends it when there is nothing to ramp)."""
        t_s, sup, pending = self.t_s, self.supervisor, self._pending
        if self._completes(int(self._cols["tick"][i])):
            self._stop(i)  # the grid's end was skipped: this row is the stop's, not the run's
        while pending and (pending[0].t_s or 0.0) <= t_s:
            d = pending.pop(0)
            self.driver.inject(Disturbance(d.kind, d.amplitude, d.duration_s))
            self.events.note(int(self._cols["tick"][i]), t_s, d.kind,  # -- event log
                             source="schedule", amplitude=d.amplitude, duration_s=d.duration_s)
        th_r, ps_r = self.reference.at(t_s)
        self.r[0], self.r[1] = th_r, ps_r
        self._cols["theta_ref"][i], self._cols["psi_ref"][i] = th_r, ps_r
        if sup.poll_signals():
            raise _TripError(FAULT_SIGNAL)
        if sup.signal_count > self._sig_seen:
            sig = sup.signal_name
            if self._sig_seen:
                raise _TripError(sup.trip(FAULT_SIGNAL, f"{sig} received again: stopped at once"))
            self._sig_seen = sup.signal_count
            self._stop_bits |= STOP_SIGNAL
            sup.operator(f"{sig} received", STOP_SIGNAL)
            self.events.note(int(self._cols["tick"][i]), t_s, "stop", source="signal")
            self._stop(i)
        elif self._record_error and not sup.fault & FAULT_RECORD:
            sup.trip(FAULT_RECORD, self._record_error)
            self._stop(i)
        elif self.operator.stop_requested and self._mode == MODE_RUN:
            self._stop_bits |= STOP_COMMAND
            sup.operator(self.operator.stop_requested, STOP_COMMAND)
            self._stop(i)

    def _completes(self, k: int) -> bool:
        """Whether deadline ``k`` lies past the run's grid (then the stop's reason is noted)."""
        if self._mode != MODE_RUN or k < self.n_grid:
            return False
        self.supervisor.stopping(f"completed {self.n_grid * self.period_s:g} s")
        return True

    def _stop(self, i: int) -> None:
        """An orderly stop at row ``i``: the ramp-down, or the end at 0 V if nothing is to
        ramp; either way the run's rows end before row ``i``."""
        if self._mode == MODE_RUN and not self._begin_ramp(i):
            self.n_run = i
            raise _StopError

    def _begin_ramp(self, i: int) -> bool:
        """Start the ramp-down at row ``i``; False when there is nothing to ramp down."""
        if not (self.ramp_ticks > 0 and any(v != 0.0 for v in self._last_applied)):
            return False
        self._mode, self._ramp_left, self.n_run = MODE_RAMP, self.ramp_ticks, i
        return True

    # ---- guard
    def _guard(self, m: Any) -> None:
        """The supervisor on the measurement, on motion and on timing."""
        sup, last = self.supervisor, self._last_applied
        fault = sup.check_measurement(m.theta, m.psi, m.t_s, limits=self._mode == MODE_RUN,
                                      v_pitch=last[0])
        if not fault:
            fault = sup.check_rate(m.t_s, m.theta, m.psi, last[0], last[1])
        if not fault:
            fault = sup.check_motion(self.t_s, m.theta, m.psi, last[0], last[1])
        if not fault and self._mode == MODE_RAMP and sup.settled:
            raise _StopError  # the ramp drove the AERO onto its resting stop: 0 V now
        max_streak = sup.max_consecutive_misses
        if not fault and self._streak >= max_streak:
            fault = sup.trip(FAULT_OVERRUN, f"{self._streak} consecutive deadlines missed "
                                            f"(limit {max_streak}: loop.max_miss_s = "
                                            f"{sup.max_miss_s:g} s)")
        if fault:
            raise _TripError(fault)

    # ---- control
    def _control(self) -> tuple[float, float]:
        """The bank's volts; in a ramp-down its output is scaled linearly to 0 V."""
        if self.banks.ready is not None:
            self._take_bank()
        vp, vy = self.bank.step(self.t_s, self.y, self.r).tolist()  # plain floats
        if self._mode == MODE_RAMP:
            frac = self._ramp_left / self.ramp_ticks if self.ramp_ticks else 0.0
            vp, vy = vp * frac, vy * frac
            return (vp, vy) if math.isfinite(vp) and math.isfinite(vy) else (0.0, 0.0)
        sup, bf = self.supervisor, self.bank.fault
        if bf:  # a bank that says why trips with its own fault bits (the scale check)
            why = getattr(self.bank, "fault_reason", "")
            raise _TripError(sup.trip(bf, why) if why else
                             sup.trip(FAULT_CONTROLLER | bf, f"controller fault {bf:#x}"))
        if not (math.isfinite(vp) and math.isfinite(vy)):
            raise _TripError(sup.trip(FAULT_COMMAND, "controller output not finite"))
        return vp, vy

    def _take_bank(self) -> None:
        """Take the prepared bank over at this tick, before its step (the bumpless
        transfer of :meth:`aero_rt.controllers.bank.SwitchedBank.take_over`); logged as a ``bank``
        event. A stopping loop keeps its bank (the request is refused)."""
        sw = self.banks
        if self._mode != MODE_RUN:
            sw.refuse_ready("the loop is stopping; expected a flying loop")
            return
        ready = sw.ready
        assert ready is not None
        new, path, fut, took = ready
        try:
            new.take_over(self.bank, self.y, self.r)
        except Exception as exc:  # the flying bank flies on
            sw.refuse_ready(f"transfer failed ({type(exc).__name__}: {exc})")
            return
        sw.ready = None
        self.bank = new
        tick = int(self._cols["tick"][self.n])
        self.events.note(tick, self.t_s, "bank")  # -- event log
        sw.taken(tick, self.t_s, new, path, fut, took)

    # ---- write
    def _write(self, vp: float, vy: float) -> tuple[float, float]:
        self._write_ns = self.clock.now_ns()  # issued: the device acts on it from about now
        try:
            applied = self.driver.write(vp, vy)
        except DriverError as exc:
            raise _TripError(self.supervisor.trip(FAULT_DRIVER, f"driver write failed: {exc}")
                             ) from None
        self._last_applied = applied
        return applied

    # ---- record
    def _record(self, i: int, wake: int, fault: int, volts: tuple[float, float]) -> None:
        """Row ``i``'s volts, controller and fault columns (the tripping tick too)."""
        c, bank = self._cols, self.bank
        c["v_pitch"][i], c["v_yaw"][i] = volts
        c["i_s"][i] = bank.i_s
        c["fault"][i] = fault | bank.fault | self._stop_bits
        c["wire_errors"][i] = self.driver.wire_errors
        c["compute_us"][i] = (self.clock.now_ns() - wake) * 1e-3
        issued = self._write_ns
        c["write_us"][i] = (issued - wake) * 1e-3 if issued >= 0 else math.nan
        if self.publisher is not None:
            c["drops"][i] = self.publisher.drops  # dropped before this tick's message
        if self._account:  # the thread's counters (aero_rt.runtime.timing.ThreadAccount)
            self._acct.count(c, i, self.clock)
        else:
            ThreadAccount.unmeasured(c, i)

    # ---- chores: publish, serve, flush, status (slack time)
    def _chores(self, n: int) -> bool:
        """The slack-time chores after row ``n - 1``; False when the record buffer is full."""
        pub, ctl, rec = self.publisher, self.control, self.recorder
        if pub is not None:
            pub.publish(self.buffer[n - 1], self.extra)
            if self.events.unpublished:  # -- event log: the new events, own topic
                self.events.publish(pub)
        if ctl is not None:
            ctl.poll()
        if rec is not None and n - self._flushed >= self.flush_every:
            try:
                rec.write_rows(self.buffer[self._flushed : n])
            except Exception as exc:  # a full disk: stop in order, the record kept whole
                self._record_error = self._record_error or f"record: {exc}"
            self._flushed = n
        if self.status is not None and n % self.status_every == 0:
            try:
                self.status(self)
            except Exception:  # a terminal gone (SIGHUP): no status line, fly on
                self.status = None
        if n >= len(self.buffer):
            self.supervisor.trip(FAULT_EXCEPTION, "record buffer full (internal error)")
            self.driver.deactivate()
            return False
        return True

