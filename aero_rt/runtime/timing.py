"""The loop's clock (:class:`Clock`, :class:`MonotonicClock`) and its timing accounting:
:func:`timing_stats`, the loop thread's counters in each row (:class:`ThreadAccount`) and
what each late wake-up met (:func:`late_causes`)."""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

try:  # Linux: the calling thread's own counters
    import resource

    _RUSAGE_THREAD: int | None = resource.RUSAGE_THREAD
except (ImportError, AttributeError):
    _RUSAGE_THREAD = None

__all__ = [
    "COUNTERS_MEASURED",
    "DEVICE_SOFTIRQS",
    "FOLLOW_S",
    "IRQ_STORM",
    "LATE_FRACTION",
    "RUNQ_COVER",
    "Clock",
    "LateCauses",
    "MonotonicClock",
    "ThreadAccount",
    "TimingStats",
    "cpu_getter",
    "late_cause_masks",
    "late_causes",
    "parse_schedstat",
    "parse_softirqs",
    "parse_steal",
    "read_proc",
    "timing_stats",
]

#: Whether this platform gives a thread its own counters (``getrusage(RUSAGE_THREAD)``).
COUNTERS_MEASURED = _RUSAGE_THREAD is not None


class Clock(Protocol):
    """What the loop needs from a clock: integer nanoseconds and an absolute wait."""

    def now_ns(self) -> int:
        """Current time, ns (monotonic)."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Return no earlier than ``deadline_ns`` (absolute, same clock as ``now_ns``)."""
        ...


class MonotonicClock:
    """The real clock: ``time.monotonic_ns`` and an absolute wait (``time.sleep`` of the
    time left to the deadline, recomputed each wait), busy-waiting its last ``spin_us``
    microseconds (for a real-time policy only; 0 otherwise). ``sleep_calls`` and
    ``slept_ns`` count its sleeps and the time they asked for, ``slept_cpu_ns`` the CPU
    time the kernel charged the calling thread across them (its wait for its CPU after a
    wake-up whose preemption the kernel deferred, and the sleeps' own system calls): read
    after the spin begins, or without a spin at the first :meth:`now_ns` after the sleep,
    once it has read the time."""

    def __init__(self, spin_us: int = 0) -> None:
        self.spin_ns = int(spin_us) * 1000
        self.sleep_calls = 0  # each one a voluntary context switch of the calling thread
        self.slept_ns = 0  # the sleeps asked for, ns
        self.slept_cpu_ns = 0  # the thread's CPU time across them, ns
        self._cpu_asleep = -1  # the thread's CPU time as the last sleep began (-1: counted)

    def now_ns(self) -> int:
        t = time.monotonic_ns()
        if self._cpu_asleep >= 0:  # off the wake-up's path: after its time is read
            self.slept_cpu_ns += time.thread_time_ns() - self._cpu_asleep
            self._cpu_asleep = -1
        return t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        wake = deadline_ns - self.spin_ns
        now = time.monotonic_ns()
        if wake > now:
            self.sleep_calls += 1
            self.slept_ns += wake - now
            self._cpu_asleep = time.thread_time_ns()
            time.sleep((wake - now) * 1e-9)
            if self.spin_ns:
                self.slept_cpu_ns += time.thread_time_ns() - self._cpu_asleep
                self._cpu_asleep = -1
        if self.spin_ns:
            mono = time.monotonic_ns
            while mono() < deadline_ns:
                pass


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


# --------------------------------------------------------------------------- the kernel's counters

#: What :class:`ThreadAccount` reads: the calling thread's scheduler statistics, each
#: CPU's times and each CPU's softirq counts.
SCHEDSTAT, STAT, SOFTIRQS = "/proc/thread-self/schedstat", "/proc/stat", "/proc/softirqs"

#: The softirqs a device's interrupt raises (network, block, tasklets): a CPU's
#: interrupt count here. The timer, scheduler and RCU ones follow the clock and the
#: loop's own wake-ups.
DEVICE_SOFTIRQS = frozenset({"HI", "NET_TX", "NET_RX", "BLOCK", "IRQ_POLL", "TASKLET"})

#: Seconds (in rows of the period, at least one) after a late row at which the CPU's
#: counters are read once more, into that later row (the kernel accounts steal time at
#: its next timer tick).
FOLLOW_S = 0.02


def parse_schedstat(text: str) -> tuple[int, int]:
    """``(on_cpu_ns, runnable_ns)`` of a ``/proc/.../schedstat`` line: the time the task
    ran and the time it waited runnable on a run queue. ValueError on other text."""
    f = text.split()
    if len(f) != 3 or not all(x.isdigit() for x in f):
        raise ValueError(f"schedstat {text[:60]!r}: expected three integers")
    return int(f[0]), int(f[1])


def parse_steal(text: str) -> dict[int, int]:
    """Each CPU's steal time so far, in clock ticks (``os.sysconf("SC_CLK_TCK")`` a
    second), from ``/proc/stat`` text: the 8th value of each ``cpuN`` line (0 if absent)."""
    out: dict[int, int] = {}
    for line in text.splitlines():
        if line.startswith("cpu") and line[3:4].isdigit():
            f = line.split()
            out[int(f[0][3:])] = int(f[8]) if len(f) > 8 else 0
    return out


def parse_softirqs(text: str, names: frozenset[str] = DEVICE_SOFTIRQS) -> dict[int, int]:
    """Each CPU's count so far of the softirqs ``names``, from ``/proc/softirqs`` text.
    ValueError when its first line is not the ``CPU0 CPU1 ...`` header."""
    lines = text.splitlines()
    head = lines[0].split() if lines else []
    if not head or not all(c.startswith("CPU") and c[3:].isdigit() for c in head):
        raise ValueError(f"softirqs {text[:60]!r}: expected a header CPU0 CPU1 ...")
    cpus = [int(c[3:]) for c in head]
    out = dict.fromkeys(cpus, 0)
    for line in lines[1:]:
        name, _, counts = line.partition(":")
        if name.strip() in names:
            for cpu, v in zip(cpus, counts.split(), strict=False):
                out[cpu] += int(v)
    return out


def read_proc(fd: int) -> str:
    """A whole ``/proc`` file from its open ``fd``."""
    parts: list[bytes] = []
    off = 0
    while True:
        b = os.pread(fd, 16384, off)
        if not b:
            return b"".join(parts).decode("ascii", "replace")
        parts.append(b)
        off += len(b)


def cpu_getter() -> Callable[[], int]:
    """``sched_getcpu()`` of the C library (-1 where there is none)."""
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).sched_getcpu
        fn.restype, fn.argtypes = ctypes.c_int, []
        return fn
    except (OSError, AttributeError):
        return lambda: -1


class ThreadAccount:
    """The loop thread's counters in its rows (``minflt`` to ``irqs`` of
    :data:`aero_rt.runtime.record.FIELDS`), read by :meth:`count` after each tick's work:
    every row ``getrusage(RUSAGE_THREAD)``, the run-queue wait (with the CPU time the clock's
    ``slept_cpu_ns`` saw charged across its sleeps, taken from the CPU time), the thread's
    CPU time and the time lost (with the clock's ``slept_ns`` where it has one); a late row (as
    :func:`late_causes` counts one) and the first row :data:`FOLLOW_S` after it also the
    steal and :data:`DEVICE_SOFTIRQS` of the late row's CPU since the previous such reading
    (-1 on other rows, and where a file cannot be read). :meth:`start` in the loop's thread."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.late_us = LATE_FRACTION * period_s * 1e6
        self.follow_rows = max(1, math.ceil(FOLLOW_S / period_s - 1e-6))
        self.tick_us = 1e6 / (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)
        self._ru = (0, 0, 0, 0)
        self._sleeps = 0
        self._runq = 0
        self._times = (0, 0, -1)  # monotonic, thread CPU time, the clock's slept_ns (-1: none)
        self._slept_cpu = 0  # the clock's slept_cpu_ns
        self._fds = [-1, -1, -1]  # schedstat (the starting thread's), stat, softirqs
        self._cpu_prev: tuple[Mapping[int, int], Mapping[int, int]] = ({}, {})
        self._late_row = -1  # the late row whose follow-up reading is due
        self._late_cpu = -1
        self._getcpu: Callable[[], int] = lambda: -1

    def start(self, clock: object, cols: Mapping[str, np.ndarray]) -> None:
        """Open the files, take the first counts (of the thread and of the loop's
        ``clock``) and mark the record's (``cols``) steal and interrupt columns not read."""
        self.close()
        cols["steal_us"][:] = -1.0
        cols["irqs"][:] = -1
        for j, path in enumerate((SCHEDSTAT, STAT, SOFTIRQS)):
            try:
                self._fds[j] = os.open(path, os.O_RDONLY)
            except OSError:
                self._fds[j] = -1
        self._getcpu = cpu_getter()
        ru = resource.getrusage(_RUSAGE_THREAD)  # type: ignore[arg-type]
        self._ru = (ru.ru_minflt, ru.ru_majflt, ru.ru_nivcsw, ru.ru_nvcsw)
        self._sleeps = getattr(clock, "sleep_calls", 0)
        self._runq = self._runq_ns() if self._fds[0] >= 0 else 0
        self._cpu_prev = self._cpu_counts()
        self._late_row = -1
        self._slept_cpu = getattr(clock, "slept_cpu_ns", 0)
        self._times = (time.monotonic_ns(), time.thread_time_ns(), getattr(clock, "slept_ns", -1))

    def close(self) -> None:
        for j, fd in enumerate(self._fds):
            if fd >= 0:
                os.close(fd)
                self._fds[j] = -1

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def __deepcopy__(self, memo: dict[int, object]) -> ThreadAccount:
        return ThreadAccount(self.period_s)  # a copy counts afresh (its own files)

    @staticmethod
    def unmeasured(cols: Mapping[str, np.ndarray], i: int) -> None:
        """Row ``i`` of a loop that does not count (lockstep): -1 in every counter."""
        for name in ("minflt", "majflt", "preempts", "blocks", "py_threads", "irqs"):
            cols[name][i] = -1
        for name in ("runq_us", "cpu_us", "lost_us", "steal_us"):
            cols[name][i] = -1.0

    def _runq_ns(self) -> int:
        return int(os.pread(self._fds[0], 128, 0).split()[1])

    def _cpu_counts(self) -> tuple[Mapping[int, int], Mapping[int, int]]:
        st, si = self._fds[1], self._fds[2]
        try:
            return (parse_steal(read_proc(st)) if st >= 0 else {},
                    parse_softirqs(read_proc(si)) if si >= 0 else {})
        except (OSError, ValueError, IndexError):  # not read (-1), never the run's fault
            return {}, {}

    def count(self, cols: Mapping[str, np.ndarray], i: int, clock: object) -> None:
        """Row ``i``'s counters (``cols``: the record's column views; ``clock``: the
        loop's, its ``sleep_calls`` each a voluntary switch of its own)."""
        sleeps = getattr(clock, "sleep_calls", 0)
        ru = resource.getrusage(_RUSAGE_THREAD)  # type: ignore[arg-type]
        prev = self._ru
        cols["minflt"][i] = ru.ru_minflt - prev[0]
        cols["majflt"][i] = ru.ru_majflt - prev[1]
        cols["preempts"][i] = ru.ru_nivcsw - prev[2]
        cols["blocks"][i] = max(0, ru.ru_nvcsw - prev[3] - (sleeps - self._sleeps))
        cols["py_threads"][i] = threading.active_count() - 1
        self._ru = (ru.ru_minflt, ru.ru_majflt, ru.ru_nivcsw, ru.ru_nvcsw)
        self._sleeps = sleeps
        wall, cpu, slept = time.monotonic_ns(), time.thread_time_ns(), \
            getattr(clock, "slept_ns", -1)
        w0, c0, s0 = self._times
        self._times = (wall, cpu, slept)
        # CPU time charged across the sleeps: a wait for the CPU after the wake-up, which a
        # kernel that defers the wake-up's preemption (preempt=none) charges as CPU time
        # and leaves out of schedstat's run-queue wait (its clock update skipped)
        sc = getattr(clock, "slept_cpu_ns", 0)
        charged = max(0, sc - self._slept_cpu)
        self._slept_cpu = sc
        cols["cpu_us"][i] = (cpu - c0 - charged) * 1e-3
        cols["runq_us"][i] = cols["lost_us"][i] = -1.0
        if self._fds[0] >= 0:
            try:
                q = self._runq_ns()
            except (OSError, ValueError, IndexError):  # never the run's fault: not measured
                self.close()
            else:
                cols["runq_us"][i] = (q - self._runq + charged) * 1e-3
                if slept >= 0 and s0 >= 0:
                    lost = (wall - w0) - (cpu - c0) - (q - self._runq) - (slept - s0)
                    cols["lost_us"][i] = lost * 1e-3
                self._runq = q
        if cols["late_us"][i] >= self.late_us or cols["missed"][i] > 0:
            self._late_row, self._late_cpu = i, self._getcpu()
            self._read_cpu(cols, i, self._late_cpu)
        elif self._late_row >= 0 and i - self._late_row >= self.follow_rows:
            self._read_cpu(cols, i, self._late_cpu)
            self._late_row = -1

    def _read_cpu(self, cols: Mapping[str, np.ndarray], i: int, cpu: int) -> None:
        """Row ``i``: CPU ``cpu``'s steal and device softirqs since the previous reading."""
        (steal, irqs), (ps, pi) = self._cpu_counts(), self._cpu_prev
        self._cpu_prev = (steal, irqs)
        if cpu in steal and cpu in ps:
            cols["steal_us"][i] = (steal[cpu] - ps[cpu]) * self.tick_us
        if cpu in irqs and cpu in pi:
            cols["irqs"][i] = irqs[cpu] - pi[cpu]


# --------------------------------------------------------------------------- late wake-ups

#: A wake-up at least this fraction of the period behind its deadline (or after skipped
#: periods) is a *late wake-up* for :func:`late_causes`.
LATE_FRACTION = 0.1

#: A late wake-up "waited runnable" when the run-queue wait of its row and the previous
#: one is at least this fraction of how far behind it woke above the run's median; its
#: CPU "stopped" when the time lost over those rows is, and it did not block beyond its
#: sleeps; it "ran long" when their CPU time is that much above the run's median.
RUNQ_COVER = 0.5

#: A late wake-up met "an interrupt storm" when its CPU's device softirqs since the
#: previous reading came at least this many times the rate of the run's readings, and
#: numbered at least :data:`IRQ_MIN`.
IRQ_STORM, IRQ_MIN = 4.0, 20

#: The causes of :class:`LateCauses`, in the order the summary names them.
CAUSES = ("faults", "preempted", "gil", "blocked", "runnable", "steal", "irq", "stopped",
          "busy")


@dataclass(frozen=True)
class LateCauses:
    """What the late wake-ups of a record met (:func:`late_causes`): their number and how
    many met each of :data:`CAUSES` or none (``unexplained``: the host); one can count
    under several. ``measured``, ``queue_measured``, ``cpu_measured``, ``lost_measured``:
    whether the record holds the thread's counters, its run-queue waits, its CPU's steal
    and softirqs, the time it lost."""

    late: int
    threshold_us: float
    faults: int = 0
    preempted: int = 0
    gil: int = 0
    blocked: int = 0
    runnable: int = 0
    steal: int = 0
    irq: int = 0
    stopped: int = 0
    busy: int = 0
    unexplained: int = 0
    measured: bool = True
    queue_measured: bool = True
    cpu_measured: bool = True
    lost_measured: bool = True

    def describe(self) -> str:
        """``"late wake-ups 3 (>= 2000 us behind the deadline): 1 with page faults, ..."``."""
        head = f"late wake-ups {self.late} (>= {self.threshold_us:.0f} us behind the deadline)"
        if not self.measured:
            return head + ": causes not measured"
        if not self.late:
            return head
        runq = (f"{self.runnable} waited runnable (the run queue)" if self.queue_measured
                else "run queue not measured")
        cpu = (f"{self.steal} with steal time (the hypervisor), {self.irq} with an interrupt "
               "storm" if self.cpu_measured else "steal and interrupts not measured")
        stop = (f"{self.stopped} lost while neither running, queued nor asleep (its CPU "
                f"stopped), {self.busy} ran long (CPU time above the run's median)"
                if self.lost_measured else "lost and CPU time not measured")
        return (f"{head}: {self.faults} with page faults, {self.preempted} preempted, "
                f"{self.gil} waited with another Python thread alive (the GIL), "
                f"{self.blocked} blocked otherwise, {runq}, {cpu}, {stop}, "
                f"{self.unexplained} none of these (the host)")

    def as_dict(self) -> dict[str, float | int | bool]:
        return dict(self.__dict__)


def late_cause_masks(records: np.ndarray, period_s: float) -> dict[str, np.ndarray]:
    """Per row of ``records`` (a loop of ``period_s``, s): ``"late"`` (woken at least
    :data:`LATE_FRACTION` of the period behind, or after skipped periods), each of
    :data:`CAUSES` and ``"unexplained"`` (late, none met); ``"steal_us"`` and ``"irqs"`` of
    a late row's reading and its follow-up's. The thread's counters are its row's and the
    previous row's (from the previous wake-up on)."""
    n = len(records)
    late = (records["late_us"] >= LATE_FRACTION * period_s * 1e6) | (records["missed"] > 0)

    def window(name: str) -> np.ndarray:
        v = np.maximum(records[name].astype(np.float64), 0)
        return v + np.concatenate(([0], v[:-1]))

    def above_median(v: np.ndarray) -> np.ndarray:
        return v - np.median(v)

    faults = (window("minflt") + window("majflt")) > 0
    preempted = window("preempts") > 0
    blocked = window("blocks") > 0
    threads = np.maximum(records["py_threads"], np.concatenate(([0], records["py_threads"][:-1])))
    behind = records["late_us"] + records["missed"] * period_s * 1e6
    steal, irqs, storm = _late_readings(records, late, period_s)
    m = {"late": late, "faults": faults, "preempted": preempted,
         "gil": blocked & (threads > 0), "blocked": blocked & (threads <= 0),
         "runnable": above_median(window("runq_us")) >= RUNQ_COVER * behind,
         "steal": steal > 0,
         "irq": storm, "stopped": (window("lost_us") >= RUNQ_COVER * behind) & ~blocked,
         "busy": above_median(window("cpu_us")) >= RUNQ_COVER * behind}
    met = np.zeros(n, dtype=bool)
    for k in CAUSES:
        m[k] = m[k] & late
        met |= m[k]
    m["unexplained"] = late & ~met
    m["steal_us"], m["irqs"] = steal, irqs
    return m


def _late_readings(records: np.ndarray, late: np.ndarray,
                   period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per late row: the steal (us) and device softirqs of its readings, and whether they
    make a storm (:data:`IRQ_STORM`); 0 and False on other rows."""
    n = len(records)
    steal, irqs, storm = np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool)
    read = np.flatnonzero((records["irqs"] >= 0) | (records["steal_us"] >= 0))
    if not len(read):
        return steal, irqs, storm
    t = records["t_s"][read].astype(np.float64)
    own = np.maximum.accumulate(np.where(late[read], read, -1))  # the late row read before
    s = np.maximum(records["steal_us"][read], 0)
    q = np.maximum(records["irqs"][read], 0).astype(np.float64)
    span = t[-1] + period_s
    rate = q.sum() / span if span > 0 else 0.0
    edges = np.concatenate(([-period_s], t))
    for j in np.unique(own[own >= 0]):
        sel = own == j
        steal[j], irqs[j] = s[sel].sum(), q[sel].sum()
        first = int(np.flatnonzero(sel)[0])
        dt = t[sel][-1] - edges[first]
        storm[j] = irqs[j] >= max(IRQ_MIN, IRQ_STORM * rate * dt)
    return steal, irqs, storm


def late_causes(records: np.ndarray, period_s: float) -> LateCauses:
    """The counts of :func:`late_cause_masks`' rows: what each late wake-up of ``records``
    (a loop of ``period_s``, s) met."""
    thr = LATE_FRACTION * period_s * 1e6
    if len(records) == 0:
        return LateCauses(0, thr)
    m = late_cause_masks(records, period_s)
    nl = int(np.count_nonzero(m["late"]))
    if np.all(records["minflt"] < 0):
        return LateCauses(nl, thr, measured=False)
    f, p, g, b, r, s, q, o, c, u = (int(np.count_nonzero(m[k]))
                                    for k in (*CAUSES, "unexplained"))
    read = (records["irqs"] >= 0) | (records["steal_us"] >= 0)
    return LateCauses(nl, thr, f, p, g, b, r, s, q, o, c, u,
                      queue_measured=bool(np.any(records["runq_us"] >= 0)),
                      cpu_measured=bool(np.any(read)) or not nl,
                      lost_measured=bool(np.any(records["lost_us"] >= 0)))
