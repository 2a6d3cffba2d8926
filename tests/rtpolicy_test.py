"""Real-time policies, applied for real: SCHED_FIFO, SCHED_DEADLINE (sched_setattr),
nice, mlockall, and the ``auto`` fallback chain with the privilege actually removed.

Policies that change the whole process (DEADLINE, mlockall, dropped capabilities) run in
a child interpreter so the test process keeps its normal scheduling. Tests that need
root or CAP_SYS_NICE skip without it.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import struct
import subprocess
import sys

import pytest

from aero_rt.runtime.rtpolicy import (
    SCHED_DEADLINE,
    RtPolicyError,
    SchedAttr,
    apply_policy,
    current_policy,
    restore,
    sched_setattr_syscall_number,
    set_deadline,
)

ROOT = os.geteuid() == 0
needs_root = pytest.mark.skipif(not ROOT, reason="needs root (CAP_SYS_NICE)")


def child(code: str, *, prefix: tuple[str, ...] = ()) -> dict[str, object]:
    """Run ``code`` in a fresh interpreter; it prints one JSON object on its last line."""
    out = subprocess.run(
        [*prefix, sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sched_attr_is_the_56_byte_kernel_struct() -> None:
    assert ctypes.sizeof(SchedAttr) == 56
    # field offsets of include/uapi/linux/sched/types.h
    assert SchedAttr.sched_runtime.offset == 24
    assert SchedAttr.sched_period.offset == 40
    assert SchedAttr.sched_util_max.offset == 52


def test_syscall_numbers_per_architecture() -> None:
    assert sched_setattr_syscall_number("x86_64") == 314
    assert sched_setattr_syscall_number("aarch64") == 274
    with pytest.raises(RtPolicyError, match="unknown for 'riscv64'"):
        sched_setattr_syscall_number("riscv64")


def test_unknown_policy_is_refused() -> None:
    with pytest.raises(RtPolicyError, match="expected one of auto, fifo, deadline, none"):
        apply_policy("rr")


def test_none_leaves_scheduling_alone() -> None:
    before = current_policy()
    try:
        res = apply_policy("none", memory_lock=False)
        assert res.policy == "normal" and not res.realtime
        assert current_policy() == before
    finally:
        restore()


def test_every_policy_runs_blas_on_its_calling_thread_until_restored() -> None:
    """Both BLAS pools (numpy's and scipy's OpenBLAS) at 2 threads in a fresh interpreter:
    one thread each under the policy, the result and its line say of how many, and
    :func:`restore` gives the pools their threads back."""
    code = """
import json, os
os.environ["OPENBLAS_NUM_THREADS"] = "2"
import numpy, scipy.linalg
from threadpoolctl import threadpool_info
from aero_rt.runtime.rtpolicy import apply_policy, restore
sizes = lambda: sorted(p["num_threads"] for p in threadpool_info())
before = sizes()
res = apply_policy("none", memory_lock=False, cpu_latency=False)
during = sizes()
restore()
print(json.dumps({"before": before, "during": during, "after": sizes(),
                  "reported": res.blas_threads, "text": res.describe()}))
"""
    out = child(code)
    assert out["before"] == [2, 2] and out["after"] == [2, 2], out
    assert out["during"] == [1, 1] and out["reported"] == 2, out
    assert "BLAS 1 thread (of 2)" in str(out["text"])


@needs_root
def test_fifo_is_applied_and_restored() -> None:
    try:
        res = apply_policy("fifo", priority=42, memory_lock=False)
        assert res.policy == "fifo" and res.realtime
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 42
    finally:
        restore()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_restore_gives_back_the_nice_value_and_policy_it_found() -> None:
    """A process started at nice 7 (a lab's batch slot, or a test suite run at low priority)
    is back at nice 7 and SCHED_OTHER after every policy and :func:`restore`, not raised to
    nice 0; a second policy applied on top does not replace what the first found."""
    code = """
import json, os
from aero_rt.runtime.rtpolicy import apply_policy, restore
os.setpriority(os.PRIO_PROCESS, 0, 7)
state = lambda: [os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)]
out = {}
for requested in ("none", "auto"):
    apply_policy(requested, memory_lock=False, cpu_latency=False)
    out[requested] = state()
    restore()
    out[requested + " restored"] = state()
apply_policy("auto", memory_lock=False, cpu_latency=False)
apply_policy("none", memory_lock=False, cpu_latency=False)
restore()
out["twice restored"] = state()
print(json.dumps(out))
"""
    out = child(code)
    assert out["none"] == [os.SCHED_OTHER, 7], out
    for key in ("none restored", "auto restored", "twice restored"):
        assert out[key] == [os.SCHED_OTHER, 7], (key, out)
    if os.geteuid() == 0:  # auto got SCHED_FIFO: it was taken back
        assert out["auto"][0] == os.SCHED_FIFO, out


@needs_root
def test_auto_prefers_fifo() -> None:
    try:
        res = apply_policy("auto", priority=10, memory_lock=False)
        assert res.policy == "fifo" and res.failures == []
    finally:
        restore()


@needs_root
def test_deadline_applies_with_reset_on_fork_and_threads_still_start() -> None:
    code = """
import json, os, threading
from aero_rt.runtime.rtpolicy import apply_policy, current_policy
res = apply_policy("deadline", period_ns=20_000_000, runtime_ns=8_000_000, memory_lock=False)
out = {"policy": res.policy, "now": current_policy(), "detail": res.detail}
pid = os.fork()
if pid == 0:
    os._exit(0 if os.sched_getscheduler(0) == os.SCHED_OTHER else 3)
out["child_exit"] = os.waitpid(pid, 0)[1] >> 8
t = threading.Thread(target=lambda: None); t.start(); t.join()
out["thread_ok"] = True
print(json.dumps(out))
"""
    out = child(code)
    assert out["policy"] == "deadline" and out["now"] == "SCHED_DEADLINE"
    assert out["child_exit"] == 0  # fork worked (no EAGAIN) and the child is SCHED_OTHER
    assert out["thread_ok"] is True
    assert "runtime 8 ms / period 20 ms" in str(out["detail"])


def test_deadline_runtime_below_one_ticks_work_is_refused() -> None:
    with pytest.raises(RtPolicyError, match=r"runtime 100 us: expected >= 200 us"):
        set_deadline(100_000, 2_000_000)
    with pytest.raises(RtPolicyError, match="runtime <= deadline <= period"):
        set_deadline(30_000_000, 20_000_000)


@needs_root
def test_deadline_on_a_pinned_task_says_so() -> None:
    code = """
import json, os
from aero_rt.runtime.rtpolicy import RtPolicyError, set_deadline
os.sched_setaffinity(0, {0})
try:
    set_deadline(8_000_000, 20_000_000); print(json.dumps({"err": ""}))
except RtPolicyError as e:
    print(json.dumps({"err": str(e)}))
"""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one CPU: pinning is not a subset")
    out = child(code)
    assert "pinned to a subset of CPUs" in str(out["err"])


@needs_root
def test_memory_lock_as_root() -> None:
    code = """
import json
from aero_rt.runtime.rtpolicy import apply_policy
res = apply_policy("none", memory_lock=True)
vm = [l for l in open("/proc/self/status") if l.startswith("VmLck")][0].split()[1]
print(json.dumps({"locked": res.memory_locked, "vmlck_kb": int(vm)}))
"""
    out = child(code)
    assert out["locked"] is True and int(str(out["vmlck_kb"])) > 0


@needs_root
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs setpriv (util-linux)")
def test_auto_falls_back_and_says_why_without_the_privilege() -> None:
    # CAP_SYS_NICE removed for real: FIFO and nice -20 are refused by the kernel
    code = """
import json
from aero_rt.runtime.rtpolicy import RtPolicyError, apply_policy
res = apply_policy("auto", priority=80, memory_lock=False)
try:
    apply_policy("fifo", memory_lock=False); fifo_err = ""
except RtPolicyError as e:
    fifo_err = str(e)
print(json.dumps({"policy": res.policy, "failures": res.failures, "fifo_err": fifo_err,
                  "text": res.describe()}))
"""
    out = child(code, prefix=("setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"))
    assert out["policy"] == "normal"
    failures = out["failures"]
    assert isinstance(failures, list) and len(failures) == 2
    assert failures[0].startswith("SCHED_FIFO 80: Operation not permitted")
    assert failures[1].startswith("nice -20:")
    assert "needs root or LimitRTPRIO" in str(out["fifo_err"])


def test_deadline_constant_is_the_kernel_value() -> None:
    assert SCHED_DEADLINE == 6


@needs_root
@pytest.mark.skipif(not os.path.exists("/dev/cpu_dma_latency"), reason="no PM QoS device")
def test_cpu_latency_request_is_held_and_withdrawn() -> None:
    def current() -> int:
        with open("/dev/cpu_dma_latency", "rb") as f:
            return int(struct.unpack("i", f.read(4))[0])

    before = current()
    try:
        res = apply_policy("fifo", priority=10, memory_lock=False)
        assert res.cpu_latency_held and "cpu_dma_latency 0" in res.describe()
        assert current() == 0
    finally:
        restore()
    assert current() == before
    try:
        res = apply_policy("none", memory_lock=False)  # --rt none leaves the machine alone
        assert not res.cpu_latency_held and current() == before
    finally:
        restore()


def test_deadline_runtime_follows_the_period() -> None:
    """The runtime budget is a fraction of the run's period, so 2 ms (500 Hz) is accepted:
    0.4 x 2 ms = 0.8 ms, where the former 5 ms floor refused it."""
    from aero_rt.model.config import parse_config

    cfg = parse_config("[loop]\nperiod_s = 0.002\n")
    assert cfg.period_s == 0.002  # the design follows the loop's one period
    assert round(cfg.loop.deadline_runtime_fraction * cfg.loop.period_s * 1e9) == 800_000
    with pytest.raises(RtPolicyError, match="expected the loop's period"):
        apply_policy("deadline", memory_lock=False)
