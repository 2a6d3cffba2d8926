"""The deadline-scheduled control loop: ticks on an absolute grid ``t0 + k T`` of the
monotonic clock in integer ns (or a device's sample clock, or in lockstep the device's own
time), through the phases of :class:`aero_rt.runtime.tick.TickPhases`. Late ticks are
counted, skipped periods recorded and never caught up; ``loop.max_miss_s`` of them in a row
trip. Orderly stops (the duration's end, a ``stop`` command, a stop signal, a failed record)
ramp the controller out over ``safety.rampdown_s``; other faults go to 0 V at once. Garbage
collection is off during the loop. The design: docs/loop.md.
"""


from __future__ import annotations

import contextlib
import copy
import dataclasses
import gc
import math
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from aero_rt.drivers.base import Disturbance, DriverContext
from aero_rt.drivers.errors import DriverError
from aero_rt.model.rig import Rig
from aero_rt.runtime.events import EventLog
from aero_rt.runtime.faults import FAULT_DRIVER, FAULT_EXCEPTION, FAULT_RECORD
from aero_rt.runtime.operator import BankSwap, Operator, Profile, Reference
from aero_rt.runtime.record import RECORD_DTYPE
from aero_rt.runtime.result import LoopResult
from aero_rt.runtime.safety import Supervisor
from aero_rt.runtime.tick import MODE_RUN, Bank, TickPhases
from aero_rt.runtime.timing import COUNTERS_MEASURED, Clock, MonotonicClock, ThreadAccount

if TYPE_CHECKING:
    from aero_rt.model.config import BankConfig, Config

__all__ = [
    "FLUSH_S",
    "LOCKSTEP_FLUSH_S",
    "LOCKSTEP_SERVE_S",
    "SWITCH_INTERVAL_S",
    "ControlLoop",
    "build_loop",
    "driver_context",
]


#: Wall time between two services of the telemetry and control sockets in a lockstep run, s
#: (their ``serve_every_s``); every tick is still queued for every subscriber.
LOCKSTEP_SERVE_S = 0.001


#: The interpreter's switch interval during a real-time loop, s: how long the loop's thread
#: waits for the GIL held by another Python thread before it asks for it.
SWITCH_INTERVAL_S = 1e-4


#: Run time between two hand-overs of the new record rows to the recorder, s: in real time
#: and in lockstep.
FLUSH_S = 0.02
LOCKSTEP_FLUSH_S = 1.0


class ControlLoop(TickPhases):
    """The deadline loop (see the module docstring): construction builds what a run needs,
    :meth:`run` flies it. Raises ValueError on a period or duration that is not > 0, or a
    fork the run cannot take.

    ``driver``: an open, inactive driver, always left inactive. ``bank``: ``reset(y, r)``,
    ``step(t_s, y, r) -> (2,) volts``, ``i_s``, ``fault``. ``profile``: ``at(t_s) ->
    (theta_ref, psi_ref)``, rad. ``supervisor``: the trip rules. ``period_s``,
    ``duration_s``: the grid's period and the run's length, s. ``clock``: default
    :class:`~aero_rt.runtime.timing.MonotonicClock`. ``publisher``: ``publish(row, extra)``,
    never blocking. ``recorder``: ``write_rows(rows)``, ``flush()``. ``control``:
    ``control(handler) -> server``, whose ``poll()`` serves :meth:`handle_command` once a
    tick. ``disturbances``: injected when the loop's time reaches their ``t_s``. ``status``:
    ``status(loop)`` every ``status_every_s`` s of slack time. ``rt_policy``: the policy the
    process runs under. ``fork_undisturbed``: copy the loop before its first disturbance
    into :attr:`undisturbed`, for :meth:`resume` (lockstep only, no sockets, recorder or
    status). ``switch_interval_s``: the interpreter's during a real-time loop (``None``: left
    as it is). ``bank_cfg``: the ``[bank]`` a ``bank`` request's bank flies with (refused
    without it). ``bank_name``: the first bank's name in :attr:`LoopResult.banks`.
    """

    def __init__(
        self,
        driver: Any,
        bank: Bank,
        profile: Profile,
        supervisor: Supervisor,
        *,
        period_s: float,
        duration_s: float = 30.0,
        clock: Clock | None = None,
        publisher: Any = None,
        control: Callable[[Callable[[dict[str, Any]], Any]], Any] | None = None,
        recorder: Any = None,
        disturbances: Sequence[Disturbance] = (),
        status: Callable[[ControlLoop], None] | None = None,
        status_every_s: float = 0.25,
        flush_every_s: float | None = None,
        rt_policy: str = "none",
        freeze_gc: bool = True,
        fork_undisturbed: bool = False,
        switch_interval_s: float | None = SWITCH_INTERVAL_S,
        bank_cfg: BankConfig | None = None,
        bank_name: str = "",
    ) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s {period_s!r}: expected a number > 0")
        if not (duration_s > 0.0 and math.isfinite(duration_s)):
            raise ValueError(f"duration_s {duration_s!r}: expected a number > 0")
        self.driver = driver
        self.bank = bank
        self.supervisor = supervisor
        if supervisor.period_s != period_s:
            raise ValueError(f"supervisor built for a period of {supervisor.period_s:g} s, "
                             f"expected the loop's {period_s:g} s (Supervisor(..., rig=))")
        limit = getattr(driver, "voltage_limit", supervisor.voltage_limit)
        if supervisor.voltage_limit != limit:
            raise ValueError(f"supervisor built for a voltage limit of "
                             f"{supervisor.voltage_limit:g} V, expected the driver's {limit:g} V "
                             "(Supervisor(..., rig=))")
        self.reference = Reference(profile, supervisor.pitch_limit_rad)
        self.operator = Operator(self.reference, driver, self.status_dict)
        self.period_s = float(period_s)
        self.period_ns = round(period_s * 1e9)
        self.n_grid = max(1, round(duration_s / period_s))
        self.ramp_ticks = round(supervisor.cfg.rampdown_s / period_s)
        self.clock: Any = clock if clock is not None else MonotonicClock()
        self.publisher = publisher
        self.control: Any = control(self.handle_command) if control is not None else None
        self.recorder = recorder
        self.status = status
        self.status_every = max(1, round(status_every_s / period_s))
        self.rt_policy = rt_policy
        self.freeze_gc = freeze_gc
        self.lockstep = bool(getattr(driver, "lockstep", False))
        self.banks = BankSwap(self.period_s, bank_cfg, self._flying, self.lockstep, bank_name)
        self.operator.banks = self.banks
        self.switch_interval_s = None if self.lockstep else switch_interval_s
        self._paced = bool(getattr(self.clock, "paced_by_device", False)) and not self.lockstep
        if flush_every_s is None:
            flush_every_s = LOCKSTEP_FLUSH_S if self.lockstep else FLUSH_S
        self.flush_every = max(1, round(flush_every_s / period_s))
        self._pending = sorted(
            (d for d in disturbances), key=lambda d: (d.t_s if d.t_s is not None else 0.0)
        )
        if fork_undisturbed and not (self.lockstep and publisher is None and recorder is None
                                     and control is None and status is None):
            raise ValueError("fork_undisturbed: expected a lockstep driver and no publisher, "
                             "recorder, control server or status line")
        # -- the undisturbed fork: taken at the top of the first tick whose previous tick's
        #    time is at or past _fork_at_s (None: no fork), at most two ticks before the
        #    disturbance is injected; a fork resumes at _resume_at = (grid k, row i)
        self._fork_at_s: float | None = None
        if fork_undisturbed and self._pending:
            self._fork_at_s = (self._pending[0].t_s or 0.0) - 2.0 * self.period_s
        self.undisturbed: ControlLoop | None = None
        self._resume_at: tuple[int, int] | None = None
        # preallocated state (the tick allocates nothing that lives beyond it)
        self.buffer = np.zeros(self.n_grid + self.ramp_ticks + 2, dtype=RECORD_DTYPE)
        self._cols = {name: self.buffer[name] for name in RECORD_DTYPE.names or ()}
        self.y = np.zeros(2)
        self.r = np.zeros(2)
        self.extra: dict[str, Any] = {"rt_policy": rt_policy, "tripped": False, "trip_reason": "",
                                      "period_s": self.period_s,
                                      "voltage_limit": supervisor.voltage_limit}
        # live state, also read by the status request and the status line
        self.n = 0
        self.t_s = 0.0
        self.k = 0
        self.late_ticks = 0
        self.missed = 0
        self._record_error = ""
        self._unmeasured = 0  # 1 when the last row is a failed read (NaN angles)
        self.n_run = 0  # ticks before an orderly stop's ramp-down began
        self._flushed = 0
        # the tick's own state, carried from one tick to the next
        self._mode = MODE_RUN
        self._ramp_left = 0
        self._streak = 0
        self._sig_seen = 0
        self._stop_bits = 0
        self._t_last = -self.period_s
        self._prev_wake = 0
        self._last_applied = (0.0, 0.0)
        self._write_ns = -1  # when this tick's write was issued, monotonic ns (-1: none)
        self._t0 = 0
        self._t_dev0 = 0.0
        # -- accounting: the thread's counters at the previous row (real time only)
        self._account = COUNTERS_MEASURED and not self.lockstep
        self._acct = ThreadAccount(self.period_s)
        # -- event log (aero_rt.runtime.events): disturbances and accepted requests at their tick;
        #    the recorder writes it beside the record, the publisher streams it
        self.events = EventLog()
        if recorder is not None and hasattr(recorder, "attach_events"):
            recorder.attach_events(self.events)

    @property
    def paused(self) -> bool:
        """Whether the profile's clock is paused."""
        return self.reference.paused

    @property
    def ref_clamped(self) -> int:
        """Ticks whose pitch reference was clamped to the soft limit."""
        return self.reference.clamped

    # ------------------------------------------------------------------ requests
    def handle_command(self, cmd: dict[str, Any]) -> Any:
        """Serve one control request (:class:`aero_rt.runtime.operator.Operator`); never
        raises. An accepted one goes to the event log."""
        reply = self.operator.handle(cmd)
        if isinstance(reply, dict) and reply.get("ok"):  # -- event log: at the last tick
            self.events.note_request(int(self.buffer["tick"][max(self.n - 1, 0)]), self.t_s,
                                     cmd)
        return reply

    def status_dict(self) -> dict[str, Any]:
        """The live state, SI plus degrees for humans."""
        i = max(self.n - 1, 0)
        row = self.buffer[i]
        return {
            "tick": int(row["tick"]),
            "t_s": float(row["t_s"]),
            "theta_deg": math.degrees(float(row["theta"])),
            "psi_deg": math.degrees(float(row["psi"])),
            "theta_ref_deg": math.degrees(float(row["theta_ref"])),
            "psi_ref_deg": math.degrees(float(row["psi_ref"])),
            "v_pitch": float(row["v_pitch"]),
            "v_yaw": float(row["v_yaw"]),
            "i_s": int(row["i_s"]),
            "paused": self.paused,
            "late_ticks": self.late_ticks,
            "missed": self.missed,
            "rt_policy": self.rt_policy,
            "bank_kind": str(getattr(self.bank, "kind", "?")),
            "tripped": bool(self.extra["tripped"]),
            "trip_reason": str(self.extra["trip_reason"]),
        }

    # ------------------------------------------------------------------ the run
    def run(self, clock: Clock | None = None, rt_policy: str | None = None) -> LoopResult:
        """Run to the end of the duration, a stop or a trip; always ends in the safe state.
        ``clock`` and ``rt_policy``: those chosen with the real-time policy, if given."""
        if clock is not None:
            self.clock = clock
            self._paced = bool(getattr(clock, "paced_by_device", False)) and not self.lockstep
        if rt_policy is not None:
            self.rt_policy = self.extra["rt_policy"] = rt_policy
        return self._fly()

    def resume(self, duration_s: float) -> LoopResult:
        """Fly the undisturbed fork (:attr:`undisturbed`) on from its tick to the end of a run
        of ``duration_s``, a stop or a trip; its records begin with the loop's before the
        fork. The caller closes its driver. Raises ValueError on a loop that is no fork or
        a duration outside the fork's time to the loop's."""
        if self._resume_at is None:
            raise ValueError("resume: this loop is no undisturbed fork (see ControlLoop."
                             "undisturbed)")
        n_grid = max(1, round(duration_s / self.period_s)) if math.isfinite(duration_s) else -1
        lo, hi = self._resume_at[0], len(self.buffer) - self.ramp_ticks - 2
        if not lo <= n_grid <= hi:
            raise ValueError(f"resume: duration_s {duration_s!r}: expected from the fork's "
                             f"{lo * self.period_s:g} s to the run's {hi * self.period_s:g} s")
        self.n_grid = n_grid
        return self._fly()

    def __getstate__(self) -> dict[str, Any]:
        # a copy (the undisturbed fork) rebuilds its column views on its own buffer
        state = self.__dict__.copy()
        del state["_cols"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cols = {name: self.buffer[name] for name in RECORD_DTYPE.names or ()}

    def _fork(self, k: int, i: int) -> None:
        """The undisturbed fork, at the top of row ``i`` (grid deadline ``k``)."""
        self._fork_at_s = None
        twin = copy.deepcopy(self)
        twin._pending = []
        twin._resume_at = (k, i)
        self.undisturbed = twin

    def _fly(self) -> LoopResult:
        """:meth:`run`'s and :meth:`resume`'s flight, from the start or from the fork."""
        sup = self.supervisor
        gc_was_enabled = gc.isenabled()
        exc_seen: BaseException | None = None
        switch_was = sys.getswitchinterval()
        if self.switch_interval_s is not None:
            sys.setswitchinterval(self.switch_interval_s)
        with sup.signals():
            try:
                if self._resume_at is None:
                    self._start()
                    self._loop(0, 0)
                else:
                    self._gc_off()
                    self._loop(*self._resume_at)
            except DriverError as exc:
                exc_seen = exc
                sup.trip(FAULT_DRIVER, f"driver: {exc}")
            except Exception as exc:
                exc_seen = exc
                sup.trip(FAULT_EXCEPTION, f"{type(exc).__name__}: {exc}")
            except BaseException as exc:  # KeyboardInterrupt, SystemExit: safe state, then on
                sup.trip(FAULT_EXCEPTION, f"{type(exc).__name__}: {exc}")
                raise
            finally:
                self.driver.deactivate()  # 0 V, amplifiers off on every path
                sys.setswitchinterval(switch_was)
                if gc_was_enabled:
                    gc.enable()
                if self.freeze_gc:
                    gc.unfreeze()
                self._finish()
        return LoopResult(
            clean=not sup.tripped,
            reason=sup.reason or "completed",
            fault=sup.fault,
            records=self.buffer[: self.n],
            run_ticks=self.n_run if self.n_run else self.n - self._unmeasured,
            grid_ticks=self.k,
            late_ticks=self.late_ticks,
            missed=self.missed,
            rt_policy=self.rt_policy,
            exception=exc_seen,
            operator_stop=sup.operator_stop and not sup.tripped,
            ref_clamped=self.ref_clamped,
            period_s=self.period_s,
            banks=list(self.banks.history),
            t0_ns=self._t0,
        )

    def _start(self) -> None:
        drv = self.driver
        m = drv.read()
        self.y[0], self.y[1] = m.theta, m.psi
        self.r[0], self.r[1] = self.reference.at(0.0)
        self.reference.clamped = 0  # the start-up read is no tick
        self.bank.reset(self.y, self.r)
        self._t_dev0 = m.t_s  # lockstep: replaced by the first tick's device time
        drv.activate()
        self._gc_off()
        if self._account:  # the first row counts from here
            self._acct.start(self.clock, self._cols)
        if self._paced:
            self._t0 = self.clock.start()  # deadline 0: the device's next sample
        else:
            self._t0 = self.clock.now_ns() + (0 if self.lockstep else self.period_ns)

    def _gc_off(self) -> None:
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        gc.disable()

    def _finish(self) -> None:
        sup = self.supervisor
        self._acct.close()  # its /proc files (start opens them again)
        self.banks.refuse_ready("the run ended before its switching tick")
        ex = self.extra
        if sup.tripped:
            ex["tripped"] = True
            ex["trip_reason"] = sup.reason
        if self.recorder is not None:
            try:
                self.recorder.write_rows(self.buffer[self._flushed : self.n])
                self._flushed = self.n
                self.recorder.flush()
            except Exception as exc:  # never lose the safe state for a disk error
                if not sup.fault & FAULT_RECORD:
                    sup.trip(FAULT_RECORD, f"record: {exc}")
        if self.publisher is not None and self.n:
            with contextlib.suppress(Exception):
                self.publisher.publish(self.buffer[self.n - 1], ex)
                self.events.publish(self.publisher)  # -- event log: the last ones

    def _loop(self, k: int, i: int) -> None:
        """Ticks from row ``i`` (grid deadline ``k``) until one ends the run."""
        while True:
            if self._fork_at_s is not None and self._t_last >= self._fork_at_s:
                self._fork(k, i)  # before this tick's read: no disturbance injected yet
            if self._completes(k) and not self._begin_ramp(i):
                break
            k, deadline, wake = self._wait(i, k)
            fault, recorded, done = self._tick(i, deadline)
            self._record(i, wake, fault, recorded)
            i += 1
            self.n = i
            if done or not self._chores(i):
                break
            k += 1
        self.k = k + 1

    def _flying(self) -> Any:
        return self.bank



def driver_context(cfg: Config, *, seed: int | None = None,
                   disturbances: Sequence[Disturbance] = (),
                   rig: Rig | None = None) -> DriverContext:
    """The :class:`aero_rt.drivers.base.DriverContext` of a run of ``cfg``: its ``rig``
    (default :meth:`aero_rt.model.rig.Rig.from_config`), plant and ``[sim]``; ``seed``
    (``None``: ``sim.seed``) and the scheduled ``disturbances`` are the run's."""
    return DriverContext(rig=rig if rig is not None else Rig.from_config(cfg), seed=seed,
                         disturbances=tuple(disturbances), plant=cfg.plant, sim=cfg.sim)


def build_loop(cfg: Config, driver: Any, bank: Bank, profile: Profile, *, duration_s: float,
               supervisor: Supervisor | None = None, rig: Rig | None = None,
               **options: Any) -> ControlLoop:
    """The loop of a run of ``cfg``, built the same for every command that flies: the period
    and voltage limit of ``rig`` (default the config's with the driver's facts), unless
    ``supervisor`` is given one of ``[safety]`` and ``loop.max_miss_s`` for that rig, and
    with ``safety.scale_check`` the take-off scale check flown ahead of ``bank``;
    ``options`` are :class:`ControlLoop`'s keywords."""
    if rig is None:
        rig = Rig.from_config(cfg).with_driver(driver)
    if supervisor is None:
        supervisor = Supervisor(cfg.safety, cfg.loop.max_miss_s, cfg.plant, rig=rig)
    options.setdefault("bank_cfg", dataclasses.replace(cfg.bank, voltage_limit=rig.voltage_limit))
    if cfg.safety.scale_check:  # the take-off check flies first (aero_rt.runtime.scalecheck)
        from aero_rt.runtime.scalecheck import scale_checked

        bank, profile = scale_checked(cfg, rig, bank, profile)
    return ControlLoop(driver, bank, profile, supervisor, period_s=rig.period_s,
                       duration_s=duration_s, **options)
