"""The bench harness of ``aero-rt bench``: the loop's timing under each available policy,
idle and loaded, beside ``cyclictest`` (Debian package rt-tests).

Each configuration runs in a child process (a real-time policy cannot be undone within
one): the real loop on the simulated AERO in real time, the sockets bound, under a load of
one busy process per CPU (``--hogs``, each ending 5 s after the configuration, killed by
PID when it ends). Misses are wake-ups at least one period late, for the loop and
cyclictest alike (:mod:`aero_rt.analysis.bench_report`).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from aero_rt.analysis.bench_report import (
    CAUSES,
    HIST_BINS,
    hist_percentile,
    late_histogram,
    merge_rows,
)
from aero_rt.runtime.errors import AeroRtError

if TYPE_CHECKING:
    from aero_rt.model.config import Config

__all__ = ["MAX_HOGS", "POLICIES", "VARIANTS", "Progress", "available_policies", "child_row",
           "cyclictest", "run_job", "start_hogs", "stop_hogs"]

POLICIES = ("none", "nice", "fifo", "deadline")

#: Most busy processes of the 'hog' load, per CPU: one per CPU saturates them; more only
#: forks.
HOGS_PER_CPU = 4
MAX_HOGS = HOGS_PER_CPU * (os.cpu_count() or 1)


# --------------------------------------------------------------------------- policies


def available_policies() -> tuple[list[str], dict[str, str]]:
    """Policies this process may use, and why the others are not available."""
    why: dict[str, str] = {}
    ok = ["none"]
    probe = (
        "import os,sys\n"
        "from aero_rt.runtime.rtpolicy import set_deadline\n"
        "p=sys.argv[1]\n"
        "if p=='nice': os.setpriority(os.PRIO_PROCESS,0,-20)\n"
        "elif p=='fifo': os.sched_setscheduler(0,os.SCHED_FIFO,os.sched_param(1))\n"
        "else: set_deadline(8_000_000,20_000_000)\n"
    )
    for pol in ("nice", "fifo", "deadline"):
        out = subprocess.run([sys.executable, "-c", probe, pol], capture_output=True, text=True,
                             timeout=30)
        if out.returncode == 0:
            ok.append(pol)
        else:
            lines = out.stderr.strip().splitlines()
            why[pol] = lines[-1] if lines else f"exit {out.returncode}"
    return ok, why


def _policy_request(policy: str) -> str:
    return {"none": "none", "fifo": "fifo", "deadline": "deadline", "nice": "auto"}[policy]


# --------------------------------------------------------------------------- load


def start_hogs(n: int, seconds: float) -> list[subprocess.Popen[bytes]]:
    end = seconds + 5.0
    code = f"import time\nend=time.monotonic()+{end!r}\nwhile time.monotonic()<end: pass\n"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def stop_hogs(hogs: list[subprocess.Popen[bytes]]) -> None:
    for h in hogs:
        if h.poll() is None:
            h.send_signal(signal.SIGKILL)
    for h in hogs:
        h.wait()


# --------------------------------------------------------------------------- one loop run


def child_row(policy: str, duration_s: float, args: argparse.Namespace,
           spin_us: int) -> dict[str, Any]:
    """One configuration, in this (child) process; returns the row. ``args.child_variant``
    (:data:`VARIANTS`) says which loop flies."""
    if args.child_cpu >= 0:  # --together: the loop on one CPU, cyclictest on another
        os.sched_setaffinity(0, {args.child_cpu})
    if args.child_variant == "bare":
        return _bare_child(policy, duration_s, args, spin_us)
    sockets = args.child_variant in ("loop", "record")
    from aero_rt.analysis.selection import select_bank
    from aero_rt.model.rig import Rig
    from aero_rt.runtime.safety import Supervisor
    from aero_rt.runtime.session import load_run_config, open_bank, open_device
    from aero_rt.streams.publisher import Publisher

    cfg = load_run_config(args)
    driver = open_device("sim://?realtime=1", cfg)
    rig = Rig.from_config(cfg).with_driver(driver)
    bank, _ = open_bank(cfg, None, rig, select=select_bank)
    sup = Supervisor(
        dataclasses.replace(cfg.safety, rampdown_s=0.0),
        max_miss_s=1e9,  # measure, never trip, under load
        rig=rig,
    )
    publisher = Publisher("tcp://127.0.0.1:*") if sockets else contextlib.nullcontext()
    with contextlib.ExitStack() as stack:
        recorder = None
        if args.child_variant == "record":
            import tempfile

            from aero_rt.runtime.recorder import CsvRecorder

            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="aero-rt-bench-"))
            recorder = stack.enter_context(CsvRecorder(os.path.join(tmp, "record.csv")))
        if getattr(args, "beside_thread", False):
            stack.enter_context(_beside_thread())
        steal0 = cpu_steal_us(args.child_cpu)
        res, rt, spin = _fly_child(policy, duration_s, spin_us, cfg, bank, driver, sup,
                                   publisher, recorder, sockets)
        steal = cpu_steal_us(args.child_cpu) - steal0
    return {**_child_row(policy, res, rt, spin), "steal_run_ms": steal * 1e-3}


def cpu_steal_us(cpu: int) -> float:
    """CPU ``cpu``'s steal time so far (all CPUs' when < 0), us; 0 where ``/proc/stat``
    cannot be read."""
    from aero_rt.runtime.timing import parse_steal

    try:
        with open("/proc/stat", encoding="ascii") as f:
            steal = parse_steal(f.read())
    except OSError:
        return 0.0
    ticks = sum(steal.values()) if cpu < 0 else steal.get(cpu, 0)
    return ticks * 1e6 / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def _beside_thread() -> Any:
    """``--beside-thread``: a Python thread waking every 5 ms for 100 us of Python work,
    started before the loop (and its policy), stopped after it."""
    import threading

    stop = threading.Event()

    def chore() -> None:
        while not stop.wait(0.005):
            end = time.perf_counter_ns() + 100_000
            while time.perf_counter_ns() < end:
                pass

    th = threading.Thread(target=chore, name="bench-beside", daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()


def _fly_child(policy: str, duration_s: float, spin_us: int, cfg: Config, bank: Any, driver: Any,
               sup: Any, publisher: Any, recorder: Any, sockets: bool) -> tuple[Any, Any, int]:
    """The child's loop, flown under ``policy``: ``(result, RtResult, spin_us)``."""
    from aero_rt.model.config import CONTROL_BUDGET_FRACTION
    from aero_rt.runtime.loop import build_loop
    from aero_rt.runtime.profiles import paper_profile
    from aero_rt.runtime.rtpolicy import apply_loop_policy, apply_policy, hold_cpu_latency
    from aero_rt.runtime.timing import MonotonicClock
    from aero_rt.streams.control import ControlServer

    T = cfg.period_s
    with driver, publisher as pub:
        budget = CONTROL_BUDGET_FRACTION * T
        control = ((lambda handler: ControlServer("tcp://127.0.0.1:*", handler, budget_s=budget))
                   if sockets else None)
        loop = build_loop(cfg, driver, bank, paper_profile(), duration_s=duration_s,
                          supervisor=sup, publisher=pub, control=control, recorder=recorder)
        if recorder is not None:
            recorder.open()  # as `aero-rt run` does: before the policy
        with loop.control or contextlib.nullcontext():
            if policy == "nice":
                rt = apply_policy("none", memory_lock=cfg.loop.lock_memory)
                os.setpriority(os.PRIO_PROCESS, 0, -20)
                rt.policy, rt.detail, spin = "nice", "SCHED_OTHER nice -20", 0
                if cfg.loop.hold_cpu_latency:  # as --rt auto does when it gets nice
                    rt.cpu_latency_held, rt.cpu_latency_note = hold_cpu_latency()
            else:
                rt, spin = apply_loop_policy(cfg, _policy_request(policy))
                if spin_us >= 0 and rt.realtime:
                    spin = spin_us
            print(_STARTING, file=sys.stderr, flush=True)  # for --together's cyclictest
            res = loop.run(clock=MonotonicClock(spin), rt_policy=rt.policy)
    return res, rt, spin


def _child_row(policy: str, res: Any, rt: Any, spin: int) -> dict[str, Any]:
    """A loop child's row of the table."""
    st = res.timing()
    hist, overflows = late_histogram(res.records["late_us"])
    causes = res.late_causes()
    return {
        **_cause_columns(causes.as_dict()),
        "late_rows": late_rows(res.records, res.period_s),
        "faults_total": int(np.maximum(res.records["minflt"], 0).sum()
                            + np.maximum(res.records["majflt"], 0).sum()),
        "hist": hist,
        "overflows": overflows,
        "source": "aero-rt loop",
        "policy": policy,
        "spin_us": spin,
        "detail": rt.describe() + (f", spin {spin} us" if spin else ""),
        "samples": st.ticks,
        "late_median_us": st.late_median_us,
        "late_p99_us": st.late_p99_us,
        "late_p999_us": st.late_p999_us,
        "late_max_us": st.late_max_us,
        "compute_median_us": st.compute_median_us,
        "compute_p99_us": st.compute_p99_us,
        # cyclictest's rule: a wake-up at least one period behind its deadline
        "misses": int(np.count_nonzero(res.records["missed"] > 0)),
        "late_ticks": st.late_ticks,
        "skipped": st.missed,
        "clean": res.clean,
        "reason": res.reason,
        "t0_ns": res.t0_ns,
    }


def _cause_columns(causes: dict[str, Any]) -> dict[str, Any]:
    return {f"slow_{k}": causes[k] for k in CAUSES}


#: Most late wake-ups a loop row lists (``late_rows``).
LATE_ROWS_MAX = 500


def late_rows(records: np.ndarray, period_s: float) -> list[dict[str, Any]]:
    """The late wake-ups of ``records`` (:func:`aero_rt.runtime.timing.late_cause_masks`,
    the first :data:`LATE_ROWS_MAX`), each with its time (s), how far behind its deadline it
    woke (us), its counters and the causes it met (``["host"]`` for none)."""
    from aero_rt.runtime.timing import CAUSES as MET
    from aero_rt.runtime.timing import late_cause_masks

    m = late_cause_masks(records, period_s)
    out = []
    for j in np.flatnonzero(m["late"])[:LATE_ROWS_MAX]:
        r, p = records[j], records[max(j - 1, 0)]
        out.append({
            "t_s": round(float(r["t_s"]), 6),
            "behind_us": round(float(r["late_us"] + r["missed"] * period_s * 1e6), 1),
            "runq_us": round(float(max(r["runq_us"], 0) + (max(p["runq_us"], 0) if j else 0)), 1),
            "lost_us": round(float(max(r["lost_us"], 0) + (max(p["lost_us"], 0) if j else 0)), 1),
            "cpu_us": round(float(max(r["cpu_us"], 0) + (max(p["cpu_us"], 0) if j else 0)), 1),
            "steal_us": float(m["steal_us"][j]), "irqs": int(m["irqs"][j]),
            "preempts": int(r["preempts"]), "minflt": int(r["minflt"]),
            "causes": [k for k in MET if m[k][j]] or ["host"],
        })
    return out


#: What a loop child prints on stderr as its timed loop starts.
_STARTING = "bench: child: loop starting"

#: The loops a child can fly: ``loop``, the run's loop as ``aero-rt run`` flies it (both
#: sockets bound, nobody connected); ``nosockets``, the same without the telemetry
#: publisher and the control server; ``bare``, a Python loop that only waits for each
#: deadline on the loop's clock (sleep, then spin) and skips whole periods as the loop
#: does (``benchmarks/miss_sources.py`` runs them beside cyclictest); ``record``, the run's
#: loop with the CSV recorder writing to a temporary file (``TMPDIR``), as ``aero-rt run
#: --record`` flies it (``aero-rt bench --record``).
VARIANTS = ("loop", "nosockets", "bare", "record")


def _bare_child(policy: str, duration_s: float, args: argparse.Namespace,
                spin_us: int) -> dict[str, Any]:
    """The ``bare`` loop's row: the run's policy and clock, the loop's skipping rule, no
    work at all between the deadlines; a wake-up past the window's last deadline ends it,
    the deadlines it passed counted as skipped."""
    from aero_rt.runtime.rtpolicy import apply_loop_policy
    from aero_rt.runtime.session import load_run_config
    from aero_rt.runtime.timing import MonotonicClock

    cfg = load_run_config(args)
    T = round(cfg.period_s * 1e9)
    n = max(1, round(duration_s / cfg.period_s))
    late = np.zeros(n)
    skipped = np.zeros(n, dtype=np.int64)
    rt, spin = apply_loop_policy(cfg, _policy_request(policy))
    if spin_us >= 0 and rt.realtime:
        spin = spin_us
    clock = MonotonicClock(spin)
    gc.collect()
    gc.freeze()
    gc.disable()
    print(_STARTING, file=sys.stderr, flush=True)
    t0 = clock.now_ns() + T
    k = i = tail = 0
    while k < n:
        deadline = t0 + k * T
        if clock.now_ns() < deadline:
            clock.sleep_until_ns(deadline)
        behind = clock.now_ns() - deadline
        skip = behind // T
        if k + skip >= n:  # woke past the window's last deadline: the rest of it was skipped
            tail = n - k
            break
        late[i], skipped[i] = behind * 1e-3 - skip * T * 1e-3, skip
        i += 1
        k += skip + 1
    gc.enable()
    late, skipped = late[:i], np.append(skipped[:i], tail)
    hist, overflows = late_histogram(late)
    return {
        "hist": hist, "overflows": overflows, "source": "bare loop", "policy": policy,
        "spin_us": spin, "detail": rt.describe() + (f", spin {spin} us" if spin else ""),
        "samples": i, "late_median_us": float(np.median(late)),
        "late_p99_us": float(np.percentile(late, 99)),
        "late_p999_us": float(np.percentile(late, 99.9)), "late_max_us": float(late.max()),
        "compute_median_us": None, "compute_p99_us": None,
        "misses": int(np.count_nonzero(skipped > 0)),
        "late_ticks": int(np.count_nonzero(skipped > 0)), "skipped": int(skipped.sum()),
        "clean": True, "reason": f"completed {duration_s:g} s",
    }


def _loop_row(policy: str, duration_s: float, args: argparse.Namespace, spin_us: int,
              on_start: Callable[[], None] | None = None, cpu: int = -1) -> dict[str, Any]:
    """The loop's row, from a child process (on CPU ``cpu`` alone when >= 0); ``on_start``
    is called as its timed loop starts (after its imports, the bank and the policy)."""
    cmd = [sys.executable, "-m", "aero_rt", "bench", "--child", policy, "--duration",
           str(duration_s), "--child-spin", str(spin_us), "--child-cpu", str(cpu),
           "--child-variant", args.child_variant]
    if getattr(args, "beside_thread", False):
        cmd.append("--beside-thread")
    if args.config:
        cmd += ["--config", args.config]
    if args.rate_hz is not None:
        cmd += ["--rate-hz", repr(args.rate_hz)]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as child:
        assert child.stderr is not None and child.stdout is not None
        err = []
        for line in child.stderr:  # until the loop starts (or the child ends)
            if line.strip() == _STARTING:
                if on_start is not None:
                    on_start()
                break
            err.append(line)
        try:
            stdout, rest = child.communicate(timeout=duration_s + 120)
        except subprocess.TimeoutExpired:
            child.kill()
            raise AeroRtError(f"bench {policy}: child did not finish within "
                              f"{duration_s + 120:g} s") from None
        if child.returncode != 0:
            lines = ("".join(err) + rest or stdout).strip().splitlines()
            raise AeroRtError(f"bench {policy}: child failed: "
                              f"{lines[-1] if lines else child.returncode}")
    row: dict[str, Any] = json.loads(stdout.strip().splitlines()[-1])
    return row


def run_job(kind: str, policy: str, spin_us: int, args: argparse.Namespace, period_us: int,
             priority: int) -> list[dict[str, Any]]:
    """One configuration's rows: the loop, cyclictest, or (``loop+cyclictest``) both at
    once (:func:`side_by_side`)."""
    if kind == "loop":
        return [_loop_row(policy, args.duration, args, spin_us)]
    if kind == "cyclictest":
        return [cyclictest(policy, args.duration, period_us, priority)]
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:  # one CPU: side by side on it
        return side_by_side(policy, spin_us, args, period_us, priority, args.duration)
    # Two halves with the CPUs swapped: the CPUs of a VM are not alike (measured here:
    # whichever of the two ran on CPU 0 missed more, 53 against 43 and 76 against 46), so
    # each gets the same share of each
    a, b = cpus[0], cpus[1]
    half = args.duration / 2.0
    first = side_by_side(policy, spin_us, args, period_us, priority, half, a, b)
    second = side_by_side(policy, spin_us, args, period_us, priority, half, b, a)
    return [merge_rows([first[0], second[0]], period_us),
            merge_rows([first[1], second[1]], period_us)]


def side_by_side(policy: str, spin_us: int, args: argparse.Namespace, period_us: int,
                  priority: int, duration_s: float, loop_cpu: int = -1,
                  ct_cpu: int = -1) -> list[dict[str, Any]]:
    """The loop and cyclictest at the same time (cyclictest in a thread, started when the
    loop's child says its timed loop starts), each on its CPU when given: rows marked
    ``together`` with their ``cpu``."""
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        started: list[concurrent.futures.Future[dict[str, Any]]] = []

        def start() -> None:  # cyclictest over the loop's own timed window
            started.append(pool.submit(cyclictest, policy, duration_s, period_us, priority,
                                       ct_cpu))

        mine = _loop_row(policy, duration_s, args, spin_us, on_start=start, cpu=loop_cpu)
        if not started:
            raise AeroRtError(f"bench {policy}: the loop child never said it started")
        ref = started[0].result()
    mine["together"] = ref["together"] = True
    if loop_cpu >= 0:
        mine["cpu"], ref["cpu"] = loop_cpu, ct_cpu
    return [mine, ref]


# --------------------------------------------------------------------------- cyclictest


def cyclictest(policy: str, duration_s: float, period_us: int, priority: int,
               cpu: int = -1) -> dict[str, Any]:
    """Run ``cyclictest`` (one thread, mlockall, the loop's period; on CPU ``cpu`` when >= 0,
    ``/dev/cpu_dma_latency`` held except under ``none``) and summarise its 1 us histogram."""
    exe = shutil.which("cyclictest")
    if exe is None:
        raise AeroRtError("cyclictest: not installed (Debian package rt-tests)")
    loops = max(1, round(duration_s * 1e6 / period_us))
    cmd = [exe, "-m", "-q", "-t", "1", "-i", str(period_us), "-l", str(loops), "-h", "100000"]
    if cpu >= 0:
        cmd += ["-a", str(cpu)]
    if policy == "fifo":
        cmd += ["-p", str(priority)]
    elif policy == "nice":
        cmd = ["nice", "-n", "-20", *cmd]
    elif policy == "none":
        cmd += ["--laptop"]  # like the loop under --rt none: no cpu_dma_latency request
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60)
    if out.returncode != 0:
        raise AeroRtError(f"cyclictest: failed ({out.stderr.strip()[:200]})")
    counts = np.zeros(HIST_BINS, dtype=np.int64)
    overflows = 0
    max_us = 0.0
    for line in out.stdout.splitlines():
        if line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies"):
            max_us = float(line.split(":")[1].split()[0])
        elif line and line[0].isdigit():
            b, c = line.split()[:2]
            counts[int(b)] = int(c)
    samples = int(counts.sum()) + overflows

    def pct(q: float) -> float:
        return hist_percentile(counts, samples, q)

    return {
        "source": "cyclictest",
        "policy": policy,
        "spin_us": 0,
        "detail": " ".join(cmd[cmd.index(exe):]),
        "samples": samples,
        "late_median_us": pct(0.5),
        "late_p99_us": pct(0.99),
        "late_p999_us": pct(0.999),
        "late_max_us": max_us,
        "compute_median_us": None,
        "compute_p99_us": None,
        "misses": int(counts[period_us:].sum()) + overflows,
        "late_ticks": None,
        "skipped": None,
        "hist": {str(b): int(counts[b]) for b in np.flatnonzero(counts)},
        "overflows": overflows,
    }


class Progress:
    """One line on stderr per configuration: which, how many done, time elapsed of the
    estimated total (each configuration takes ``--duration`` plus its start-up)."""

    def __init__(self, total: int, duration_s: float) -> None:
        self.total = total
        self.duration_s = duration_s
        self.n = 0
        self.t0 = time.monotonic()

    def start(self, what: str) -> None:
        elapsed = time.monotonic() - self.t0
        # the estimate: the configurations done so far took what they took, the rest as long
        per = elapsed / self.n if self.n else self.duration_s + 2.0
        total = elapsed + per * (self.total - self.n)
        self.n += 1
        print(f"bench: [{self.n}/{self.total}] {what}: {_clock(elapsed)} elapsed of about "
              f"{_clock(total)}", file=sys.stderr, flush=True)

    def done(self) -> None:
        print(f"bench: {self.total} configurations in {_clock(time.monotonic() - self.t0)}",
              file=sys.stderr, flush=True)


def _clock(s: float) -> str:
    m, sec = divmod(round(s), 60)
    return f"{m}:{sec:02d}"
