"""The safety supervisor: when to leave the loop for the safe state, and why.

The safe state is 0 V on both motors and the amplifiers off (the driver's
``deactivate()``). The supervisor decides and keeps the books; the loop
(:mod:`aero_rt.runtime.loop`) acts on its verdicts at once. Trips (every window and limit is
stated in seconds or degrees in ``[safety]``; :meth:`Supervisor.bind` turns windows into
ticks of the run's period):

==========================  ===================================================  ===============
cause                       rule                                                 bit
==========================  ===================================================  ===============
pitch outside its travel    ``|theta| > safety.pitch_travel_deg`` (66: the end   FAULT_TRAVEL
                            stops, about +-62 deg, plus 4 deg for the encoder
                            preset). Armed from the first reading, in every
                            mode: no real pitch reads there, so the encoder
                            sign, offset or counts per revolution are wrong
pitch soft limit            ``|theta| > safety.pitch_soft_limit_deg``. On the    FAULT_PITCH_LIMIT
                            nose-up side always; on the nose-down (resting)
                            side once the pitch has been inside the limit (the
                            AERO rests on its -60 deg stop before lift-off) or
                            whenever the pitch motor pushes nose-down. During a
                            ramp-down the AERO may settle onto its resting stop;
                            a ramp that drives it there ends at once (0 V, an
                            orderly end); everything else still trips
motor against its axis      an axis whose motor has been at >=                   FAULT_MOTION
                            ``safety.stall_fraction`` of the voltage limit, one
                            sign, for ``safety.stall_window_s`` (0.8 s) and has
                            not moved ``safety.stall_progress_deg`` (1 deg) its
                            way within that window: a reversed encoder sign
                            (the reading moves against the motor), a stuck
                            encoder (the reading does not change) or an axis
                            held on a stop or jammed. At 85 % of 24 V the pitch
                            motor's torque is 1.6 times gravity's largest, so
                            a free AERO always moves its way; only a push of
                            more than 1.6 N m against it, for as long as the
                            window, looks the same
command chatter             the total variation of a motor voltage over          FAULT_CHATTER
                            ``safety.chatter_window_s`` (2 s) exceeds
                            ``safety.chatter_v_per_s`` (300 V/s) times the
                            window: bang-bang between the limits
yaw rate                    the measured yaw moves faster than                   FAULT_YAW_RATE
                            ``safety.yaw_rate_limit_deg_s`` (600 deg/s; the
                            model's top speed at 24 V is 311 deg/s): a glitch
                            in the multi-turn count
pitch rate                  the measured pitch rate, taken over                  FAULT_PITCH_RATE
                            ``safety.rate_span_s`` (0.02 s, at least a period),
                            beyond ``safety.pitch_rate_limit_deg_s`` (700
                            deg/s; the model's top speed at 24 V is 544 deg/s,
                            nose-down with gravity): a jump of the count
motion the voltages cannot  the measured pitch rate, nose-up or nose-down,       FAULT_IMPLAUSIBLE
make                        beyond ``safety.motion_margin`` (1.25) times the
                            model's speed envelope that way: the top speed the
                            applied voltages, gravity at the measured pitch,
                            the centrifugal torque of the measured yaw rate and
                            an external torque of ``safety.motion_torque_nm``
                            (5 N m: pushes and model error) can reach, the
                            envelope following the voltages with the pitch's
                            own time constant ``(J_p + m l^2) / B_p`` (eq. 14).
                            A reading that jumps, a panel that restarts (the
                            counters back at 0) or a count too small read
                            this way within a tick or two
stale measurement           the driver timestamp has not advanced for            FAULT_STALE
                            ``safety.stale_s`` (0.1 s)
measurement not finite      NaN/inf pitch or yaw                                 FAULT_MEASUREMENT
controller fault            the bank's ``fault`` bits are non-zero (kept in      FAULT_CONTROLLER
                            the low bits of the record's ``fault``)
controller output           a non-finite voltage                                 FAULT_COMMAND
overruns                    late or skipped deadlines in a row for               FAULT_OVERRUN
                            ``loop.max_miss_s`` (0.1 s)
driver error / timeout      any :class:`~aero_rt.drivers.errors.DriverError`   FAULT_DRIVER
record write failed         the record cannot be written (a full disk): ramp     FAULT_RECORD
                            down, then stop
second signal               a stop signal during the ramp-down of the first:     FAULT_SIGNAL
                            0 V at once
fault signal                one of :data:`FAULT_SIGNALS` that the kernel raised  FAULT_SIGNAL
                            for this process and that did not end it
any other exception         0 V at once, the exception is the reason             FAULT_EXCEPTION
==========================  ===================================================  ===============

Both rate rules skip a reading that follows the first one by less than the span: the
first comparison is with the reading one span before. A pitch counts per revolution set
too high (the reading moves slower than the AERO) is not distinguishable from a slower
plant by the motion: the motor-against-its-axis rule catches the AERO held on its stop.

The yaw has no travel limit: it turns freely through a slip ring (multi-turn counts by
design); a runaway is caught by the motor-against-its-axis rule and the yaw-rate limit.

Orderly stops are not trips. The end of the duration ramps down and ends *cleanly*; an
operator's stop, a ``stop`` command, any of :data:`STOP_SIGNALS` (SIGINT, SIGTERM,
SIGHUP, SIGQUIT, SIGUSR1, ...) or any of :data:`FAULT_SIGNALS` (SIGABRT, SIGSEGV, ...)
that another process sent (``kill``; systemd's watchdog sends SIGABRT), ramps the
voltages to 0 over ``safety.rampdown_s``, ends cleanly too (exit code 0) and marks the
ramp-down's rows in the record's ``fault`` with :data:`STOP_SIGNAL` or
:data:`STOP_COMMAND` (status bits, not trips). Every trip makes the run not clean (exit
code 1). Bits 0-7 of the record's ``fault`` are the controller's own
(``aero_rt.controllers.bank.FAULT_MEASUREMENT`` = 1, ``FAULT_STATE`` = 2).
"""

from __future__ import annotations

import contextlib
import math
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from aero_rt.model.config import SafetyConfig
from aero_rt.model.plant import PlantParams

__all__ = [
    "FAULT_CHATTER",
    "FAULT_COMMAND",
    "FAULT_CONTROLLER",
    "FAULT_DRIVER",
    "FAULT_EXCEPTION",
    "FAULT_IMPLAUSIBLE",
    "FAULT_MEASUREMENT",
    "FAULT_MOTION",
    "FAULT_OVERRUN",
    "FAULT_PITCH_LIMIT",
    "FAULT_PITCH_RATE",
    "FAULT_RECORD",
    "FAULT_SIGNAL",
    "FAULT_SIGNALS",
    "FAULT_STALE",
    "FAULT_TRAVEL",
    "FAULT_YAW_RATE",
    "STOP_COMMAND",
    "STOP_SIGNAL",
    "STOP_SIGNALS",
    "Supervisor",
    "describe_fault",
    "hold_fault_signals",
    "signal_name",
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
FAULT_TRAVEL = 1 << 17
FAULT_MOTION = 1 << 18
FAULT_CHATTER = 1 << 19
FAULT_YAW_RATE = 1 << 20
FAULT_RECORD = 1 << 21
FAULT_PITCH_RATE = 1 << 22
FAULT_IMPLAUSIBLE = 1 << 23
#: Status bits (not trips): the rows of an operator's orderly stop, by signal or command.
STOP_SIGNAL = 1 << 24
STOP_COMMAND = 1 << 25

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
    FAULT_TRAVEL: "pitch outside its travel",
    FAULT_MOTION: "motor against its axis",
    FAULT_CHATTER: "command chatter",
    FAULT_YAW_RATE: "yaw rate",
    FAULT_RECORD: "record",
    FAULT_PITCH_RATE: "pitch rate",
    FAULT_IMPLAUSIBLE: "motion the voltages cannot make",
    STOP_SIGNAL: "operator stop (signal)",
    STOP_COMMAND: "operator stop (command)",
}

_ASYNC_FATAL = ("SIGHUP", "SIGINT", "SIGQUIT", "SIGTERM", "SIGUSR1", "SIGUSR2", "SIGALRM",
                "SIGVTALRM", "SIGPROF", "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGXCPU")


def _stop_signals() -> tuple[int, ...]:
    sigs = [int(getattr(signal, n)) for n in _ASYNC_FATAL if hasattr(signal, n)]
    if hasattr(signal, "SIGRTMIN"):
        sigs += range(int(signal.SIGRTMIN), int(signal.SIGRTMAX) + 1)
    return tuple(dict.fromkeys(sigs))


#: Signals whose default action ends the process and that can arrive from outside at any
#: time; during a run each one is an operator's stop (ramp-down, exit code 0), like SIGINT.
#: Not here: SIGKILL and SIGSTOP (cannot be caught), SIGSEGV, SIGBUS, SIGILL, SIGFPE,
#: SIGABRT, SIGTRAP and SIGSYS (held and told apart by their sender instead:
#: :data:`FAULT_SIGNALS`), SIGPIPE and SIGXFSZ (the interpreter ignores them: the failed write
#: raises instead), and any signal whose disposition is not the default when the run
#: starts (``nohup`` ignores SIGHUP on purpose; a profiler owns SIGPROF).
STOP_SIGNALS: tuple[int, ...] = _stop_signals()


def _fault_signals() -> tuple[int, ...]:
    names = ("SIGABRT", "SIGTRAP", "SIGSYS", "SIGBUS", "SIGFPE", "SIGILL", "SIGSEGV")
    return tuple(int(getattr(signal, n)) for n in names if hasattr(signal, n))


#: Signals the kernel raises for a fault in the process itself and that another process can
#: send too. During a run they are *held* (blocked, :func:`hold_fault_signals`) and taken
#: at each tick with ``sigtimedwait``, whose ``si_code`` says who raised them: one sent by
#: a process (``si_code <= 0``: ``kill``, ``sigqueue``, ``tgkill``) is an operator's stop
#: like SIGINT. A real fault (a SIGSEGV of a bad memory access) cannot wait: the kernel
#: delivers a held synchronous fault with its default action at once, the process ends
#: (no Python code runs in a faulted process), its device is closed by the kernel and the
#: board's or the bridge's watchdog leaves 0 V and the amplifiers off.
FAULT_SIGNALS: tuple[int, ...] = _fault_signals()


@contextmanager
def hold_fault_signals() -> Iterator[tuple[int, ...]]:
    """Block :data:`FAULT_SIGNALS` in the calling thread for the duration (see there).

    Threads started inside inherit the block, so a process-directed signal stays pending
    for the loop to take; the caller holds them from before its first thread. On exit the
    ones still pending (sent after the loop's last tick) are taken and dropped, and the
    previous mask comes back. Yields the held signals (empty where the platform has no
    ``pthread_sigmask``).
    """
    sigs = FAULT_SIGNALS if hasattr(signal, "pthread_sigmask") else ()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs) if sigs else set()
    try:
        yield sigs
    finally:
        if sigs:
            drop = [s for s in sigs if s not in old]
            while drop and signal.sigtimedwait(drop, 0) is not None:
                pass
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def signal_name(signum: int) -> str:
    """``SIGHUP``, ``SIGRTMIN+3``, ...: the name of a signal number."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        rtmin = int(getattr(signal, "SIGRTMIN", 0))
        return f"SIGRTMIN+{signum - rtmin}" if rtmin and signum >= rtmin else f"signal {signum}"


def describe_fault(bits: int) -> str:
    """Names of the set fault bits, comma-separated (``"none"`` for 0)."""
    names = [name for bit, name in _NAMES.items() if bits & bit]
    return ", ".join(names) if names else "none"


class _Window:
    """Readings of one axis while its motor is held at a large voltage of one sign.

    A ring of ``(t, y)`` samples, preallocated: the tick allocates nothing that outlives it.
    """

    __slots__ = ("count", "i", "n", "sign", "t", "t0", "y")

    def __init__(self, n: int) -> None:
        self.n = n
        self.t = [0.0] * n
        self.y = [0.0] * n
        self.i = 0
        self.count = 0
        self.sign = 0
        self.t0 = 0.0

    def start(self, sign: int, t0: float, y0: float) -> None:
        self.sign, self.t0, self.count, self.i = sign, t0, 0, 0
        self.push(t0, y0)

    def push(self, t: float, y: float) -> None:
        self.t[self.i] = t
        self.y[self.i] = y
        self.i = (self.i + 1) % self.n
        if self.count < self.n:
            self.count += 1


class _Chatter:
    """Running total variation of one motor voltage over the last ``n`` ticks."""

    __slots__ = ("count", "d", "i", "n", "total", "v")

    def __init__(self, n: int) -> None:
        self.n = n
        self.d = [0.0] * n
        self.i = 0
        self.count = 0
        self.total = 0.0
        self.v = 0.0

    def push(self, v: float) -> float:
        dv = abs(v - self.v)
        self.v = v
        i = self.i
        self.total += dv - self.d[i]
        self.d[i] = dv
        self.i = (i + 1) % self.n
        if self.i == 0:
            self.total = math.fsum(self.d)  # no drift from the running sum
        if self.count < self.n:
            self.count += 1
        return self.total


class Supervisor:
    """Trip rules and trip bookkeeping for one run (see the module docstring).

    Parameters
    ----------
    cfg : aero_rt.model.config.SafetyConfig
        Limits, windows (seconds) and the ramp-down time.
    max_miss_s : float
        Late or skipped deadlines in a row for this long trip (``loop.max_miss_s``), s.
    plant : PlantParams, optional
        The model whose speed envelope the pitch motion is checked against (``[plant]``;
        Table 1 when ``None``).

    Every watchdog is stated in seconds; :meth:`bind` turns it into ticks of the run's
    period (``max_consecutive_misses``, ``stale_ticks``: at least one).
    """

    def __init__(self, cfg: SafetyConfig, max_miss_s: float = 0.1,
                 plant: PlantParams | None = None) -> None:
        self.cfg = cfg
        self.plant = plant if plant is not None else PlantParams()
        self.pitch_rate_limit = math.radians(cfg.pitch_rate_limit_deg_s)
        self.max_miss_s = float(max_miss_s)
        self.pitch_limit_rad = math.radians(cfg.pitch_soft_limit_deg)
        self.travel_rad = math.radians(cfg.pitch_travel_deg)
        self.yaw_rate_limit = math.radians(cfg.yaw_rate_limit_deg_s)
        self.tripped = False
        self.fault = 0
        self.reasons: list[str] = []
        self.stop_reason = ""
        self.operator_stop = False
        self.stop_bits = 0
        self.signal_name = ""
        self.signal_count = 0
        self._held: tuple[int, ...] = ()  # FAULT_SIGNALS held during signals()
        self.armed = False
        self.settled = False
        self._last_t = -math.inf
        self._stale = 0
        self._rate_t = math.nan
        self._rate_psi = math.nan
        self._rate_dt_min = 0.0  # the shortest time a yaw rate is taken over (bind: T)
        self.bind(0.02, 24.0)

    def bind(self, period_s: float, voltage_limit: float) -> None:
        """Set the run's period (s) and motor voltage limit (V); resets the motion watch.

        The windows of ``[safety]`` are in seconds; here they become ring sizes in ticks of
        this period. The loop calls it with its own period and the driver's limit.
        """
        if not (period_s > 0.0 and voltage_limit > 0.0):
            raise ValueError(f"period {period_s!r} s, voltage limit {voltage_limit!r} V: "
                             "expected numbers > 0")
        cfg = self.cfg
        self.period_s = float(period_s)
        self.voltage_limit = float(voltage_limit)
        self.max_consecutive_misses = max(1, round(self.max_miss_s / period_s))
        self.stale_ticks = max(1, round(cfg.stale_s / period_s))
        self.large_v = cfg.stall_fraction * self.voltage_limit
        self.stall_window = cfg.stall_window_s
        self.stall_progress = math.radians(cfg.stall_progress_deg)
        n = math.ceil(cfg.stall_window_s / period_s - 1e-9) + 2
        self._windows = (_Window(n), _Window(n))
        nc = max(1, round(cfg.chatter_window_s / period_s))
        self._chatter = (_Chatter(nc), _Chatter(nc))
        self.chatter_limit_v = cfg.chatter_v_per_s * nc * period_s
        self._prev_t = math.nan
        self._prev_y = [math.nan, math.nan]
        self._rate_dt_min = self.period_s
        # the pitch rate over the span: a ring of (t, theta, psi, envelope up, down)
        self.rate_span = max(cfg.rate_span_s, self.period_s)
        nr = math.ceil(self.rate_span / period_s - 1e-9) + 1
        self._ring = [[0.0] * 5 for _ in range(nr)]
        self._ring_i = 0
        self._ring_n = 0
        p = self.plant
        self._jt = p.pitch_inertia
        top = ((abs(p.Kpp) + abs(p.Kpy)) * self.voltage_limit + p.m * p.g * p.l
               + cfg.motion_torque_nm) / p.Bp
        self._env = [top, top]  # nose-up, nose-down bounds, rad/s (start: the widest)

    @property
    def reason(self) -> str:
        """One line: the trip reasons in order, or the reason of a clean stop."""
        if self.reasons:
            first = [self.stop_reason] if self.operator_stop else []
            return "; then ".join(first + self.reasons)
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

    def operator(self, reason: str, bits: int) -> None:
        """An operator's orderly stop (a signal or a ``stop`` command): clean, marked ``bits``."""
        self.operator_stop = self.operator_stop or not self.stop_reason
        if not self.stop_reason:
            self.stop_bits |= bits
        self.stopping(reason)

    # ------------------------------------------------------------------ measurement
    def check_measurement(
        self, theta: float, psi: float, t_dev: float, *, limits: bool = True,
        v_pitch: float = 0.0,
    ) -> int:
        """Finiteness, the stale watchdog, the pitch travel and soft limit, the yaw rate.

        Parameters
        ----------
        theta, psi : float
            Measured pitch and yaw, rad.
        t_dev : float
            The driver's timestamp, s.
        limits : bool
            False during a ramp-down: the AERO may then settle onto its resting stop; if the
            ramp's voltage drives it there, :attr:`settled` becomes true and the loop ends
            the ramp at once.
        v_pitch : float
            The pitch voltage acting since the last tick, V (its sign says whether the motor
            pushes the pitch into the nose-down stop).

        Returns
        -------
        int
            The trip bits, or 0.
        """
        if not (math.isfinite(theta) and math.isfinite(psi)):
            return self.trip(
                FAULT_MEASUREMENT, f"measurement not finite (pitch {theta!r}, yaw {psi!r})"
            )
        return (self._check_stale(t_dev) or self._check_pitch(theta, limits, v_pitch)
                or self._check_yaw_rate(psi, t_dev))

    def _check_stale(self, t_dev: float) -> int:
        """The stale watchdog: the driver's timestamp must advance."""
        if t_dev > self._last_t:
            self._last_t = t_dev
            self._stale = 0
            return 0
        self._stale += 1
        if self._stale < self.stale_ticks:
            return 0
        return self.trip(
            FAULT_STALE,
            f"stale measurement: driver timestamp stuck at {t_dev:.6f} s for "
            f"{self._stale} ticks (limit {self.stale_ticks}: "
            f"safety.stale_s = {self.cfg.stale_s:g} s)",
        )

    def _check_pitch(self, theta: float, limits: bool, v_pitch: float) -> int:
        """The pitch travel (always) and the soft limit (see :meth:`check_measurement`)."""
        if abs(theta) > self.travel_rad:
            return self.trip(
                FAULT_TRAVEL,
                f"pitch reads {math.degrees(theta):.1f} deg, outside the physical travel "
                f"+-{self.cfg.pitch_travel_deg:g} deg: pitch encoder sign, preset or counts "
                "per revolution wrong",
            )
        if abs(theta) <= self.pitch_limit_rad:
            self.armed = True
            return 0
        resting = theta < 0.0 and v_pitch >= 0.0  # settling onto the nose-down stop
        if not limits and theta < 0.0 and not resting:
            # a ramp-down that drives the AERO onto its resting stop: it is down, so the
            # ramp ends here (0 V, amplifiers off), an orderly end, not a trip
            self.settled = True
            return 0
        if (limits and self.armed) or not resting:
            return self.trip(
                FAULT_PITCH_LIMIT,
                f"pitch {math.degrees(theta):.1f} deg beyond the soft limit "
                f"+-{self.cfg.pitch_soft_limit_deg:g} deg",
            )
        return 0

    def _check_yaw_rate(self, psi: float, t_dev: float) -> int:
        """The yaw rate between readings: a multi-turn count that jumps is a glitch.

        Taken over at least one period: a reading that follows a late one can come a few
        microseconds after it, and one encoder count over that read as a glitch (at 1 kHz
        one count in 71 us is 618 deg/s, a trip of a healthy run); a glitch, a jump of
        many counts, still reads as thousands of deg/s over a period.
        """
        t_r = self._rate_t
        if t_dev > t_r:
            dt = t_dev - t_r
            rate = abs(psi - self._rate_psi) / (dt if dt > self._rate_dt_min
                                                else self._rate_dt_min)
            self._rate_t, self._rate_psi = t_dev, psi
            if rate > self.yaw_rate_limit:
                return self.trip(
                    FAULT_YAW_RATE,
                    f"yaw rate {math.degrees(rate):.0f} deg/s beyond "
                    f"{self.cfg.yaw_rate_limit_deg_s:g} deg/s: a glitch in the yaw count",
                )
        elif t_r != t_r:  # the first reading
            self._rate_t, self._rate_psi = t_dev, psi
        return 0

    # ------------------------------------------------------------------ pitch rate
    def check_rate(self, t_dev: float, theta: float, psi: float, v_pitch: float,
                   v_yaw: float) -> int:
        """The pitch-rate limit and the motion envelope of the voltages; trip bits or 0.

        The envelope is eq. (14)'s pitch equation bounded: ``(J_p + m l^2) theta'' = K_pp
        V_mp + K_py V_my - B_p theta' - m g l cos(theta) - m l^2 sin(theta) cos(theta)
        psi'^2 + tau`` with ``|tau| <= safety.motion_torque_nm``; the largest speed either
        way follows its target ``(+-(K_pp V_mp + K_py V_my - m g l cos theta) + |centrifugal|
        + tau_max) / B_p`` with the time constant ``(J_p + m l^2) / B_p``.

        Parameters
        ----------
        t_dev : float
            The driver's timestamp of the reading, s.
        theta, psi : float
            The (finite) measurement, rad.
        v_pitch, v_yaw : float
            The voltages applied since the previous reading, V.
        """
        ring, n = self._ring, len(self._ring)
        i = self._ring_i
        if self._ring_n and t_dev <= ring[(i - 1) % n][0]:
            return 0  # no new reading (the stale watchdog's business)
        p, cfg = self.plant, self.cfg
        # the envelope, advanced over the time since the previous reading
        dt = t_dev - ring[(i - 1) % n][0] if self._ring_n else 0.0
        psi_rate = 0.0
        if self._ring_n:
            prev = ring[(i - 1) % n]
            psi_rate = (psi - prev[2]) / max(dt, self.period_s)
        drive = p.Kpp * v_pitch + p.Kpy * v_yaw - p.m * p.g * p.l * math.cos(theta)
        spare = (abs(p.m * p.l * p.l * math.sin(theta) * math.cos(theta)) * psi_rate * psi_rate
                 + cfg.motion_torque_nm)
        decay = math.exp(-dt * p.Bp / self._jt)
        env = self._env
        for d, target in ((0, (drive + spare) / p.Bp), (1, (spare - drive) / p.Bp)):
            env[d] = target + (env[d] - target) * decay
        slot = ring[i]
        slot[0], slot[1], slot[2], slot[3], slot[4] = t_dev, theta, psi, env[0], env[1]
        self._ring_i = (i + 1) % n
        had = self._ring_n
        self._ring_n = min(had + 1, n)
        if had < n - 1:
            return 0  # not yet a span of readings
        old = ring[self._ring_i] if had >= n else ring[0]
        span = t_dev - old[0]
        if span < self.rate_span - 1e-9:
            return 0
        rate = (theta - old[1]) / span
        if abs(rate) > self.pitch_rate_limit:
            return self.trip(
                FAULT_PITCH_RATE,
                f"pitch rate {math.degrees(rate):+.0f} deg/s over {span * 1e3:.0f} ms beyond "
                f"{cfg.pitch_rate_limit_deg_s:g} deg/s, faster than the AERO flies: a jump of "
                "the pitch count (encoder, panel restart) or a blow",
            )
        d = 0 if rate > 0.0 else 1
        bound = cfg.motion_margin * max(env[d], old[3 + d], 0.0)
        if abs(rate) > bound:
            way = ("nose-up", "nose-down")[d]
            return self.trip(
                FAULT_IMPLAUSIBLE,
                f"pitch moved {math.degrees(rate):+.0f} deg/s {way} over {span * 1e3:.0f} ms "
                f"with the motors at {v_pitch:+.1f} / {v_yaw:+.1f} V, beyond the "
                f"{math.degrees(bound):.0f} deg/s they can make (safety.motion_margin "
                f"{cfg.motion_margin:g}, motion_torque_nm {cfg.motion_torque_nm:g}): the "
                "pitch reading jumped (encoder glitch, panel restart) or its counts per "
                "revolution are too small",
            )
        return 0

    # ------------------------------------------------------------------ motion
    def check_motion(self, t_s: float, theta: float, psi: float, v_pitch: float,
                     v_yaw: float) -> int:
        """The motor-against-its-axis rule and the chatter detector; trip bits or 0.

        Parameters
        ----------
        t_s : float
            Loop time of this reading, s.
        theta, psi : float
            This tick's (finite) measurement, rad.
        v_pitch, v_yaw : float
            The voltages applied at the previous tick, V: what has acted since then.
        """
        bits = 0
        large = self.large_v
        prev_t = self._prev_t
        for axis, y, v in ((0, theta, v_pitch), (1, psi, v_yaw)):
            c = self._chatter[axis]
            if c.push(v) > self.chatter_limit_v and c.count == c.n:
                bits |= self._chatter_trip(axis, c.total)
            w = self._windows[axis]
            s = 1 if v >= large else (-1 if v <= -large else 0)
            if s == 0 or prev_t != prev_t:
                w.sign = 0
            else:
                if s != w.sign:
                    w.start(s, prev_t, self._prev_y[axis])
                w.push(t_s, y)
                if t_s - w.t0 >= self.stall_window - 1e-9:
                    bits |= self._judge(axis, w, t_s, y, v)
            self._prev_y[axis] = y
        self._prev_t = t_s
        return bits

    def _judge(self, axis: int, w: _Window, t_s: float, y: float, v: float) -> int:
        s = w.sign
        lo = t_s - self.stall_window - 1e-9
        y_min = y_max = y
        t_first, y_first = t_s, y
        for j in range(w.count):
            tj = w.t[j]
            if tj < lo:
                continue
            yj = w.y[j]
            y_min = min(y_min, yj)
            y_max = max(y_max, yj)
            if tj < t_first:
                t_first, y_first = tj, yj
        progress = (y - y_min) if s > 0 else (y_max - y)
        if progress >= self.stall_progress:
            return 0
        name = ("pitch", "yaw")[axis]
        win = f"{t_s - t_first:.2f} s"
        net = s * (y - y_first)
        if y_max == y_min:
            why = (f"{name} reading unchanged at {math.degrees(y):.1f} deg for {win} with the "
                   f"{name} motor at {v:+.1f} V: stuck encoder, or the {name} held (on a stop, "
                   "by hand)")
        elif net <= -self.stall_progress:
            why = (f"{name} moved {math.degrees(s * net):+.1f} deg in {win} against the {name} "
                   f"motor at {v:+.1f} V: {name} encoder sign reversed, or pushed harder than "
                   "the motor")
        else:
            why = (f"{name} moved only {math.degrees(progress):.2f} deg its way in {win} with "
                   f"the {name} motor at {v:+.1f} V (expected "
                   f"{self.cfg.stall_progress_deg:g} deg): held on a stop, jammed or stuck")
        w.sign = 0
        return self.trip(FAULT_MOTION, why)

    def _chatter_trip(self, axis: int, total: float) -> int:
        name = ("pitch", "yaw")[axis]
        win = self.cfg.chatter_window_s
        return self.trip(
            FAULT_CHATTER,
            f"{name} voltage chatter: {total:.0f} V of change in {win:g} s ("
            f"{total / win:.0f} V/s, limit {self.cfg.chatter_v_per_s:g} V/s)",
        )

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.signal_name = signal_name(signum)
        self.signal_count += 1

    def poll_signals(self) -> int:
        """Take the held :data:`FAULT_SIGNALS` that are pending (one tick's look, no wait).

        One that a process sent counts as a stop signal (:attr:`signal_name` names it and
        the sender's pid; the loop ramps down); one the kernel raised for this process
        trips at once. Returns the trip bits, or 0.
        """
        held = self._held
        if not held:
            return 0
        info = signal.sigtimedwait(held, 0)
        while info is not None:
            name = signal_name(info.si_signo)
            if info.si_code > 0:  # raised by the kernel: a fault of this process
                return self.trip(FAULT_SIGNAL, f"{name} raised by a fault in this process "
                                               f"(si_code {info.si_code}): stopped at once")
            self.signal_name = f"{name} from pid {info.si_pid}"
            self.signal_count += 1
            info = signal.sigtimedwait(held, 0)
        return 0

    @contextmanager
    def signals(self) -> Iterator[None]:
        """Catch :data:`STOP_SIGNALS` and hold :data:`FAULT_SIGNALS` for the duration (main
        thread only; elsewhere a no-op).

        Only signals whose disposition is the default (or Python's SIGINT handler) are
        taken over: one that is ignored stays ignored. The handler only sets
        :attr:`signal_name`; the loop turns it into a ramp-down at its next tick (a sleep
        interrupted by the signal resumes to its deadline). The held fault signals are
        taken by :meth:`poll_signals`, once a tick; the handler serves them too, for a
        process-directed one that the kernel gives to a thread that was started before
        they were held (a BLAS worker's): it is another process's or that thread's (the
        main thread's own real faults end the process, see :data:`FAULT_SIGNALS`).
        """
        old: dict[int, Any] = {}
        main = True
        try:
            for sig in STOP_SIGNALS + FAULT_SIGNALS:
                current = signal.getsignal(sig)
                if current is signal.SIG_DFL or current is signal.default_int_handler:
                    old[sig] = signal.signal(sig, self._on_signal)
        except ValueError:  # not the main thread
            main = False
        held = hold_fault_signals() if main else contextlib.nullcontext(())
        try:
            with held as sigs:
                self._held = sigs
                try:
                    yield
                finally:
                    self._held = ()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
