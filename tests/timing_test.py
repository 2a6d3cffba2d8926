"""Wall-clock timing of the deadline loop: CI-safe on a shared, noisy machine.

What is asserted (see the loop docs, "Timing"): the bounds of ``timing_bounds`` (tick
count exact on the deadline grid, end drift < 2 periods, mean period within 0.1 %, median
lateness < 10 % of the period, fewer than 1 % of deadlines served more than half a period
late, a skipped deadline counting as late), overrun handling with an injected stall, and
the deadline loop's drift at least 10x smaller than a naive ``sleep(T)`` loop's, measured
side by side.
No bare microsecond figure is asserted, except in the opt-in test for a tuned target
(``AERO_RT_TUNED_P99_US``). The loop runs the real simulated device in real
time and the real switched bank, under the normal scheduler (no privilege needed).
Each test runs 1.5-10 s of wall time.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aero_rt.controllers.bank import SwitchedBank
from aero_rt.controllers.bankcache import ensure_bank
from aero_rt.drivers.registry import open_driver
from timing_bounds import assert_fair_timing, assert_grid_exact, late_deadlines

from aero_rt.model.config import Config, SafetyConfig, load_config
from aero_rt.model.rig import Rig
from aero_rt.runtime.loop import ControlLoop, driver_context
from aero_rt.runtime.profiles import paper_profile
from aero_rt.runtime.safety import Supervisor
from aero_rt.runtime.timing import MonotonicClock

pytestmark = pytest.mark.realtime

T_S = 0.02
T_NS = 20_000_000


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def bank_path(cfg: Config) -> Path:
    return ensure_bank(cfg)  # the paper's bank, designed once and cached


def real_loop(cfg: Config, bank_path: Path, duration_s: float, **kw: Any) -> ControlLoop:
    driver = open_driver("sim://?realtime=1", driver_context(cfg)).open()
    bank = SwitchedBank.from_file(bank_path, cfg.bank, T_S)
    sup = Supervisor(SafetyConfig(rampdown_s=0.0), max_miss_s=0.1)
    return ControlLoop(driver, bank, paper_profile(), sup, period_s=T_S, duration_s=duration_s,
                       clock=MonotonicClock(0), **kw)


RUN_S = 10.0  # 500 deadlines: the 1 % budget of late deadlines is 4


@pytest.fixture(scope="module")
def ten_second_run(cfg: Config, bank_path: Path) -> tuple[Any, int]:
    """One real-time run of RUN_S and its wall time, ns: the tests of the loop's timing
    share it."""
    loop = real_loop(cfg, bank_path, RUN_S)
    t_start = time.monotonic_ns()
    res = loop.run()
    wall_ns = time.monotonic_ns() - t_start
    loop.driver.close()
    return res, wall_ns


def test_tick_count_drift_period_and_lateness(ten_second_run: tuple[Any, int]) -> None:
    res, wall_ns = ten_second_run
    assert res.clean, res.reason
    assert_fair_timing(res.records, T_S, deadlines=round(RUN_S / T_S))
    assert res.missed == int(res.records["missed"].sum())  # the summary agrees with the rows
    assert wall_ns < (RUN_S + 2.0) * 1e9  # no hidden waits


def test_injected_stall_skips_periods_and_the_grid_resumes(cfg: Config, bank_path: Path) -> None:
    loop = real_loop(cfg, bank_path, 1.5)
    drv = loop.driver
    real_read = drv.read
    count = {"n": 0}

    def stalling_read() -> Any:
        count["n"] += 1
        if count["n"] == 22:  # read 1 is the start-up read: read 22 is row 20
            time.sleep(0.055)  # 2.75 periods
        return real_read()

    drv.read = stalling_read
    res = loop.run()
    drv.close()
    rec = res.records
    tick = rec["tick"]
    assert res.clean, res.reason  # 2 late/skipped deadlines < the limit of 5
    assert_grid_exact(rec, deadlines=75)  # the grid resumed: no burst, nothing lost
    j = 20  # the stalled row (tick 20 unless the machine skipped a deadline before it)
    assert tick[j + 1] == tick[j] + 2 and rec["missed"][j + 1] == 1  # one skipped, one late
    assert rec["late_us"][j + 1] * 1000.0 > 0.5 * T_NS  # 2.75 periods in: 0.75 late
    assert res.missed == int(rec["missed"].sum()) >= 1
    # after the late tick the wake-ups are back on the original grid's deadlines: lateness
    # is measured against t0 + k T, so a grid shifted to the late wake-up would show here
    late_after = rec["late_us"][j + 2 :] * 1000.0
    assert np.median(late_after) < 0.1 * T_NS


def _naive_loop(n: int, work: Any) -> np.ndarray:
    """The wrong way: sleep one period after each tick's work. Returns wake times, ns."""
    wakes = np.empty(n, dtype=np.int64)
    t = time.monotonic_ns()
    for j in range(n):
        time.sleep(T_S)
        wakes[j] = time.monotonic_ns()
        work()
    return wakes - t


def test_deadline_loop_drifts_at_least_10x_less_than_a_naive_sleep_loop(
    cfg: Config, bank_path: Path, ten_second_run: tuple[Any, int]
) -> None:
    n = 100
    # the same per-tick work for both: one real sim read and one real bank step
    drv = open_driver("sim://?realtime=1", driver_context(cfg)).open()
    bank = SwitchedBank.from_file(bank_path, cfg.bank, T_S)
    y = np.zeros(2)
    r = np.zeros(2)
    bank.reset(y, r)

    def work() -> None:
        m = drv.read()
        y[0], y[1] = m.theta, m.psi
        bank.step(0.0, y, r)

    naive = _naive_loop(n, work)
    drv.close()
    naive_late = naive - (np.arange(n) + 1) * T_NS  # behind the ideal grid t + (j+1) T
    naive_drift = float(np.median(naive_late[-10:]))

    res = ten_second_run[0]  # the deadline loop, its RUN_S run: no shorter than the naive n
    assert res.records["tick"][-1] == round(RUN_S / T_S) - 1  # ran to the end of its grid
    deadline_drift = float(np.median(res.records["late_us"][-10:] * 1000.0))
    assert naive_drift > 0.0
    assert deadline_drift * 10.0 <= naive_drift, (deadline_drift, naive_drift)


@pytest.mark.skipif(
    not os.environ.get("AERO_RT_TUNED_P99_US"),
    reason="absolute tail limit is opt-in: set AERO_RT_TUNED_P99_US on a tuned real-time target",
)
def test_tuned_target_tail_latency_opt_in(cfg: Config, bank_path: Path) -> None:
    """On a tuned lab PC (PREEMPT_RT, isolated CPU): 10 s under SCHED_FIFO with the spin,
    p99 lateness below ``AERO_RT_TUNED_P99_US`` and no late tick."""
    from aero_rt.runtime.rtpolicy import apply_loop_policy, restore

    limit_us = float(os.environ["AERO_RT_TUNED_P99_US"])
    loop = real_loop(cfg, bank_path, 10.0)
    try:
        _, spin = apply_loop_policy(cfg, "fifo")
        res = loop.run(clock=MonotonicClock(spin))
    finally:
        restore()
        loop.driver.close()
    st = res.timing()
    assert st.late_ticks == 0 and st.missed == 0
    assert st.late_p99_us < limit_us, st


# ---- the accounting of late wake-ups (aero_rt.runtime.timing.late_causes): causes, not timings


def _fake_loop(duration_s: float, on_read: Any = None, period_s: float = 0.01,
               **kw: Any) -> ControlLoop:
    """The loop on the real clock with a fake device and bank (the subject here is the
    accounting of the loop's own thread, not the device)."""
    from loop_fakes import ConstantProfile, FakeBank, FakeDriver

    drv = FakeDriver(on_read=on_read).open()
    sup = Supervisor(SafetyConfig(rampdown_s=0.0), max_miss_s=10.0, rig=Rig(period_s=period_s))
    return ControlLoop(drv, FakeBank(), ConstantProfile(), sup,  # type: ignore[arg-type]
                       period_s=period_s, duration_s=duration_s, clock=MonotonicClock(0), **kw)


def test_a_page_fault_storm_in_a_tick_is_counted_and_names_the_late_wake_up() -> None:
    """A test hook touches fresh pages of an anonymous mapping inside one tick's read until
    2.5 periods have passed: the tick's row counts those faults, the wake-up it made late is
    attributed to page faults."""
    import mmap

    period_ns = 10_000_000
    area = mmap.mmap(-1, 512 << 20)
    area.madvise(mmap.MADV_NOHUGEPAGE)  # one fault per 4 KiB page
    touched = {"pages": 0}

    def storm(n: int) -> None:
        if n != 21:  # read 0 is the start-up read: read 21 is row 20
            return
        end = time.monotonic_ns() + int(2.5 * period_ns)
        for j in range(0, len(area), 4096):
            area[j] = 1
            touched["pages"] += 1
            if time.monotonic_ns() >= end:
                break

    loop = _fake_loop(0.5, storm)
    res = loop.run()
    area.close()
    rec = res.records
    assert res.clean, res.reason
    row = 20
    assert rec["minflt"][row] >= touched["pages"] > 100, (rec["minflt"][row], touched)
    late = np.flatnonzero((rec["late_us"] >= 0.1 * period_ns / 1e3) | (rec["missed"] > 0))
    assert row + 1 in late  # the stall ran 2.5 periods into the next deadlines
    causes = res.late_causes()
    assert causes.measured and causes.late == len(late)
    assert causes.faults >= 1
    # a wake-up with no faults in its window is not blamed on them
    quiet = [j for j in late if rec["minflt"][j] + rec["minflt"][j - 1] == 0
             and rec["majflt"][j] + rec["majflt"][j - 1] == 0]
    assert causes.faults == len(late) - len(quiet)


def test_a_competing_python_thread_is_counted_as_the_gil() -> None:
    """A thread spinning pure Python beside the loop: the loop's thread blocks for the GIL
    after its sleeps, and its rows say so (blocks beyond the sleeps, another Python thread
    alive); a run without the thread has neither. The loop runs at CPython's default switch
    interval (5 ms) here, so that each of those waits is long enough to make the wake-up
    late."""
    import threading

    # threads that earlier tests of this process left behind (idle daemon threads) count
    # as other Python threads too
    others = threading.active_count() - 1
    alone = _fake_loop(0.5).run()
    assert alone.clean, alone.reason
    assert np.all(alone.records["py_threads"] <= others)
    assert alone.late_causes().gil == 0

    stop = threading.Event()
    spins = {"n": 0}

    def spinner() -> None:
        while not stop.is_set():
            spins["n"] += 1

    th = threading.Thread(target=spinner, daemon=True)
    th.start()
    try:
        res = _fake_loop(0.5, switch_interval_s=0.005).run()
    finally:
        stop.set()
        th.join()
    assert res.clean, res.reason
    rec = res.records
    assert spins["n"] > 0
    assert np.all(rec["py_threads"] >= 1)
    gil_rows = np.count_nonzero((rec["blocks"] > 0) & (rec["py_threads"] > 0))
    assert gil_rows > 0.5 * len(rec), (gil_rows, len(rec))
    causes = res.late_causes()
    assert causes.late >= 1 and causes.gil > 0.5 * causes.late, causes


def test_the_loop_shortens_the_switch_interval_and_so_the_wait_for_the_gil() -> None:
    """During a real-time loop the switch interval is SWITCH_INTERVAL_S (restored after);
    beside a thread spinning pure Python, the median wake-up is at least 2x closer to its
    deadline than at CPython's 5 ms, the two flown in turn beside the same thread."""
    import sys
    import threading

    from aero_rt.runtime.loop import SWITCH_INTERVAL_S

    seen: list[float] = []
    before = sys.getswitchinterval()
    _fake_loop(0.1, lambda n: seen.append(sys.getswitchinterval())).run()
    assert seen and all(v == pytest.approx(SWITCH_INTERVAL_S, rel=1e-3) for v in seen)
    assert sys.getswitchinterval() == pytest.approx(before, rel=1e-3)  # restored

    stop = threading.Event()

    def spinner() -> None:
        while not stop.is_set():
            pass

    th = threading.Thread(target=spinner, daemon=True)
    th.start()
    medians: dict[float, list[float]] = {0.005: [], SWITCH_INTERVAL_S: []}
    try:
        for _ in range(2):  # in turn, so that a change of the machine hits both
            for si, out in medians.items():
                res = _fake_loop(0.3, switch_interval_s=si).run()
                out.append(float(np.median(res.records["late_us"])))
    finally:
        stop.set()
        th.join()
    short, default = min(medians[SWITCH_INTERVAL_S]), min(medians[0.005])
    assert 2.0 * short < default, medians


# ---- the kernel's view of a late wake-up: the run queue, steal, interrupts


def _fifo_refused() -> str:
    """Why a thread of this process may not take SCHED_FIFO ('' when it may)."""
    import threading

    why: list[str] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError) as exc:
            why.append(f"SCHED_FIFO is not allowed here ({exc})")

    th = threading.Thread(target=probe)
    th.start()
    th.join()
    return why[0] if why else ""


@contextlib.contextmanager
def _above_the_machines_load() -> Iterator[None]:
    """This thread at SCHED_FIFO 10 where allowed (else as it is): the CPU hogs and the rest
    of the suite beside it wait, so a late wake-up's only cause is the one a test injects."""
    if _fifo_refused():
        yield
        return
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def test_a_higher_priority_thread_holding_the_cpu_is_counted_as_the_run_queue() -> None:
    """A SCHED_FIFO thread on the loop's CPU spins from 1 ms before three deadlines to 2 ms
    after them: the loop's thread, woken at each, waits about 2 ms behind it on the run
    queue. Those rows' run-queue waits cover their lateness and each of those late
    wake-ups counts as "runnable"; the CPU's steal and softirqs are read on every late row
    and on the row FOLLOW_S after it, on no other."""
    import threading

    from aero_rt.runtime.timing import late_cause_masks

    why = _fifo_refused()
    if why:
        pytest.skip(why)
    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("no /proc/thread-self/schedstat (a kernel without CONFIG_SCHED_INFO)")
    saved = os.sched_getaffinity(0)
    cpu = min(saved)
    ks, period_ns = (20, 30, 40), 10_000_000
    go = threading.Event()
    errors: list[BaseException] = []
    loop = _fake_loop(0.6, lambda n: go.set() if n == 1 else None)

    def hog() -> None:
        try:
            os.sched_setaffinity(0, {cpu})
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            if not go.wait(10.0):
                return
            for k in ks:
                deadline = loop._t0 + k * period_ns
                time.sleep(max(0.0, (deadline - 1_000_000 - time.monotonic_ns()) * 1e-9))
                while time.monotonic_ns() < deadline + 2_000_000:
                    pass
        except BaseException as exc:  # reported by the test's thread
            errors.append(exc)

    th = threading.Thread(target=hog, daemon=True)
    os.sched_setaffinity(0, {cpu})  # the loop's thread (this one) on the hog's CPU
    try:
        th.start()
        with _above_the_machines_load():  # below the hog thread's 50
            res = loop.run()
    finally:
        os.sched_setaffinity(0, saved)
        th.join(10.0)
    assert not errors, errors
    assert res.clean, res.reason
    rec = res.records
    m = late_cause_masks(rec, 0.01)
    for k in ks:
        j = int(np.flatnonzero(rec["tick"] == k)[0])
        waited = rec["runq_us"][j] + rec["runq_us"][j - 1]
        assert rec["late_us"][j] >= 1000.0, (k, rec["late_us"][j])  # behind the hog
        assert waited >= 0.5 * rec["late_us"][j], (k, waited, rec["late_us"][j])
        assert m["runnable"][j] and not (m["unexplained"][j] or m["stopped"][j]), k
    assert res.late_causes().runnable >= len(ks)
    assert np.all(rec["runq_us"] >= 0.0)
    if os.path.exists("/proc/stat") and os.path.exists("/proc/softirqs"):
        late = np.flatnonzero(m["late"])
        read = np.flatnonzero(rec["irqs"] >= 0)
        assert set(late) <= set(read)
        follow = loop._acct.follow_rows
        for j in set(read) - set(late):  # a follow-up reading: a late row before it
            assert m["late"][max(0, j - follow):j].any(), j
        assert np.all(rec["steal_us"][read] >= 0.0)


def test_the_late_deadline_budget_leaves_out_the_hosts_rows_and_only_them() -> None:
    """The fair-timing budget counts late ticks (> T/2) and skipped deadlines; without the
    host's it leaves out a row with steal time and a row whose CPU stopped, and keeps a row
    that waited on the run queue (a constructed 50 Hz record)."""
    from aero_rt.runtime.record import RECORD_DTYPE

    rec = np.zeros(500, dtype=RECORD_DTYPE)
    rec["t_s"] = np.arange(500) * 0.02
    rec["steal_us"], rec["irqs"] = -1.0, -1
    rec["late_us"][[100, 200, 300]] = 15000.0
    rec["missed"][[200, 300]] = 4  # 95 ms behind their deadlines
    rec["lost_us"][100] = 12000.0  # >= half of 15 ms: its CPU stopped
    rec["steal_us"][[200, 201]], rec["irqs"][[200, 201]] = (0.0, 90000.0), (30, 0)  # steal
    rec["runq_us"][300] = 60000.0  # >= half of 95 ms: it waited runnable
    assert late_deadlines(rec, T_S) == 3 + 4 + 4
    assert late_deadlines(rec, T_S, host=False) == 1 + 4  # row 300's, the run queue's


def test_late_causes_name_the_run_queue_steal_an_interrupt_storm_and_a_stopped_cpu() -> None:
    """A constructed 50 Hz record (late from 2000 us): a late wake-up whose run-queue wait
    (its row and the one before) is half its lateness or more waited runnable; one whose
    follow-up reading found steal met steal; one whose device softirqs came far faster than
    over the run met an interrupt storm; one whose lost time is half its lateness met a
    stopped CPU unless it blocked; one whose CPU time is that much above the run's median
    ran long; the others are the host's."""
    from aero_rt.runtime.record import RECORD_DTYPE
    from aero_rt.runtime.timing import late_cause_masks, late_causes

    rec = np.zeros(500, dtype=RECORD_DTYPE)
    rec["t_s"] = np.arange(500) * 0.02
    rec["steal_us"], rec["irqs"] = -1.0, -1
    rec["late_us"][[100, 200, 300, 301, 400]] = 3000.0
    rec["runq_us"][99], rec["runq_us"][100] = 1000.0, 600.0  # 1600 >= 1500: runnable
    rec["runq_us"][400] = 1400.0  # < 1500: not covered
    readings = {100: (0, 30), 101: (0, 0), 200: (0, 30), 201: (10000, 0), 300: (0, 30),
                301: (0, 200), 302: (0, 0), 400: (0, 30), 401: (0, 0)}
    rec["late_us"][[450, 460]] = 3000.0
    rec["lost_us"][[450, 460]] = 2000.0  # >= 1500: its CPU stopped, unless it blocked
    rec["blocks"][460] = 1
    rec["cpu_us"], rec["late_us"][470] = 40.0, 3000.0
    rec["cpu_us"][470] += 1600.0  # 1600 above the run's median window (80): it ran long
    for j, (steal, irqs) in readings.items():
        rec["steal_us"][j], rec["irqs"][j] = steal, irqs
    m = late_cause_masks(rec, 0.02)
    assert list(np.flatnonzero(m["late"])) == [100, 200, 300, 301, 400, 450, 460, 470]
    assert list(np.flatnonzero(m["runnable"])) == [100]
    assert list(np.flatnonzero(m["steal"])) == [200] and m["steal_us"][200] == 10000.0
    assert list(np.flatnonzero(m["irq"])) == [301]  # 200 in 40 ms; row 300's 30 in 2 s not
    assert list(np.flatnonzero(m["stopped"])) == [450]
    assert list(np.flatnonzero(m["blocked"])) == [460]
    assert list(np.flatnonzero(m["busy"])) == [470]
    assert list(np.flatnonzero(m["unexplained"])) == [300, 400]
    c = late_causes(rec, 0.02)
    assert (c.late, c.runnable, c.steal, c.irq, c.stopped, c.busy, c.unexplained) == (
        8, 1, 1, 1, 1, 1, 2)
    assert ("1 waited runnable (the run queue), 1 with steal time (the hypervisor), 1 with "
            "an interrupt storm, 1 lost while neither running, queued nor asleep (its CPU "
            "stopped), 1 ran long (CPU time above the run's median), 2 none of these (the "
            "host)") in c.describe()
    for name in ("runq_us", "cpu_us", "lost_us", "steal_us", "irqs"):  # a kernel telling none
        rec[name] = -1
    c = late_causes(rec, 0.02)
    assert not (c.queue_measured or c.cpu_measured or c.lost_measured)
    assert c.unexplained == 7  # (460 blocked)
    assert ("run queue not measured, steal and interrupts not measured, lost and CPU time "
            "not measured") in c.describe()


def test_a_timer_firing_late_is_time_lost_and_counts_as_a_stopped_cpu() -> None:
    """A clock whose sleeps before three deadlines end 3 ms after the time they asked for
    (as when a timer fires late because the virtual CPU does not run): those rows lose
    about 3 ms that the thread neither ran, waited runnable nor slept as asked, and each of
    those late wake-ups counts as a stopped CPU; the other rows lose well under a period."""
    from aero_rt.runtime.timing import late_cause_masks

    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("no /proc/thread-self/schedstat (a kernel without CONFIG_SCHED_INFO)")

    class LateTimer(MonotonicClock):
        late_calls = (20, 30, 40)  # the waits of rows 19, 29 and 39

        def __init__(self) -> None:
            super().__init__(0)
            self.calls = 0

        def sleep_until_ns(self, deadline_ns: int) -> None:
            self.calls += 1
            super().sleep_until_ns(deadline_ns)
            if self.calls in self.late_calls:
                self.sleep_calls += 1  # a sleep of the clock's, not asked for in slept_ns
                time.sleep(0.003)

    with _above_the_machines_load():
        res = _fake_loop(0.6).run(clock=LateTimer())
    assert res.clean, res.reason
    rec = res.records
    m = late_cause_masks(rec, 0.01)
    for j in (19, 29, 39):
        lost = rec["lost_us"][j] + rec["lost_us"][j - 1]
        assert rec["late_us"][j] >= 2500.0 and rec["blocks"][j] == 0, rec[j]
        assert lost >= 0.5 * rec["late_us"][j], (j, lost, rec["late_us"][j])
        assert m["stopped"][j] and not m["unexplained"][j], j
    assert res.late_causes().stopped >= 3
    assert np.median(rec["lost_us"]) < 1000.0


def test_cpu_time_charged_across_the_sleeps_counts_as_the_run_queue() -> None:
    """The CPU time the clock saw charged across its sleeps (``slept_cpu_ns``: the wait for
    the CPU after a wake-up whose preemption the kernel deferred, charged as CPU time and
    left out of schedstat's run-queue wait) moves in the row from the thread's CPU time to
    its run-queue wait; the time lost is unchanged. The real clock counts it per sleep."""
    from aero_rt.runtime.record import RECORD_DTYPE
    from aero_rt.runtime.timing import ThreadAccount

    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("no /proc/thread-self/schedstat (a kernel without CONFIG_SCHED_INFO)")
    buf = np.zeros(2, dtype=RECORD_DTYPE)
    cols = {name: buf[name] for name in RECORD_DTYPE.names or ()}
    clock = MonotonicClock(0)
    acct = ThreadAccount(0.01)
    try:
        acct.start(clock, cols)
        end = time.thread_time_ns() + 3_000_000
        while time.thread_time_ns() < end:  # 3 ms of this thread's CPU time
            pass
        clock.slept_cpu_ns += 2_000_000  # 2 ms of it charged across a sleep
        acct.count(cols, 0, clock)
        clock.sleep_until_ns(clock.now_ns() + 2_000_000)
        clock.now_ns()  # as the loop reads the time after its wait (the CPU time then)
        acct.count(cols, 1, clock)
    finally:
        acct.close()
    assert cols["runq_us"][0] >= 2000.0, buf[0]
    assert 900.0 <= cols["cpu_us"][0] < 2000.0, buf[0]
    assert abs(cols["lost_us"][0]) < 1000.0, buf[0]
    assert clock.sleep_calls == 1 and 0 <= clock.slept_cpu_ns - 2_000_000 < 2_000_000


def test_the_proc_lines_parse_on_fixed_text() -> None:
    """schedstat's run and wait times, /proc/stat's steal column per CPU (0 where a kernel
    has none) and /proc/softirqs' device softirqs per CPU, from text as Linux prints it."""
    from aero_rt.runtime.timing import parse_schedstat, parse_softirqs, parse_steal

    assert parse_schedstat("4829117331 15608042 9327\n") == (4829117331, 15608042)
    for bad in ("", "1 2", "a b c"):
        with pytest.raises(ValueError, match=r"schedstat .*expected three integers"):
            parse_schedstat(bad)
    stat = ("cpu  881211 727035 130325 905049 1122 0 1257 1622 0 0\n"
            "cpu0 409391 350542 63251 499101 429 0 562 796 0 0\n"
            "cpu1 471820 376493 67073 405947 693 0 694 825 0 0\n"
            "cpu3 1 2 3 4 5 6 7\n"
            "intr 16933450 0 0 0\nctxt 123\nbtime 1700000000\nsoftirq 1 2 3\n")
    assert parse_steal(stat) == {0: 796, 1: 825, 3: 0}
    softirqs = ("                    CPU0       CPU1       \n"
                "          HI:          0          0\n"
                "       TIMER:     370716     439371\n"
                "      NET_TX:         50         34\n"
                "      NET_RX:    1265564     993309\n"
                "       BLOCK:          0     437831\n"
                "    IRQ_POLL:          0          0\n"
                "     TASKLET:          3          1\n"
                "       SCHED:     661541     634438\n"
                "     HRTIMER:       2300       1442\n"
                "         RCU:     879755     927519\n")
    assert parse_softirqs(softirqs) == {0: 50 + 1265564 + 3, 1: 34 + 993309 + 437831 + 1}
    assert parse_softirqs(softirqs, frozenset({"TIMER"})) == {0: 370716, 1: 439371}
    with pytest.raises(ValueError, match="expected a header CPU0 CPU1"):
        parse_softirqs("HI: 0 0\n")


def test_a_record_of_schema_7_reads_with_the_kernels_columns_not_measured(
        tmp_path: Path) -> None:
    """A CSV record written before the run-queue, steal and interrupt columns reads back
    with -1 in them, and its late wake-ups' run queue and CPU counters are not measured."""
    from aero_rt.runtime.record import OLDER_SCHEMAS
    from aero_rt.runtime.recorder import read_record
    from aero_rt.runtime.timing import late_causes

    old = OLDER_SCHEMAS[7]
    cells = {"t_s": "0.5", "tick": "3", "late_us": "5000", "fault": ""}
    p = tmp_path / "seven.csv"
    p.write_text(",".join(old) + "\n" + ",".join(cells.get(n, "0") for n in old) + "\n")
    rec = read_record(p)
    assert rec["tick"][0] == 3 and rec["late_us"][0] == 5000.0
    for name in ("runq_us", "cpu_us", "lost_us", "steal_us", "irqs"):
        assert rec[name][0] == -1, name
    c = late_causes(rec, 0.02)
    assert c.measured and c.late == 1 and not c.queue_measured and not c.cpu_measured
