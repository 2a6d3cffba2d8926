"""Real-time scheduling policy for the loop process: ``--rt auto|fifo|deadline|none``.

``auto`` tries SCHED_FIFO at ``loop.rt_priority``, then ``nice -20``, then stays normal;
``fifo`` and ``deadline`` (SCHED_DEADLINE, a runtime of ``loop.deadline_runtime_fraction``
of the period) are that or an error saying why. Memory is locked first when
``loop.lock_memory`` allows, and unless ``none`` ``/dev/cpu_dma_latency`` is held at 0.
Under every policy BLAS, LAPACK and OpenMP run on their calling thread
(:func:`single_thread_blas`). :func:`restore` undoes it all.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import platform
import struct
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from aero_rt.runtime.errors import AeroRtError

if TYPE_CHECKING:
    from aero_rt.model.config import Config

__all__ = [
    "POLICIES",
    "SCHED_DEADLINE",
    "SCHED_FLAG_RESET_ON_FORK",
    "RtPolicyError",
    "RtResult",
    "SchedAttr",
    "apply_loop_policy",
    "apply_policy",
    "current_policy",
    "hold_cpu_latency",
    "lock_memory",
    "restore",
    "sched_setattr_syscall_number",
    "set_deadline",
    "single_thread_blas",
]

POLICIES = ("auto", "fifo", "deadline", "none")
SCHED_DEADLINE = 6
SCHED_FLAG_RESET_ON_FORK = 0x01
_SYSCALLS = {"x86_64": (314, 315), "amd64": (314, 315), "aarch64": (274, 275), "arm64": (274, 275)}
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_SCHED_RESET_ON_FORK = 0x40000000  # or'ed into sched_getscheduler()'s result
_CPU_LATENCY_DEV = "/dev/cpu_dma_latency"
_latency_fd: int | None = None  # held open while the request is to stay in force
_blas_limits: Any = None  # threadpoolctl's limits while they are in force
_before: tuple[int, int, int] | None = None  # policy, priority and nice that apply_policy found


class RtPolicyError(AeroRtError):
    """An explicitly requested real-time policy could not be applied."""


class SchedAttr(ctypes.Structure):
    """``struct sched_attr`` of ``sched_setattr(2)`` (56 bytes, SCHED_ATTR_SIZE_VER1)."""

    _fields_ = [
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
        ("sched_util_min", ctypes.c_uint32),
        ("sched_util_max", ctypes.c_uint32),
    ]


@dataclass
class RtResult:
    """What the process got: ``policy`` (``fifo``, ``deadline``, ``nice``, ``normal``),
    a human ``detail``, why the better ones failed (``failures``), memory lock status."""

    requested: str
    policy: str
    detail: str
    failures: list[str] = field(default_factory=list)
    memory_locked: bool = False
    memory_note: str = ""
    threads: int = 1
    cpu_latency_held: bool = False
    cpu_latency_note: str = ""
    blas_threads: int = 1  # the largest BLAS/OpenMP pool before it was limited to one

    @property
    def realtime(self) -> bool:
        """True under SCHED_FIFO or SCHED_DEADLINE (spinning before a deadline pays off)."""
        return self.policy in ("fifo", "deadline")

    def describe(self) -> str:
        text = self.detail
        if self.failures:
            text += " (" + "; ".join(self.failures) + ")"
        mem = "locked" if self.memory_locked else f"not locked: {self.memory_note}"
        text += ", memory " + mem
        if self.cpu_latency_held:
            text += ", cpu_dma_latency 0"
        elif self.cpu_latency_note:
            text += f", cpu_dma_latency not held: {self.cpu_latency_note}"
        if self.blas_threads > 1:
            text += f", BLAS 1 thread (of {self.blas_threads})"
        return text


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def sched_setattr_syscall_number(machine: str | None = None) -> int:
    """The ``sched_setattr`` system call number for this architecture."""
    m = (machine or platform.machine()).lower()
    if m not in _SYSCALLS:
        raise RtPolicyError(
            f"--rt deadline: sched_setattr syscall number unknown for {m!r}; "
            "expected x86_64 or arm64"
        )
    return _SYSCALLS[m][0]


def _native_threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


#: Shortest SCHED_DEADLINE runtime, ns: one tick's work on these machines (the lockstep
#: tick takes about 25 us; 200 us leaves room for a slow wake-up's first computation)
MIN_RUNTIME_NS = 200_000


def set_deadline(runtime_ns: int, period_ns: int, deadline_ns: int | None = None) -> None:
    """Put the calling thread under SCHED_DEADLINE (``SCHED_FLAG_RESET_ON_FORK`` set); raises
    :class:`RtPolicyError` with the errno's meaning for this policy."""
    deadline_ns = period_ns if deadline_ns is None else deadline_ns
    if runtime_ns < MIN_RUNTIME_NS:
        raise RtPolicyError(
            f"--rt deadline: runtime {runtime_ns / 1e3:g} us: expected >= "
            f"{MIN_RUNTIME_NS / 1e3:g} us (one tick's work: the loop's GC is frozen, a "
            "shorter budget is throttled by the tick itself)"
        )
    if not runtime_ns <= deadline_ns <= period_ns:
        raise RtPolicyError(
            f"--rt deadline: expected runtime <= deadline <= period, got {runtime_ns} ns, "
            f"{deadline_ns} ns, {period_ns} ns"
        )
    attr = SchedAttr(
        size=ctypes.sizeof(SchedAttr),
        sched_policy=SCHED_DEADLINE,
        sched_flags=SCHED_FLAG_RESET_ON_FORK,
        sched_runtime=runtime_ns,
        sched_deadline=deadline_ns,
        sched_period=period_ns,
    )
    libc = _libc()
    libc.syscall.restype = ctypes.c_long
    rc = libc.syscall(
        ctypes.c_long(sched_setattr_syscall_number()), 0, ctypes.byref(attr), ctypes.c_uint(0)
    )
    if rc != 0:
        err = ctypes.get_errno()
        why = os.strerror(err)
        if err == errno.EPERM:
            n_cpu = os.cpu_count() or 1
            pinned = len(os.sched_getaffinity(0)) < n_cpu
            why += (
                " (the task is pinned to a subset of CPUs: SCHED_DEADLINE needs the whole "
                "root domain)" if pinned else " (needs root or CAP_SYS_NICE)"
            )
        elif err == errno.EBUSY:
            why += " (admission control: not enough deadline bandwidth left)"
        raise RtPolicyError(f"--rt deadline: sched_setattr failed: {why}")


def lock_memory() -> tuple[bool, str]:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``; (locked, reason when not)."""
    libc = _libc()
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        return True, ""
    err = ctypes.get_errno()
    return False, f"mlockall: {os.strerror(err)} (raise LimitMEMLOCK or run as root)"


def hold_cpu_latency() -> tuple[bool, str]:
    """Request 0 us CPU wake-up latency (PM QoS) until :func:`restore`; (held, why not)."""
    global _latency_fd
    if _latency_fd is not None:
        return True, ""
    try:
        fd = os.open(_CPU_LATENCY_DEV, os.O_WRONLY)
    except OSError as exc:
        return False, f"{_CPU_LATENCY_DEV}: {exc.strerror}"
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError as exc:
        os.close(fd)
        return False, f"{_CPU_LATENCY_DEV}: {exc.strerror}"
    _latency_fd = fd
    return True, ""


def current_policy() -> str:
    """The calling process's scheduling policy name (``SCHED_OTHER``, ``SCHED_FIFO``...)."""
    names = {
        os.SCHED_OTHER: "SCHED_OTHER",
        os.SCHED_FIFO: "SCHED_FIFO",
        os.SCHED_RR: "SCHED_RR",
        getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH",
        getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE",
        SCHED_DEADLINE: "SCHED_DEADLINE",
    }
    p = os.sched_getscheduler(0) & ~_SCHED_RESET_ON_FORK
    return names.get(p, str(p))


def _try_fifo(priority: int) -> str | None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return None
    except OSError as exc:
        return f"SCHED_FIFO {priority}: {exc.strerror} (needs root or LimitRTPRIO >= {priority})"


def single_thread_blas() -> int:
    """Limit every BLAS, LAPACK and OpenMP pool of the process to its calling thread until
    :func:`restore`; returns the largest pool's threads before (1 when none was larger).

    Their worker threads were started at import under the normal scheduler. A thread
    under a real-time policy that calls a threaded LAPACK routine holding the GIL (scipy's
    ``expm``, a bank's preparation) busy-waits for those workers at its own priority, so
    CPU load can keep them off the CPUs for a long time, and the loop waits for the GIL
    that long."""
    global _blas_limits
    from threadpoolctl import threadpool_limits

    if _blas_limits is None:
        _blas_limits = threadpool_limits(limits=1)
    return max((n for n in _blas_limits.get_original_num_threads().values() if n), default=1)


def _try_nice() -> str | None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -20)
        return None
    except OSError as exc:
        return f"nice -20: {exc.strerror} (needs root or LimitNICE)"


def apply_policy(
    requested: str,
    *,
    priority: int = 80,
    period_ns: int | None = None,
    runtime_ns: int | None = None,
    memory_lock: bool = True,
    cpu_latency: bool = True,
) -> RtResult:
    """Apply ``requested`` (one of :data:`POLICIES`) to the calling process, last in
    start-up. ``fifo`` and ``deadline`` (which needs ``period_ns`` and ``runtime_ns``) raise
    :class:`RtPolicyError` when refused; ``auto`` falls back, the reasons in
    :attr:`RtResult.failures`."""
    if requested not in POLICIES:
        raise RtPolicyError(f"--rt {requested!r}: expected one of {', '.join(POLICIES)}")
    threads = _native_threads()
    _remember_scheduling()
    # Lock memory first, still under the normal scheduler: mlockall pages in the whole
    # process (about 260 MB, 86 ms of kernel work for `aero-rt run` here), and at a real-time
    # priority that would hold a CPU against everything else real-time on the machine (a
    # bridge's USB or pty hand-over, an emulator, another loop) for as long.
    if memory_lock:
        locked, note = lock_memory()
    else:
        locked, note = False, "loop.lock_memory = false"
    res: RtResult
    if requested == "none":
        res = RtResult(requested, "normal", "normal scheduling (--rt none)")
    elif requested == "fifo":
        err = _try_fifo(priority)
        if err:
            raise RtPolicyError(f"--rt fifo: {err}")
        res = RtResult(requested, "fifo", f"SCHED_FIFO priority {priority}")
    elif requested == "deadline":
        if period_ns is None or runtime_ns is None:
            raise RtPolicyError("--rt deadline: expected the loop's period and runtime budget "
                                "(a periodic task only)")
        set_deadline(runtime_ns, period_ns)
        res = RtResult(
            requested,
            "deadline",
            f"SCHED_DEADLINE runtime {runtime_ns / 1e6:g} ms / period {period_ns / 1e6:g} ms "
            f"(reset-on-fork; {threads} thread(s) at start)",
        )
    else:
        failures: list[str] = []
        err = _try_fifo(priority)
        if err is None:
            res = RtResult(requested, "fifo", f"SCHED_FIFO priority {priority}")
        else:
            failures.append(err)
            err = _try_nice()
            if err is None:
                res = RtResult(requested, "nice", "SCHED_OTHER nice -20", failures)
            else:
                failures.append(err)
                res = RtResult(requested, "normal", "normal scheduling", failures)
    res.threads, res.blas_threads = threads, single_thread_blas()
    res.memory_locked, res.memory_note = locked, note
    if cpu_latency and requested != "none":
        res.cpu_latency_held, res.cpu_latency_note = hold_cpu_latency()
    return res


def _remember_scheduling() -> None:
    """Keep the calling thread's policy, priority and nice value for :func:`restore` (the
    first call after a restore only: a second policy applied on top keeps the first's)."""
    global _before
    if _before is None:
        with contextlib.suppress(OSError):
            _before = (os.sched_getscheduler(0) & ~_SCHED_RESET_ON_FORK,
                       os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0))


def restore() -> None:
    """Back to the policy, priority and nice value :func:`apply_policy` found (SCHED_OTHER,
    nice 0 when it found none or a SCHED_DEADLINE), memory unlocked, the BLAS pools at their
    sizes (best effort, never raises)."""
    global _blas_limits, _latency_fd, _before
    policy, priority, nice = _before or (os.SCHED_OTHER, 0, 0)
    if policy == SCHED_DEADLINE:
        policy, priority, nice = os.SCHED_OTHER, 0, 0
    _before = None
    if _blas_limits is not None:
        with contextlib.suppress(Exception):  # threadpoolctl's own errors: best effort
            _blas_limits.restore_original_limits()
        _blas_limits = None
    try:
        attr = SchedAttr(size=ctypes.sizeof(SchedAttr), sched_policy=os.SCHED_OTHER)
        libc = _libc()
        libc.syscall.restype = ctypes.c_long
        if os.sched_getscheduler(0) & ~_SCHED_RESET_ON_FORK == SCHED_DEADLINE:
            libc.syscall(
                ctypes.c_long(sched_setattr_syscall_number()), 0, ctypes.byref(attr),
                ctypes.c_uint(0),
            )
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (OSError, RtPolicyError):
        pass
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    _libc().munlockall()
    if _latency_fd is not None:
        with contextlib.suppress(OSError):
            os.close(_latency_fd)  # closing the file withdraws the request
        _latency_fd = None


def apply_loop_policy(cfg: Config, requested: str | None = None) -> tuple[RtResult, int]:
    """Apply the policy of a config's ``[loop]`` (``requested`` overrides ``loop.rt``) at
    its period; returns it and the spin to use, us (``loop.spin_us`` under a real-time
    policy only)."""
    loop_cfg, period_s = cfg.loop, cfg.period_s
    res = apply_policy(
        requested or loop_cfg.rt,
        priority=loop_cfg.rt_priority,
        period_ns=round(period_s * 1e9),
        runtime_ns=round(loop_cfg.deadline_runtime_fraction * period_s * 1e9),
        memory_lock=loop_cfg.lock_memory,
        cpu_latency=loop_cfg.hold_cpu_latency,
    )
    return res, (loop_cfg.spin_us if res.realtime else 0)
