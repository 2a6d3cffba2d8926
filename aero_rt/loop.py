"""The 50 Hz deadline-scheduled control loop.

Each tick, on an absolute deadline grid ``t0 + k T`` kept in integer nanoseconds of the
monotonic clock (never a relative sleep of one period)::

    driver.read() -> bank.step(t, y, r) -> safety guard -> driver.write()
      -> row into the preallocated record buffer (aero_rt.record.RECORD_DTYPE)
      -> publisher.publish(row, extra) -> control.poll()

Overruns: when a tick's deadline has already passed by the time the loop comes to wait for
it, or the wake-up is a whole period late, the tick is *late* (counted); whole periods that
passed without a tick are *skipped* (``missed`` in the record), never caught up in a burst,
and the grid resumes at the most recent deadline. ``max_consecutive_misses`` late-or-skipped
deadlines in a row trip the safe state.

Lockstep: when ``driver.lockstep`` is true (the simulator advancing one period per read)
the loop never sleeps and takes its time from the device.

Orderly stops (end of the duration, a ``stop`` command, a stop signal: SIGINT, SIGTERM,
SIGHUP, ... :data:`aero_rt.safety.STOP_SIGNALS`) fade the controller out, its output
scaled linearly to 0 over ``safety.rampdown_s``, and then switch the amplifiers off; so
does a record that can no longer be written (a trip). Other faults go to 0 V at once.

The pitch reference that reaches the controller is clamped, on every tick, to the soft
limit ``+-safety.pitch_soft_limit_deg`` whatever composed it (profile, offset, step);
clamped ticks are counted (``LoopResult.ref_clamped``). A ``reference`` request that could
take the composed reference there at any time of the profile is refused.

Garbage collection is frozen after start-up and disabled during the loop.

The clock is injectable (:class:`Clock`: ``now_ns()``, ``sleep_until_ns()``), so the
scheduling logic is tested deterministically against a fake clock.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from aero_rt.events import EventLog
from aero_rt.record import RECORD_DTYPE
from aero_rt.safety import (
    FAULT_COMMAND,
    FAULT_CONTROLLER,
    FAULT_DRIVER,
    FAULT_EXCEPTION,
    FAULT_OVERRUN,
    FAULT_RECORD,
    FAULT_SIGNAL,
    STOP_COMMAND,
    STOP_SIGNAL,
    Supervisor,
)
from drivers.base import Disturbance
from drivers.errors import DriverError

__all__ = [
    "Clock",
    "ControlLoop",
    "LoopResult",
    "MonotonicClock",
    "Profile",
    "TimingStats",
    "timing_stats",
]


class Clock(Protocol):
    """What the loop needs from a clock: integer nanoseconds and an absolute wait."""

    def now_ns(self) -> int:
        """Current time, ns (monotonic)."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Return no earlier than ``deadline_ns`` (absolute, same clock as ``now_ns``)."""
        ...


class MonotonicClock:
    """The real clock: ``time.monotonic_ns`` and an absolute wait.

    CPython 3.11's ``time.sleep`` sleeps with ``clock_nanosleep(CLOCK_MONOTONIC,
    TIMER_ABSTIME)`` on a deadline it computes from the argument, so ``sleep(deadline -
    now)`` with ``now`` read just before is an absolute wait to within a microsecond; the
    interval is always recomputed from the grid, never a fixed period.

    Parameters
    ----------
    spin_us : int
        Busy-wait the last ``spin_us`` microseconds before the deadline. Useful only under a
        real-time policy (under CFS it makes misses worse, see the loop docs): the caller
        passes 0 otherwise.
    """

    def __init__(self, spin_us: int = 0) -> None:
        self.spin_ns = int(spin_us) * 1000

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        wake = deadline_ns - self.spin_ns
        now = time.monotonic_ns()
        if wake > now:
            time.sleep((wake - now) * 1e-9)
        if self.spin_ns:
            mono = time.monotonic_ns
            while mono() < deadline_ns:
                pass


class Profile(Protocol):
    """A reference profile: ``at(t_s) -> (theta_ref, psi_ref)`` in rad."""

    def at(self, t_s: float) -> tuple[float, float]: ...


class Bank(Protocol):
    """The part of :class:`controllers.bank.SwitchedBank` the loop uses."""

    i_s: int
    fault: int

    def reset(self, y: np.ndarray, r: np.ndarray) -> None: ...

    def step(self, t_s: float, y: np.ndarray, r: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class TimingStats:
    """Summary of a run's per-tick timing (microseconds)."""

    ticks: int
    late_median_us: float
    late_p99_us: float
    late_p999_us: float
    late_max_us: float
    compute_median_us: float
    compute_p99_us: float
    period_mean_us: float
    missed: int
    late_ticks: int

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def timing_stats(records: np.ndarray, late_ticks: int | None = None) -> TimingStats:
    """Lateness/compute percentiles of a record array (first tick's period excluded)."""
    n = len(records)
    if n == 0:
        nan = math.nan
        return TimingStats(0, nan, nan, nan, nan, nan, nan, nan, 0, 0)
    late = records["late_us"]
    comp = records["compute_us"]
    per = records["period_us"][1:]
    lt = int(np.count_nonzero(records["missed"])) if late_ticks is None else late_ticks
    return TimingStats(
        ticks=n,
        late_median_us=float(np.median(late)),
        late_p99_us=float(np.percentile(late, 99)),
        late_p999_us=float(np.percentile(late, 99.9)),
        late_max_us=float(np.max(late)),
        compute_median_us=float(np.median(comp)),
        compute_p99_us=float(np.percentile(comp, 99)),
        period_mean_us=float(np.mean(per)) if len(per) else math.nan,
        missed=int(np.sum(records["missed"])),
        late_ticks=lt,
    )


@dataclass
class LoopResult:
    """How a run ended and what it recorded.

    ``clean`` is true when the run ended without a trip: its duration reached, or an
    operator's orderly stop (a ``stop`` command or a stop signal; then ``operator_stop`` is
    true); ``reason`` says why it ended in one line; ``fault`` holds the trip bits of
    :mod:`aero_rt.safety`; ``records`` is the filled part of the record buffer, of which
    the first ``run_ticks`` are the controlled run (the rest is the final ramp-down, or
    the tripping row of a failed read, which has no measurement);
    ``ref_clamped`` counts the ticks whose pitch reference was clamped to the soft limit.
    """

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

    @property
    def exit_code(self) -> int:
        """0 when the run ended cleanly (an operator's stop included), 1 when it tripped."""
        return 0 if self.clean else 1

    @property
    def ticks(self) -> int:
        return len(self.records)

    def timing(self) -> TimingStats:
        return timing_stats(self.records, self.late_ticks)


_RUN, _RAMP = 0, 1


class ControlLoop:
    """The deadline loop; see the module docstring.

    Parameters
    ----------
    driver : drivers.base.AeroDriver
        An *open* driver (``INACTIVE``); the loop activates it and always leaves it
        inactive (0 V, amplifiers off).
    bank : SwitchedBank-like
        ``reset(y, r)``, ``step(t_s, y, r) -> (2,) volts``, ``i_s``, ``fault``.
    profile : Profile
        Reference ``at(t_s) -> (theta_ref, psi_ref)``, rad.
    supervisor : aero_rt.safety.Supervisor
        Limits, watchdog, signals; the trip bookkeeping.
    period_s, duration_s : float
        Grid period T and run length; the run has ``round(duration_s / period_s)`` grid
        deadlines, followed by the ramp-down ticks.
    clock : Clock, optional
        Defaults to :class:`MonotonicClock` (no spin).
    publisher, control, recorder : optional
        ``publish(row, extra) -> bool`` (never blocks); ``poll() -> int`` serving
        :meth:`handle_command`; ``write_rows(rows)`` and ``flush()``.
    disturbances : sequence of Disturbance
        Injected into the device when the loop time reaches their ``t_s``.
    status : callable, optional
        ``status(loop)`` called every ``status_every_s`` seconds from the loop's slack time
        (after the write), e.g. the CLI's one-line live status.
    rt_policy : str
        The policy the process runs under (reported in the stream and the result).
    """

    def __init__(
        self,
        driver: Any,
        bank: Bank,
        profile: Profile,
        supervisor: Supervisor,
        *,
        period_s: float = 0.02,
        duration_s: float = 30.0,
        clock: Clock | None = None,
        publisher: Any = None,
        control: Any = None,
        recorder: Any = None,
        disturbances: Sequence[Disturbance] = (),
        status: Callable[[ControlLoop], None] | None = None,
        status_every_s: float = 0.25,
        flush_every_s: float = 1.0,
        rt_policy: str = "none",
        freeze_gc: bool = True,
    ) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s {period_s!r}: expected a number > 0")
        if not (duration_s > 0.0 and math.isfinite(duration_s)):
            raise ValueError(f"duration_s {duration_s!r}: expected a number > 0")
        self.driver = driver
        self.bank = bank
        self.profile = profile
        self.supervisor = supervisor
        supervisor.bind(float(period_s), float(getattr(driver, "voltage_limit", 24.0)))
        self.period_s = float(period_s)
        self.period_ns = round(period_s * 1e9)
        self.n_grid = max(1, round(duration_s / period_s))
        self.ramp_ticks = round(supervisor.cfg.rampdown_s / period_s)
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.publisher = publisher
        self.control = control
        self.recorder = recorder
        self.status = status
        self.status_every = max(1, round(status_every_s / period_s))
        self.flush_every = max(1, round(flush_every_s / period_s))
        self.rt_policy = rt_policy
        self.freeze_gc = freeze_gc
        self._pending = sorted(
            (d for d in disturbances), key=lambda d: (d.t_s if d.t_s is not None else 0.0)
        )
        # preallocated state (the tick allocates nothing that lives beyond it)
        self.buffer = np.zeros(self.n_grid + self.ramp_ticks + 2, dtype=RECORD_DTYPE)
        self.y = np.zeros(2)
        self.r = np.zeros(2)
        self.extra: dict[str, Any] = {"rt_policy": rt_policy, "tripped": False, "trip_reason": ""}
        # live state, also read by handle_command("status") and the status line
        self.n = 0
        self.t_s = 0.0
        self.k = 0
        self.late_ticks = 0
        self.missed = 0
        self.paused = False
        self._pause_t = 0.0
        self._paused_total = 0.0
        self._ref_fixed = [math.nan, math.nan]
        self._ref_offset = [0.0, 0.0]
        self._stop_requested = ""
        self._record_error = ""
        self._unmeasured = 0  # 1 when the last row is a failed read (NaN angles)
        self.ref_clamped = 0
        self.n_run = 0  # ticks before an orderly stop's ramp-down began
        self._flushed = 0
        # -- event log (aero_rt.events): disturbances and accepted requests at their tick;
        #    the recorder writes it beside the record, the publisher streams it
        self.events = EventLog()
        if recorder is not None and hasattr(recorder, "attach_events"):
            recorder.attach_events(self.events)
        self.extra["period_s"] = self.period_s  # the stream carries the period (the viewer)

    # ------------------------------------------------------------------ commands
    def handle_command(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Serve one control request (already validated by :mod:`aero_rt.control`).

        ``disturb`` injects now (simulated devices only); ``reference`` ``set`` fixes a
        channel's reference (deg), ``step`` adds to it; ``pause`` freezes the profile's
        clock (the controller keeps flying: the reference holds), ``resume`` continues it;
        ``status`` reports; ``stop`` requests an orderly stop (ramp-down, clean exit).
        Never raises: a request that cannot be served gets ``{"ok": False, "error": ...}``.
        """
        try:
            reply = self._handle(cmd)
            if reply.get("ok"):  # -- event log: an accepted request, at the last tick
                self.events.note_request(int(self.buffer["tick"][max(self.n - 1, 0)]),
                                         self.t_s, cmd)
            return reply
        except Exception as exc:  # a bad request must never disturb the loop
            return {"ok": False, "error": f"{cmd.get('cmd', '?')}: {exc}"}

    def _handle(self, cmd: dict[str, Any]) -> dict[str, Any]:
        name = cmd.get("cmd")
        if name == "status":
            return {"ok": True, **self.status_dict()}
        if name == "stop":
            self._stop_requested = self._stop_requested or "stop command"
            return {"ok": True, "stopping": True}
        if name == "pause":
            if not self.paused:
                self.paused, self._pause_t = True, self.t_s
            return {"ok": True, "paused": True}
        if name == "resume":
            if self.paused:
                self._paused_total += self.t_s - self._pause_t
                self.paused = False
            return {"ok": True, "paused": False}
        if name == "disturb":
            if not getattr(self.driver, "supports_disturbances", False):
                return {
                    "ok": False,
                    "error": f"disturb: driver {self.driver.describe()} cannot inject "
                    "disturbances (only simulated devices can; push the AERO by hand)",
                }
            d = Disturbance(
                str(cmd["kind"]), float(cmd["amplitude"]), float(cmd.get("duration_s", 0.0))
            )
            self.driver.inject(d)
            return {"ok": True, "t_s": self.t_s, "kind": d.kind}
        if name == "reference":
            mode = cmd.get("mode")
            if mode not in ("set", "step"):
                return {"ok": False, "error": f"reference: mode {mode!r}: expected set or step"}
            lim = self.supervisor.pitch_limit_rad
            new_fixed = list(self._ref_fixed)
            new_offset = list(self._ref_offset)
            for ch, key in ((0, "theta_deg"), (1, "psi_deg")):
                v = cmd.get(key)
                if v is None:
                    continue
                v = math.radians(float(v))
                if not math.isfinite(v):
                    return {"ok": False, "error": f"reference: {key} must be a finite number"}
                if mode == "set":
                    new_fixed[ch] = v
                elif math.isnan(new_fixed[ch]):
                    new_offset[ch] += v
                else:
                    new_fixed[ch] += v
            theta_now = self._reference(self.t_s, new_fixed, new_offset)[0]
            if abs(theta_now) >= lim:
                return {
                    "ok": False,
                    "error": f"reference: pitch {math.degrees(theta_now):.1f} deg: expected "
                    f"within +-{math.degrees(lim):.1f} deg (the pitch soft limit)",
                }
            reach = self._reach(new_fixed, new_offset)
            if reach >= lim:
                return {
                    "ok": False,
                    "error": f"reference: the profile plus an offset of "
                    f"{math.degrees(new_offset[0]):+.1f} deg reaches "
                    f"{math.degrees(reach):.1f} deg: expected within "
                    f"+-{math.degrees(lim):.1f} deg (the pitch soft limit) at every time",
                }
            self._ref_fixed, self._ref_offset = new_fixed, new_offset
            th, ps = self._reference(self.t_s, new_fixed, new_offset)
            return {"ok": True, "theta_ref_deg": math.degrees(th), "psi_ref_deg": math.degrees(ps)}
        return {"ok": False, "error": f"unknown command {name!r}"}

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
            "tripped": bool(self.extra["tripped"]),
            "trip_reason": str(self.extra["trip_reason"]),
        }

    def _reach(self, fixed: list[float], offset: list[float]) -> float:
        """The largest |pitch reference| the profile plus ``offset`` can compose, rad."""
        if not math.isnan(fixed[0]):
            return abs(fixed[0])
        top = getattr(self.profile, "max_abs_theta", None)
        if top is None:  # a profile that does not say: the per-tick clamp still holds
            return 0.0
        return float(top) + abs(offset[0])

    def _reference(
        self, t_s: float, fixed: list[float], offset: list[float]
    ) -> tuple[float, float]:
        tp = (self._pause_t if self.paused else t_s) - self._paused_total
        th, ps = self.profile.at(tp)
        return (
            fixed[0] if not math.isnan(fixed[0]) else th + offset[0],
            fixed[1] if not math.isnan(fixed[1]) else ps + offset[1],
        )

    # ------------------------------------------------------------------ the loop
    def run(self) -> LoopResult:
        """Run to the end of the duration, a stop or a trip; always ends in the safe state."""
        sup = self.supervisor
        gc_was_enabled = gc.isenabled()
        exc_seen: BaseException | None = None
        with sup.signals():
            try:
                self._start()
                self._loop()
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
        )

    def _start(self) -> None:
        drv = self.driver
        m = drv.read()
        self.y[0], self.y[1] = m.theta, m.psi
        th, ps = self._reference(0.0, self._ref_fixed, self._ref_offset)
        lim = self.supervisor.pitch_limit_rad
        self.r[0], self.r[1] = min(max(th, -lim), lim), ps
        self.bank.reset(self.y, self.r)
        self._t_dev0 = m.t_s  # lockstep: replaced by the first tick's device time
        drv.activate()
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        gc.disable()

    def _finish(self) -> None:
        sup = self.supervisor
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

    def _loop(self) -> None:
        drv, bank, sup, clock = self.driver, self.bank, self.supervisor, self.clock
        buf = self.buffer
        c_t, c_tick, c_th, c_ps = buf["t_s"], buf["tick"], buf["theta"], buf["psi"]
        c_thr, c_psr, c_vp, c_vy = buf["theta_ref"], buf["psi_ref"], buf["v_pitch"], buf["v_yaw"]
        c_is, c_d, c_late, c_comp = buf["i_s"], buf["d_pitch"], buf["late_us"], buf["compute_us"]
        c_miss, c_fault, c_drops = buf["missed"], buf["fault"], buf["drops"]
        c_per, c_wire = buf["period_us"], buf["wire_errors"]
        c_dy, c_kick = buf["d_yaw"], buf["kick"]
        y, r = self.y, self.r
        T = self.period_ns
        lockstep = bool(getattr(drv, "lockstep", False))
        max_streak = sup.max_consecutive_misses
        pub, ctl, rec = self.publisher, self.control, self.recorder
        extra = self.extra
        pending = self._pending
        n_grid = self.n_grid
        lim = sup.pitch_limit_rad
        stop_bits = 0
        t_last = -self.period_s
        mode = _RUN
        ramp_left = 0
        streak = 0
        sig_seen = 0
        prev_wake = 0
        last_applied = (0.0, 0.0)
        t0 = clock.now_ns() + (0 if lockstep else T)
        k = 0
        i = 0
        while True:
            if mode == _RUN and k >= n_grid:
                sup.stopping(f"completed {n_grid * T * 1e-9:g} s")
                if not self._can_ramp(last_applied):
                    break
                mode, ramp_left = _RAMP, self.ramp_ticks
                self.n_run = i
            # ---- wait for deadline k (skip whole periods that already passed)
            deadline = t0 + k * T
            missed = 0
            late_tick = False
            if lockstep:
                wake = deadline = clock.now_ns()  # no grid: the device sets the pace
            else:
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
                wake = now
            if late_tick:
                self.late_ticks += 1
                self.missed += missed
                streak += missed + 1
            else:
                streak = 0
            c_tick[i] = k
            c_late[i] = (wake - deadline) * 1e-3
            c_per[i] = (wake - prev_wake) * 1e-3 if i else 0.0
            c_miss[i] = missed
            prev_wake = wake
            fault = 0
            applied = (0.0, 0.0)
            recorded = applied
            try:
                # ---- read
                try:
                    m = drv.read()
                except DriverError as exc:
                    # the row keeps the real time; no measurement: NaN, not a level AERO at 0
                    t_s = t_last + self.period_s if lockstep else (deadline - t0) * 1e-9
                    c_t[i], c_th[i], c_ps[i] = t_s, math.nan, math.nan
                    c_thr[i], c_psr[i] = r[0], r[1]
                    self._unmeasured = 1
                    fault = sup.trip(FAULT_DRIVER, f"driver read failed: {exc}")
                    raise _TripError from None
                if lockstep:
                    if i == 0:
                        self._t_dev0 = m.t_s
                    t_s = m.t_s - self._t_dev0
                else:
                    t_s = (deadline - t0) * 1e-9
                self.t_s = t_s
                t_last = t_s
                theta = m.theta
                y[0], y[1] = theta, m.psi
                c_t[i], c_th[i], c_ps[i], c_d[i] = t_s, theta, m.psi, m.d_pitch
                c_dy[i], c_kick[i] = m.d_yaw, m.kick
                while pending and (pending[0].t_s or 0.0) <= t_s:
                    d = pending.pop(0)
                    drv.inject(Disturbance(d.kind, d.amplitude, d.duration_s))
                    self.events.note(k, t_s, d.kind, source="schedule",  # -- event log
                                     amplitude=d.amplitude, duration_s=d.duration_s)
                th_r, ps_r = self._reference(t_s, self._ref_fixed, self._ref_offset)
                if not -lim <= th_r <= lim:  # whatever composed it: never past the limit
                    th_r = lim if th_r > 0.0 else -lim
                    self.ref_clamped += 1
                r[0], r[1] = th_r, ps_r
                c_thr[i], c_psr[i] = th_r, ps_r
                # ---- signals, stop requests and a failed record turn into a ramp-down
                if sup.signal_count > sig_seen:
                    sig = sup.signal_name
                    if sig_seen:
                        fault = sup.trip(FAULT_SIGNAL, f"{sig} received again: stopped at once")
                        raise _TripError
                    sig_seen = sup.signal_count
                    stop_bits |= STOP_SIGNAL
                    sup.operator(f"{sig} received", STOP_SIGNAL)
                    if mode == _RUN:
                        if not self._can_ramp(last_applied):
                            raise _StopError
                        mode, ramp_left = _RAMP, self.ramp_ticks
                        self.n_run = i
                elif self._record_error and not sup.fault & FAULT_RECORD:
                    sup.trip(FAULT_RECORD, self._record_error)
                    if mode == _RUN:
                        if not self._can_ramp(last_applied):
                            raise _StopError
                        mode, ramp_left = _RAMP, self.ramp_ticks
                        self.n_run = i
                elif self._stop_requested and mode == _RUN:
                    stop_bits |= STOP_COMMAND
                    sup.operator(self._stop_requested, STOP_COMMAND)
                    if not self._can_ramp(last_applied):
                        raise _StopError
                    mode, ramp_left = _RAMP, self.ramp_ticks
                    self.n_run = i
                # ---- guard on the measurement, on motion and on timing
                fault = sup.check_measurement(theta, m.psi, m.t_s, limits=mode == _RUN,
                                              v_pitch=last_applied[0])
                if not fault:
                    fault = sup.check_motion(t_s, theta, m.psi, last_applied[0], last_applied[1])
                if not fault and mode == _RAMP and sup.settled:
                    raise _StopError  # the ramp drove the AERO onto its resting stop: 0 V now
                if not fault and streak >= max_streak:
                    fault = sup.trip(
                        FAULT_OVERRUN, f"{streak} consecutive deadlines missed (limit {max_streak})"
                    )
                if fault:
                    raise _TripError
                # ---- controller (or the ramp)
                if mode == _RUN:
                    u = bank.step(t_s, y, r)
                    bf = bank.fault
                    if bf:
                        fault = sup.trip(FAULT_CONTROLLER | bf, f"controller fault {bf:#x}")
                        raise _TripError
                    vp, vy = float(u[0]), float(u[1])
                    if not (math.isfinite(vp) and math.isfinite(vy)):
                        fault = sup.trip(FAULT_COMMAND, "controller output not finite")
                        raise _TripError
                else:
                    # the controller fades out: its output scaled down to 0 V, so that a
                    # stop during a saturated climb does not hold the climb's voltage
                    # (a frozen 24 V carried the nose past the soft limit)
                    frac = ramp_left / self.ramp_ticks if self.ramp_ticks else 0.0
                    u = bank.step(t_s, y, r)
                    vp, vy = float(u[0]) * frac, float(u[1]) * frac
                    if not (math.isfinite(vp) and math.isfinite(vy)):
                        vp = vy = 0.0
                # ---- write
                try:
                    applied = drv.write(vp, vy)
                except DriverError as exc:
                    fault = sup.trip(FAULT_DRIVER, f"driver write failed: {exc}")
                    raise _TripError from None
                last_applied = applied
                # a write the device did not acknowledge: what it applied is not known
                recorded = applied if getattr(drv, "write_confirmed", True) else _UNKNOWN
                done = mode == _RAMP and ramp_left <= 0
                ramp_left -= 1
            except (_TripError, _StopError) as flow:
                recorded = (0.0, 0.0)
                done = True
                if isinstance(flow, _TripError):
                    drv.deactivate()  # 0 V, amplifiers off, before anything else
            except Exception as exc:
                drv.deactivate()
                fault = sup.trip(FAULT_EXCEPTION, f"{type(exc).__name__}: {exc}")
                recorded = (0.0, 0.0)
                done = True
            # ---- record (the tripping tick too), publish, serve control
            c_vp[i], c_vy[i] = recorded
            c_is[i] = bank.i_s
            c_fault[i] = fault | bank.fault | stop_bits
            c_wire[i] = drv.wire_errors
            c_comp[i] = (clock.now_ns() - wake) * 1e-3
            i += 1
            self.n = i
            if pub is not None:
                c_drops[i - 1] = pub.drops  # dropped before this tick's message
            if done:
                break
            if pub is not None:
                pub.publish(buf[i - 1], extra)
                if self.events.unpublished:  # -- event log: the new events, own topic
                    self.events.publish(pub)
            if ctl is not None:
                ctl.poll()
            # ---- slack-time chores, throttled
            if rec is not None and i - self._flushed >= self.flush_every:
                try:
                    rec.write_rows(buf[self._flushed : i])
                except Exception as exc:  # a full disk: stop in order, the record kept whole
                    self._record_error = self._record_error or f"record: {exc}"
                self._flushed = i
            if self.status is not None and i % self.status_every == 0:
                try:
                    self.status(self)
                except Exception:  # a terminal gone (SIGHUP): no status line, fly on
                    self.status = None
            if i >= len(buf):
                sup.trip(FAULT_EXCEPTION, "record buffer full (internal error)")
                drv.deactivate()
                break
            k += 1
        self.k = k + 1

    def _can_ramp(self, last_applied: tuple[float, float]) -> bool:
        """Whether an orderly stop has anything to ramp down (else it stops at once)."""
        return self.ramp_ticks > 0 and any(v != 0.0 for v in last_applied)


_UNKNOWN = (math.nan, math.nan)


class _TripError(Exception):
    """Internal: the supervisor tripped during a tick (already recorded)."""


class _StopError(Exception):
    """Internal: an orderly stop with nothing left to ramp."""
