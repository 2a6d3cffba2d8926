"""The deadline loop's scheduling logic against a fake clock (deterministic, no wall time).

Stalls are injected by a fake driver that advances the fake clock inside ``read()``, so
each overrun case is exact: which deadlines are skipped, where the grid resumes, when the
consecutive-miss rule trips.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from aero_rt.drivers.base import Disturbance, DriverState
from loop_fakes import ConstantProfile, FakeBank, FakeClock, FakeDriver

from aero_rt.model.config import SafetyConfig
from aero_rt.runtime.faults import FAULT_OVERRUN
from aero_rt.runtime.loop import ControlLoop, driver_context
from aero_rt.runtime.record import FIELD_NAMES
from aero_rt.runtime.safety import Supervisor
from aero_rt.runtime.timing import timing_stats

T = 20_000_000  # ns


def make_loop(
    driver: FakeDriver,
    *,
    duration_s: float = 1.0,
    clock: FakeClock | None = None,
    rampdown_s: float = 0.0,
    max_misses: int = 5,
    bank: FakeBank | None = None,
    profile: object = None,
    **kw: object,
) -> tuple[ControlLoop, FakeClock, FakeBank]:
    clock = clock or FakeClock()
    bank = bank or FakeBank()
    sup = Supervisor(SafetyConfig(rampdown_s=rampdown_s), max_miss_s=max_misses * 0.02)
    loop = ControlLoop(
        driver.open(), bank, profile or ConstantProfile(), sup,  # type: ignore[arg-type]
        period_s=0.02, duration_s=duration_s,
        clock=clock, freeze_gc=False, **kw,  # type: ignore[arg-type]
    )
    return loop, clock, bank


def test_tick_count_exact_and_deadlines_on_the_grid() -> None:
    loop, clock, _ = make_loop(FakeDriver(), duration_s=1.0)
    res = loop.run()
    assert res.clean and res.reason.startswith("completed")
    rec = res.records
    assert len(rec) == 50
    assert list(rec["tick"]) == list(range(50))
    # every sleep targets t0 + k T exactly, t0 one period after start-up
    t0 = clock.sleeps[0]
    assert clock.sleeps == [t0 + k * T for k in range(50)]
    assert np.all(rec["late_us"] == 0.0)
    assert np.all(rec["missed"] == 0)
    assert np.allclose(rec["t_s"], np.arange(50) * 0.02)
    assert np.allclose(rec["period_us"][1:], 20_000.0)


def test_wake_latency_is_measured_not_accumulated() -> None:
    # a constant 300 us wake-up latency must show as lateness on every tick, never drift
    clock = FakeClock(wake_latency_ns=300_000)
    loop, _, _ = make_loop(FakeDriver(), duration_s=1.0, clock=clock)
    rec = loop.run().records
    assert np.allclose(rec["late_us"], 300.0)
    t0 = clock.sleeps[0]
    assert clock.sleeps[-1] == t0 + 49 * T  # the grid did not move


def test_stall_skips_missed_periods_without_a_burst_and_the_grid_resumes() -> None:
    clock = FakeClock()
    stall_ns = int(2.5 * T)

    def on_read(n: int) -> None:
        if n == 11:  # read #0 is start-up; read 11 is tick k = 10
            clock.advance(stall_ns)

    loop, _, _ = make_loop(FakeDriver(on_read=on_read), duration_s=1.0, clock=clock)
    res = loop.run()
    rec = res.records
    ticks = list(rec["tick"])
    # tick 10 stalled for 2.5 T: deadlines 11 and 12 have passed, 12 is run late, 11 skipped
    assert ticks[:11] == list(range(11))
    assert ticks[11] == 12
    assert rec["missed"][11] == 1
    assert rec["late_us"][11] == pytest.approx(0.5 * T / 1000)
    # no burst: every later tick is one grid period after the previous, on time
    assert ticks[12:] == list(range(13, 50))
    assert np.all(rec["late_us"][12:] == 0.0)
    assert res.missed == 1 and res.late_ticks == 1
    assert res.clean  # one stall (2 deadlines) is under the limit of 5
    assert len(rec) == 49  # 50 grid deadlines, one skipped


@pytest.mark.parametrize("rampdown_s", [0.0, 0.1])
def test_a_wait_that_wakes_past_the_last_deadline_stops_the_run_there(rampdown_s: float) -> None:
    """A stall in the second-to-last tick (k = 48 of 50) skips the last deadline: the row
    after it, at deadline 50, is the stop's (the first of the ramp-down, or 0 V with nothing
    to ramp), never a controlled tick past the run's grid."""
    clock = FakeClock()

    def on_read(n: int) -> None:
        if n == 49:  # read #0 is start-up; read 49 is tick k = 48
            clock.advance(int(2.5 * T))

    loop, _, _ = make_loop(FakeDriver(on_read=on_read), duration_s=1.0, clock=clock,
                           rampdown_s=rampdown_s, bank=FakeBank((10.0, -4.0)))
    res = loop.run()
    assert res.clean and res.reason.startswith("completed 1 s"), res.reason
    rec = res.records
    run = rec[: res.run_ticks]
    assert list(run["tick"]) == list(range(49))  # the run's rows: deadlines 0-48
    assert np.allclose(run["v_pitch"], 10.0)
    stop = rec[res.run_ticks:]
    assert stop["tick"][0] == 50 and stop["missed"][0] == 1  # deadline 49 counted skipped
    if rampdown_s:
        assert np.allclose(stop["v_pitch"], [10.0, 8.0, 6.0, 4.0, 2.0, 0.0])
    else:
        assert len(stop) == 1 and stop["v_pitch"][0] == 0.0 == stop["v_yaw"][0]
    assert res.missed == 1


def test_overrun_into_next_period_is_a_late_tick_without_skip() -> None:
    clock = FakeClock()

    def on_read(n: int) -> None:
        if n == 6:
            clock.advance(int(1.3 * T))

    loop, _, _ = make_loop(FakeDriver(on_read=on_read), duration_s=0.4, clock=clock)
    res = loop.run()
    rec = res.records
    assert list(rec["tick"]) == list(range(20))
    assert rec["missed"][6] == 0
    assert rec["late_us"][6] == pytest.approx(0.3 * T / 1000)  # ran 0.3 T behind deadline 6
    assert res.late_ticks == 1 and res.missed == 0


@pytest.mark.parametrize("limit", [3, 5])
def test_consecutive_misses_trip_the_safe_state(limit: int) -> None:
    clock = FakeClock()
    driver = FakeDriver()

    def on_read(n: int) -> None:
        if n >= 5:  # from tick 4 on, every read overruns its period by 10 %
            clock.advance(int(1.1 * T))

    driver.on_read = on_read
    loop, _, _ = make_loop(driver, duration_s=2.0, clock=clock, max_misses=limit)
    res = loop.run()
    assert not res.clean and res.exit_code == 1
    assert res.fault & FAULT_OVERRUN
    assert f"{limit} consecutive deadlines missed" in res.reason
    # the tripping tick is recorded with 0 V and the fault; the driver is left safe
    last = res.records[-1]
    assert last["v_pitch"] == 0.0 and last["v_yaw"] == 0.0
    assert last["fault"] & FAULT_OVERRUN
    assert driver.state is DriverState.INACTIVE
    assert driver.amps[-1] is False and driver.writes[-1] == (0.0, 0.0)
    assert len(res.records) == 5 + limit  # ticks 0-4 on time, then `limit` late ones


def test_one_long_stall_of_n_periods_trips() -> None:
    clock = FakeClock()

    def on_read(n: int) -> None:
        if n == 3:
            clock.advance(7 * T)

    loop, _, _ = make_loop(FakeDriver(on_read=on_read), duration_s=1.0, clock=clock)
    res = loop.run()
    assert res.fault & FAULT_OVERRUN
    assert res.records["missed"][-1] == 6


def test_lockstep_never_sleeps_and_takes_time_from_the_device() -> None:
    driver = FakeDriver(lockstep=True, on_read=lambda n: (0.0, 0.0, 0.02 * n + 100.0))
    loop, clock, _ = make_loop(driver, duration_s=0.5)
    res = loop.run()
    assert clock.sleeps == []
    assert len(res.records) == 25
    # loop time = device time since the first tick's read (the start-up read is at 100 s)
    assert np.allclose(res.records["t_s"], 0.02 * np.arange(25))


def test_orderly_stop_ramps_down_then_stops() -> None:
    driver = FakeDriver()
    loop, _, _ = make_loop(driver, duration_s=0.2, rampdown_s=0.1, bank=FakeBank((10.0, -4.0)))
    res = loop.run()
    assert res.clean
    rec = res.records
    assert len(rec) == 10 + 5 + 1
    assert np.allclose(rec["v_pitch"][:10], 10.0)
    assert np.allclose(rec["v_pitch"][10:], [10.0, 8.0, 6.0, 4.0, 2.0, 0.0])
    assert np.allclose(rec["v_yaw"][10:], [-4.0, -3.2, -2.4, -1.6, -0.8, 0.0])
    assert driver.amps[-1] is False


def test_stop_command_is_clean_and_status_reports() -> None:
    driver = FakeDriver()
    replies: list[dict[str, object]] = []

    class Control:
        def __init__(self) -> None:
            self.loop: ControlLoop | None = None
            self.n = 0

        def poll(self) -> int:
            self.n += 1
            assert self.loop is not None
            if self.n == 5:
                replies.append(self.loop.handle_command({"cmd": "status"}))
            if self.n == 10:
                replies.append(self.loop.handle_command({"cmd": "stop"}))
            return 0

    ctl = Control()
    loop, _, _ = make_loop(driver, duration_s=5.0, control=lambda _handler: ctl)
    ctl.loop = loop
    res = loop.run()
    assert res.clean and res.reason == "stop command"
    assert len(res.records) == 11
    assert replies[0]["ok"] is True and replies[0]["tick"] == 4
    assert replies[1] == {"ok": True, "stopping": True}


def test_reference_commands_set_step_and_refuse_beyond_the_soft_limit() -> None:
    loop, _, bank = make_loop(FakeDriver(), duration_s=0.1)
    ref = {"cmd": "reference", "psi_deg": None}
    ok = loop.handle_command({**ref, "mode": "set", "theta_deg": 10.0})
    assert ok["ok"] and ok["theta_ref_deg"] == pytest.approx(10.0)
    ok = loop.handle_command({**ref, "mode": "step", "theta_deg": 5.0, "psi_deg": 90.0})
    assert ok["theta_ref_deg"] == pytest.approx(15.0)
    assert ok["psi_ref_deg"] == pytest.approx(90.0)  # profile psi 0 + step 90
    bad = loop.handle_command({**ref, "mode": "set", "theta_deg": 70.0})
    assert bad["ok"] is False and "soft limit" in bad["error"]
    loop.run()
    assert bank.refs[-1] == pytest.approx((math.radians(15.0), math.radians(90.0)))


def test_pause_freezes_the_profile_clock() -> None:
    class Ramp:
        def at(self, t_s: float) -> tuple[float, float]:
            return 0.01 * t_s, 0.0

    loop, _, bank = make_loop(FakeDriver(), duration_s=0.1, profile=Ramp())
    loop.operator.t_s = 0.04  # a pause request served at 0.04 s of loop time
    loop.handle_command({"cmd": "pause"})
    loop.run()
    assert all(r[0] == pytest.approx(0.0004) for r in bank.refs)


def test_disturb_command_on_hardware_is_refused_with_clear_text() -> None:
    loop, _, _ = make_loop(FakeDriver(supports_disturbances=False), duration_s=0.1)
    rep = loop.handle_command(
        {"cmd": "disturb", "kind": "pitch_torque", "amplitude": 1.0, "duration_s": 0.2}
    )
    assert rep["ok"] is False and "cannot inject" in rep["error"]


def test_scheduled_disturbances_are_injected_at_their_time() -> None:
    driver = FakeDriver()
    d = Disturbance("pitch_torque", -1.0, 0.3, t_s=0.1)
    loop, _, _ = make_loop(driver, duration_s=0.3, disturbances=[d])
    loop.run()
    # t_s = 0.1 s is tick 5: injected right after its read (the 7th, counting start-up)
    assert driver.injected == [(7, Disturbance("pitch_torque", -1.0, 0.3, None))]


def test_record_buffer_is_the_shared_record_type_and_timing_stats() -> None:
    loop, _, _ = make_loop(FakeDriver(), duration_s=0.2, clock=FakeClock(wake_latency_ns=1000))
    res = loop.run()
    assert res.records.dtype.names == FIELD_NAMES
    st = timing_stats(res.records)
    assert st.ticks == 10 and st.late_median_us == pytest.approx(1.0)
    assert st.period_mean_us == pytest.approx(20_000.0)


def test_no_allocation_growth_per_tick_with_the_real_sim_and_bank(tmp_path: Path) -> None:
    """Over 1200 lockstep ticks of the real sim and the real switched bank, the number of
    live container objects (gc generation-0 count; collection is off in the loop) and the
    traced heap do not grow: the tick allocates nothing that outlives it."""
    import gc
    import tracemalloc

    from aero_rt.controllers.bank import SwitchedBank
    from aero_rt.controllers.bankcache import ensure_bank
    from aero_rt.drivers.registry import open_driver

    from aero_rt.model.config import load_config
    from aero_rt.runtime.profiles import paper_profile

    cfg = load_config()
    bank = SwitchedBank.from_file(ensure_bank(cfg, tmp_path / "bank.json"), cfg.bank, 0.02)
    drv = open_driver("sim://?realtime=0", driver_context(cfg)).open()
    counts = np.zeros(24, dtype=np.int64)
    heap = np.zeros(24, dtype=np.int64)
    j = np.zeros(1, dtype=np.int64)

    def sample(loop: ControlLoop) -> None:  # stores into preallocated arrays only
        counts[j[0]] = gc.get_count()[0]
        heap[j[0]] = tracemalloc.get_traced_memory()[0]
        j[0] += 1

    sup = Supervisor(SafetyConfig(rampdown_s=0.0))
    loop = ControlLoop(drv, bank, paper_profile(), sup, period_s=0.02, duration_s=24.0,
                       status=sample, status_every_s=1.0)
    tracemalloc.start()
    try:
        res = loop.run()
    finally:
        tracemalloc.stop()
    drv.close()
    assert res.clean and j[0] == 24
    # from the 5th second on (after the first switches and injections have happened)
    assert counts[-1] - counts[4] <= 1
    assert heap[-1] - heap[4] < 2048  # bytes, over 950 ticks


class _LossyDriver(FakeDriver):
    """A fake device whose wire loses a reply on every third read."""

    @property
    def wire_errors(self) -> int:
        return self.reads // 3


def test_the_drivers_wire_error_count_is_recorded_on_every_tick() -> None:
    drv = _LossyDriver()
    loop, _, _ = make_loop(drv, duration_s=0.4)
    rec = loop.run().records
    # read 0 is the start-up read; row k is recorded after read k + 1
    assert list(rec["wire_errors"]) == [(k + 2) // 3 for k in range(len(rec))]
    plain, _, _ = make_loop(FakeDriver(), duration_s=0.2)
    assert not np.any(plain.run().records["wire_errors"])  # the contract's default: 0


def test_each_row_says_when_its_write_was_issued() -> None:
    """``write_us`` (wake-up to the write handed to the driver) comes after the read and
    before the write returns (``compute_us``) on every row that wrote; NaN on a tick that
    tripped before writing."""
    loop, _, _ = make_loop(FakeDriver(), duration_s=0.4)
    rec = loop.run().records
    assert len(rec) >= 20
    assert np.all(np.isfinite(rec["write_us"]))
    assert np.all((rec["write_us"] >= 0.0) & (rec["write_us"] <= rec["compute_us"]))
    # a pitch past the trip limit on read 5: the guard trips that tick before it writes
    tripped, _, _ = make_loop(FakeDriver(theta_fn=lambda n: 0.0 if n < 5 else 1.5),
                              duration_s=0.4)
    res = tripped.run()
    rec = res.records
    assert not res.clean and res.fault and len(rec) == 5, (res.reason, len(rec))
    assert np.isnan(rec["write_us"][-1]) and np.all(np.isfinite(rec["write_us"][:-1]))


@pytest.mark.parametrize("t_push", [0.0, 0.01, 0.5, 0.5 + 1e-12, 0.98])
def test_the_undisturbed_fork_is_taken_before_the_first_disturbance(t_push: float) -> None:
    d = Disturbance("pitch_torque", -1.0, 0.1, t_s=t_push)
    loop, _, _ = make_loop(FakeDriver(lockstep=True), duration_s=1.0, rampdown_s=0.1,
                           disturbances=[Disturbance("pitch_kick", 1.0, 0.0, t_s=0.99), d],
                           fork_undisturbed=True)
    res = loop.run()
    (reads, _), _ = loop.driver.injected
    pushed_row = reads - 2  # the start-up read, then one read per row
    assert pushed_row == int(np.flatnonzero(res.records["t_s"] >= t_push)[0])
    fork = loop.undisturbed
    assert fork is not None and fork.driver.injected == []  # nothing injected before it
    assert pushed_row - 2 <= fork.n <= pushed_row  # at most two rows flown again
    twin = fork.resume(1.0)
    assert fork.driver.injected == [] and twin.clean and twin.run_ticks == 50
    # the flight of a loop built without disturbances, ramp-down included
    plain, _, _ = make_loop(FakeDriver(lockstep=True), duration_s=1.0, rampdown_s=0.1)
    expected = plain.run().records
    assert len(twin.records) == len(expected) > 50
    for name in FIELD_NAMES:
        if name not in ("late_us", "compute_us", "write_us", "period_us"):  # host clock
            assert np.array_equal(twin.records[name], expected[name]), name


def test_the_undisturbed_fork_is_refused_where_it_cannot_be_copied() -> None:
    with pytest.raises(ValueError, match="fork_undisturbed: expected a lockstep driver"):
        make_loop(FakeDriver(), fork_undisturbed=True)
    with pytest.raises(ValueError, match="fork_undisturbed: expected a lockstep driver"):
        make_loop(FakeDriver(lockstep=True), fork_undisturbed=True, status=lambda loop: None)
    loop, _, _ = make_loop(FakeDriver(lockstep=True), fork_undisturbed=True,
                           disturbances=[Disturbance("pitch_kick", 1.0, 0.0, t_s=0.5)])
    with pytest.raises(ValueError, match="resume: this loop is no undisturbed fork"):
        loop.resume(1.0)
    loop.run()
    assert loop.undisturbed is not None
    for duration_s in (2.0, 0.4, math.nan):  # past the run's end, before the fork
        with pytest.raises(ValueError, match=r"resume: duration_s .*: expected from the "
                                             r"fork's 0\.5 s to the run's 1 s"):
            loop.undisturbed.resume(duration_s)


def test_a_record_of_the_previous_schema_is_read_with_its_new_columns_not_measured(
        tmp_path: Path) -> None:
    """Schema 5 had no thread counters: its record reads back, those columns -1."""
    from aero_rt.runtime.record import OLDER_SCHEMAS
    from aero_rt.runtime.recorder import read_record

    old = OLDER_SCHEMAS[5]
    p = tmp_path / "old.csv"
    row = ",".join("0.5" if name == "t_s" else "3" if name == "tick" else "0" for name in old)
    p.write_text(",".join(old) + "\n" + row + "\n")
    rec = read_record(p)
    assert len(rec) == 1 and rec["t_s"][0] == 0.5 and rec["tick"][0] == 3
    for name in ("minflt", "majflt", "preempts", "blocks", "py_threads"):
        assert rec[name][0] == -1
    from aero_rt.runtime.timing import late_causes

    assert not late_causes(rec, 0.02).measured


def test_a_record_names_its_faults_and_reads_them_back_as_bits(tmp_path: Path) -> None:
    """The CSV's fault column holds names joined by |, empty on the rows without any."""
    from aero_rt.runtime.recorder import CsvRecorder, read_record

    clock = FakeClock()

    def on_read(n: int) -> None:
        if n >= 5:  # every read from tick 4 on overruns: the overrun trip
            clock.advance(int(1.1 * T))

    path = tmp_path / "rec.csv"
    with CsvRecorder(path, fsync_every_s=0.0) as rec:
        loop, _, _ = make_loop(FakeDriver(on_read=on_read), duration_s=2.0, clock=clock,
                               max_misses=3, recorder=rec)
        res = loop.run()
    assert res.fault & FAULT_OVERRUN
    lines = path.read_text().splitlines()
    j = lines[0].split(",").index("fault")
    cells = [line.split(",")[j] for line in lines[1:]]
    assert cells[:-1] == [""] * (len(cells) - 1) and cells[-1] == "FAULT_OVERRUN"
    back = read_record(path)
    assert np.array_equal(back["fault"], res.records["fault"])


def test_fault_names_join_every_bit_and_read_back() -> None:
    from aero_rt.runtime.faults import (
        FAULT_CONTROLLER,
        STOP_COMMAND,
        STOP_SIGNAL,
        fault_bits,
        fault_names,
    )

    assert fault_names(0) == "" and fault_names(STOP_COMMAND) == "STOP_COMMAND"
    both = FAULT_CONTROLLER | 2 | 1 << 5
    assert fault_names(both) == "BANK_STATE|BIT_5|FAULT_CONTROLLER"
    for bits in (0, 1, STOP_SIGNAL, both, STOP_SIGNAL | STOP_COMMAND | FAULT_OVERRUN):
        assert fault_bits(fault_names(bits)) == bits
    assert fault_bits("33554432") == STOP_COMMAND  # schema 6 and older: the integer
    with pytest.raises(ValueError, match="unknown fault name 'STOP'"):
        fault_bits("FAULT_OVERRUN|STOP")


def test_a_record_of_schema_6_reads_its_integer_faults(tmp_path: Path) -> None:
    """Schema 6 wrote the fault bits as an integer under the same header."""
    from aero_rt.runtime.errors import RecordError
    from aero_rt.runtime.faults import STOP_SIGNAL, fault_names
    from aero_rt.runtime.recorder import read_record

    p = tmp_path / "v6.csv"
    rows = [",".join("1" if n == "tick" else str(bits) if n == "fault" else "0"
                     for n in FIELD_NAMES) for bits in (0, STOP_SIGNAL, 8193)]
    p.write_text(",".join(FIELD_NAMES) + "\n" + "\n".join(rows) + "\n")
    rec = read_record(p)
    assert list(rec["fault"]) == [0, STOP_SIGNAL, 8193]
    assert fault_names(int(rec["fault"][2])) == "BANK_MEASUREMENT|FAULT_OVERRUN"
    p.write_text(",".join(FIELD_NAMES) + "\n"
                 + ",".join("NOPE" if n == "fault" else "0" for n in FIELD_NAMES) + "\n")
    with pytest.raises(RecordError, match=r"line 2, column fault: unknown fault name 'NOPE'"):
        read_record(p)


def test_no_garbage_collection_runs_during_the_loop_whatever_a_tick_allocates() -> None:
    """The collector is off for the whole loop (frozen after start-up, disabled): a tick that
    allocates enough container objects to cross generation 0's threshold many times over
    starts no collection, nothing in the tick re-enables it, and the run restores it."""
    import gc

    collections: list[tuple[int, bool, int]] = []  # (reads so far, amplifiers on, gen)
    enabled: list[bool] = []

    def note(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            collections.append((len(enabled), bool(drv.amps and drv.amps[-1]),
                                info["generation"]))

    def allocate(n: int) -> None:
        enabled.append(gc.isenabled())
        junk = [[i] for i in range(5 * gc.get_threshold()[0])]  # containers: counted by gc
        junk.append(junk)  # a cycle, collectable only by the collector
        return None

    clock = FakeClock()
    sup = Supervisor(SafetyConfig(rampdown_s=0.0), max_miss_s=0.1)
    drv = FakeDriver(on_read=allocate)
    loop = ControlLoop(drv.open(), FakeBank(),  # type: ignore[arg-type]
                       ConstantProfile(), sup, period_s=0.02, duration_s=0.5, clock=clock)
    was = gc.isenabled()
    gc.enable()
    gc.callbacks.append(note)
    try:
        res = loop.run()
    finally:
        gc.callbacks.remove(note)
        if not was:
            gc.disable()
    assert res.clean, res.reason
    assert len(enabled) == 26 and not any(enabled[1:])  # read 0: start-up, before the loop
    # the start-up's own full collection (before freezing), none from the first tick to the
    # end of the flight (the amplifiers off)
    assert [c for c in collections if c[0] >= 2 and c[1]] == [], collections
    assert (1, True, 2) in collections
    assert gc.isenabled()  # restored


def test_late_causes_reads_each_late_wake_ups_row_and_the_one_before() -> None:
    """A constructed record at 50 Hz (the late threshold 2000 us): each late wake-up's
    causes come from its row and the previous one; a slow row with none is the host's."""
    from aero_rt.runtime.record import RECORD_DTYPE
    from aero_rt.runtime.timing import late_causes

    rec = np.zeros(8, dtype=RECORD_DTYPE)
    rec["late_us"] = [0, 5000, 0, 2500, 0, 3000, 10, 1999]
    rec["missed"][6] = 2  # a skip is late whatever its remainder
    rec["minflt"][0] = 900  # before row 1: row 1 met page faults
    rec["preempts"][3] = 1  # row 3 preempted
    rec["blocks"][4], rec["py_threads"][4] = 2, 1  # before row 5: the GIL
    rec["blocks"][6] = 1  # row 6 blocked, no other thread
    c = late_causes(rec, 0.02)
    assert (c.late, c.threshold_us) == (4, 2000.0)  # rows 1, 3, 5, 6 (row 7: under)
    assert (c.faults, c.preempted, c.gil, c.blocked, c.unexplained) == (1, 1, 1, 1, 0)
    rec["blocks"][6] = 0
    assert late_causes(rec, 0.02).unexplained == 1
    assert "1 with page faults, 1 preempted" in c.describe()
