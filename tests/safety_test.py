"""The safety supervisor, alone and inside the loop: every trip leaves 0 V, amplifiers off
and a record complete up to the tripping tick.

The loop cases use the fake clock and fake driver of ``loop_fakes`` (deterministic); the
signal cases deliver real SIGINT/SIGTERM to this process while a real-clock loop runs.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from aero_rt.drivers.base import DriverState
from aero_rt.drivers.errors import DriverTimeout
from loop_fakes import ConstantProfile, FakeBank, FakeClock, FakeDriver

from aero_rt.model.config import SafetyConfig
from aero_rt.runtime.faults import (
    FAULT_CONTROLLER,
    FAULT_DRIVER,
    FAULT_EXCEPTION,
    FAULT_IMPLAUSIBLE,
    FAULT_MEASUREMENT,
    FAULT_MOTION,
    FAULT_PITCH_LIMIT,
    FAULT_PITCH_RATE,
    FAULT_SIGNAL,
    FAULT_STALE,
    STOP_SIGNAL,
    describe_fault,
)
from aero_rt.runtime.loop import ControlLoop
from aero_rt.runtime.recorder import CsvRecorder, read_record
from aero_rt.runtime.safety import Supervisor


def run_loop(
    driver: FakeDriver,
    bank: FakeBank | None = None,
    *,
    duration_s: float = 1.0,
    cfg: SafetyConfig | None = None,
    recorder: CsvRecorder | None = None,
    clock: FakeClock | None = None,
):
    sup = Supervisor(cfg or SafetyConfig(rampdown_s=0.0), max_miss_s=0.1)
    loop = ControlLoop(
        driver.open(), bank or FakeBank(), ConstantProfile(), sup, period_s=0.02,
        duration_s=duration_s, clock=clock or FakeClock(), recorder=recorder, freeze_gc=False,
    )
    return loop.run()


#: The rate rules widened out of the way, for fakes whose pitch moves a tick at a time
#: faster than the AERO can (tests of the other rules).
TELEPORT = SafetyConfig(rampdown_s=0.0, pitch_rate_limit_deg_s=10000.0, motion_torque_nm=50.0,
                        motion_margin=5.0)


def assert_safe(driver: FakeDriver) -> None:
    assert driver.state is DriverState.CLOSED or driver.state is DriverState.INACTIVE
    assert driver.amps[-1] is False
    assert driver.writes[-1] == (0.0, 0.0)
    assert driver.last_applied == (0.0, 0.0)


# ---------------------------------------------------------------------- supervisor alone


def test_soft_limit_is_armed_only_after_the_pitch_has_been_inside() -> None:
    sup = Supervisor(SafetyConfig(pitch_soft_limit_deg=58.0))
    rest = math.radians(-60.0)  # the AERO rests on its end stop, beyond the soft limit
    assert sup.check_measurement(rest, 0.0, 0.0) == 0
    assert sup.check_measurement(math.radians(-40.0), 0.0, 0.02) == 0
    assert sup.armed
    bits = sup.check_measurement(math.radians(58.5), 0.0, 0.04)
    assert bits == FAULT_PITCH_LIMIT and sup.tripped
    assert "58.5 deg beyond the soft limit +-58 deg" in sup.reason


def test_soft_limit_is_off_during_the_final_ramp_down() -> None:
    sup = Supervisor(SafetyConfig())
    sup.check_measurement(0.0, 0.0, 0.0)
    assert sup.check_measurement(math.radians(-60.0), 0.0, 0.02, limits=False) == 0
    assert not sup.tripped


def test_stale_watchdog_counts_ticks_without_a_new_timestamp() -> None:
    sup = Supervisor(SafetyConfig(stale_s=0.06))
    assert sup.check_measurement(0.0, 0.0, 1.0) == 0
    assert sup.check_measurement(0.0, 0.0, 1.0) == 0  # 1 stale
    assert sup.check_measurement(0.0, 0.0, 1.0) == 0  # 2 stale
    assert sup.check_measurement(0.0, 0.0, 1.0) == FAULT_STALE  # 3 stale: trip
    assert "stuck at 1.000000 s for 3 ticks" in sup.reason


def test_stale_count_resets_when_time_advances() -> None:
    sup = Supervisor(SafetyConfig(stale_s=0.04))
    for t in (0.0, 0.0, 0.02, 0.02, 0.04):
        assert sup.check_measurement(0.0, 0.0, t) == 0
    assert not sup.tripped


@pytest.mark.parametrize("theta,psi", [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 0.0)])
def test_non_finite_measurement_trips(theta: float, psi: float) -> None:
    sup = Supervisor(SafetyConfig())
    assert sup.check_measurement(theta, psi, 0.0) == FAULT_MEASUREMENT


def test_reasons_accumulate_in_order_and_fault_names() -> None:
    sup = Supervisor(SafetyConfig())
    sup.stopping("completed 30 s")
    assert sup.reason == "completed 30 s" and not sup.tripped
    sup.trip(FAULT_DRIVER, "driver read failed: x")
    sup.trip(FAULT_EXCEPTION, "ValueError: y")
    assert sup.reason == "driver read failed: x; then ValueError: y"
    assert describe_fault(sup.fault) == "driver, exception"
    assert describe_fault(0) == "none"


# ---------------------------------------------------------------------- trips in the loop


def test_pitch_beyond_soft_limit_trips_with_zero_volts_and_complete_record() -> None:
    # rests at -60 deg, lifts to 0, then runs away upward past +58 deg at tick 20
    def theta(n: int) -> float:
        return math.radians(-60.0) if n < 3 else math.radians(0.0 if n < 21 else 59.0)

    driver = FakeDriver(theta_fn=theta)
    res = run_loop(driver, cfg=TELEPORT)
    assert not res.clean and res.exit_code == 1
    assert res.fault & FAULT_PITCH_LIMIT
    assert len(res.records) == 21  # ticks 0..20, the tripping tick recorded
    last = res.records[-1]
    assert last["fault"] & FAULT_PITCH_LIMIT and last["v_pitch"] == 0.0
    assert np.all(res.records["v_pitch"][:-1] == 5.0)
    assert_safe(driver)


def test_driver_timeout_on_read_trips() -> None:
    def on_read(n: int) -> None:
        if n == 8:
            raise DriverTimeout("no answer from the device within 50 ms (check the cable)")

    driver = FakeDriver(on_read=on_read)
    res = run_loop(driver)
    assert res.fault & FAULT_DRIVER
    assert "driver read failed: no answer from the device" in res.reason
    assert len(res.records) == 8
    assert_safe(driver)


def test_driver_error_on_write_trips() -> None:
    driver = FakeDriver()
    driver.write_error = DriverTimeout("write timed out")
    res = run_loop(driver)
    assert res.fault & FAULT_DRIVER and "driver write failed: write timed out" in res.reason
    assert len(res.records) == 1
    assert res.records[0]["v_pitch"] == 0.0


def test_controller_fault_trips_and_its_bits_are_recorded() -> None:
    driver = FakeDriver()
    res = run_loop(driver, FakeBank(fault_at=12))
    assert res.fault & FAULT_CONTROLLER and res.fault & 1
    assert "controller fault 0x1" in res.reason
    assert len(res.records) == 13
    assert res.records[-1]["fault"] & 1
    assert_safe(driver)


def test_stale_measurement_trips_in_the_loop() -> None:
    driver = FakeDriver(on_read=lambda n: (0.0, 0.0, 0.02 * min(n, 10)))
    res = run_loop(driver, cfg=SafetyConfig(stale_s=0.1, rampdown_s=0.0))
    assert res.fault & FAULT_STALE
    # reads 0..10 advance (start-up read + ticks 0..9); ticks 10..14 are stale
    assert len(res.records) == 15
    assert_safe(driver)


def test_any_exception_in_the_tick_trips_and_keeps_every_row(tmp_path: Path) -> None:
    class Exploding(FakeBank):
        def step(self, t_s, y, r):
            if self.steps == 30:
                raise ZeroDivisionError("boom")
            return super().step(t_s, y, r)

    driver = FakeDriver()
    path = tmp_path / "rec.csv"
    with CsvRecorder(path) as rec:
        res = run_loop(driver, Exploding(), recorder=rec)
    assert res.fault & FAULT_EXCEPTION and "ZeroDivisionError: boom" in res.reason
    back = read_record(path)
    assert len(back) == len(res.records) == 31
    assert np.array_equal(back["tick"], np.arange(31))
    assert back["v_pitch"][-1] == 0.0
    assert_safe(driver)


def test_exception_outside_the_tick_body_still_reaches_the_safe_state(tmp_path: Path) -> None:
    class BadPublisher:
        drops = 0

        def __init__(self) -> None:
            self.n = 0

        def publish(self, row, extra) -> bool:
            self.n += 1
            if self.n == 7:
                raise RuntimeError("socket gone")
            return True

    driver = FakeDriver()
    sup = Supervisor(SafetyConfig(rampdown_s=0.0))
    path = tmp_path / "rec.csv"
    with CsvRecorder(path) as rec:
        loop = ControlLoop(
            driver.open(), FakeBank(), ConstantProfile(), sup, period_s=0.02, duration_s=1.0,
            clock=FakeClock(), publisher=BadPublisher(), recorder=rec, freeze_gc=False,
        )
        res = loop.run()
    assert not res.clean and "RuntimeError: socket gone" in res.reason
    assert len(read_record(path)) == 7
    assert_safe(driver)


# ---------------------------------------------------------------------- real signals


def _signal_after(sig: int, delay_s: float) -> threading.Timer:
    t = threading.Timer(delay_s, os.kill, (os.getpid(), sig))
    t.start()
    return t


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.realtime
def test_signal_ramps_down_then_stops(sig: int) -> None:
    driver = FakeDriver(on_read=None)
    # real clock, 50 Hz, a 0.2 s ramp (10 ticks); the signal arrives ~0.3 s in
    sup = Supervisor(SafetyConfig(rampdown_s=0.2), max_miss_s=1)
    bank = FakeBank((12.0, -2.0))
    import time

    driver.on_read = lambda n: (0.0, 0.0, time.monotonic())
    loop = ControlLoop(driver.open(), bank, ConstantProfile(), sup, period_s=0.02, duration_s=5.0,
                       freeze_gc=False)
    timer = _signal_after(sig, 0.3)
    try:
        res = loop.run()
    finally:
        timer.cancel()
    name = signal.Signals(sig).name
    # an operator's stop: orderly, clean (exit code 0), and the record says which
    assert res.clean and res.exit_code == 0 and res.operator_stop
    assert res.fault == 0
    assert f"{name} received" == res.reason
    v = res.records["v_pitch"]
    assert len(res.records) < 50  # stopped long before 5 s
    tail = v[-11:]
    assert np.allclose(tail, 12.0 * np.arange(10, -1, -1) / 10)  # linear ramp to 0
    assert np.all(res.records["fault"][-11:] == STOP_SIGNAL)
    assert np.all(res.records["fault"][:-11] == 0)
    assert_safe(driver)
    assert signal.getsignal(sig) is not sup._on_signal  # handlers restored


@pytest.mark.realtime
def test_a_second_signal_during_the_ramp_stops_at_once() -> None:
    import time

    driver = FakeDriver(on_read=lambda n: (0.0, 0.0, time.monotonic()))
    sup = Supervisor(SafetyConfig(rampdown_s=1.0), max_miss_s=1)
    loop = ControlLoop(driver.open(), FakeBank((12.0, -2.0)), ConstantProfile(), sup, period_s=0.02,
                       duration_s=5.0, freeze_gc=False)
    timers = [_signal_after(signal.SIGINT, 0.3), _signal_after(signal.SIGTERM, 0.5)]
    try:
        res = loop.run()
    finally:
        for t in timers:
            t.cancel()
    assert res.reason == "SIGINT received; then SIGTERM received again: stopped at once"
    assert not res.clean and res.exit_code == 1 and res.fault & FAULT_SIGNAL
    v = res.records["v_pitch"]
    assert 0.0 < v[-2] < 12.0  # part-way down the 1 s ramp when the second signal came
    assert v[-1] == 0.0 and len(res.records) < 0.3 / 0.02 + 50
    assert_safe(driver)


# ---------------------------------------------------------------------- motion plausibility


@pytest.fixture(scope="module")
def paper() -> tuple[object, dict]:
    """The shipped config and its bank (designed and cached on first use)."""
    from aero_rt.controllers.bankcache import ensure_bank
    from aero_rt.controllers.bankfile import load_bank

    from aero_rt.model.config import load_config

    cfg = load_config(None)
    return cfg, load_bank(ensure_bank(cfg), expected_period_s=cfg.period_s)


def _fly(paper: tuple[object, dict], duration_s: float, **sim_options: object):
    from aero_rt.analysis.scenario import simulate
    from aero_rt.runtime.profiles import make_profile

    cfg, bank = paper
    return simulate(cfg, bank, make_profile("paper"), duration_s, **sim_options)


def _trip_time(res) -> float:
    """Device time of the tripping tick (the loop's time starts a period after the
    device's: its first tick reads the device at one period)."""
    return float(res.records["t_s"][-1]) + 0.02


@pytest.mark.parametrize("fault, options", [
    ("a -35 deg jump of the reading at 6 s", {"pitch_jump": (math.radians(-35.0), 6.0)}),
    ("a panel restart at 6 s", {"panel_reset_s": 6.0}),
])
def test_a_reading_that_jumps_trips_within_a_second(paper, fault: str, options) -> None:
    res = _fly(paper, 9.0, **options)
    assert not res.clean, f"{fault}: not caught ({res.reason})"
    assert res.fault & (FAULT_PITCH_RATE | FAULT_IMPLAUSIBLE), res.reason
    assert 6.0 - 1e-9 <= _trip_time(res) <= 7.0, (fault, _trip_time(res), res.reason)
    assert res.records["v_pitch"][-1] == 0.0 and res.records["v_yaw"][-1] == 0.0


def test_the_undisturbed_flight_does_not_trip_the_rate_rules(paper) -> None:
    res = _fly(paper, 9.0)
    assert res.clean, res.reason


def test_counts_per_rev_twice_too_high_trip_once_the_aero_is_on_its_stop(paper) -> None:
    # host 4096 counts/rev over a 2048 panel: every movement reads half; the AERO reaches
    # its +60 deg stop while the reading says 0 deg (the step to +25 deg at 5 s); the
    # motor-against-its-axis rule trips there (window 0.8 s)
    from aero_rt.drivers.sim import SimDriver

    from aero_rt.runtime.loop import driver_context

    cfg, _ = paper
    drv = SimDriver.from_context(driver_context(cfg), realtime=False, pitch_scale=0.5)
    res = _fly(paper, 9.0, driver=drv)
    assert not res.clean and res.fault & FAULT_MOTION, res.reason
    assert "unchanged at 0.0 deg" in res.reason
    assert _trip_time(res) < 7.0


def test_the_envelope_follows_the_voltage() -> None:
    # at rest (0 V) the AERO can rise at most (5 N m - m g l / 2) / B_p: 267 deg/s, 333 with
    # the margin; at 24 V it can rise much faster: the same reading is then plausible
    def rise(volts: float, deg_per_tick: float) -> int:
        sup = Supervisor(SafetyConfig())  # the default rig: 0.02 s, 24 V
        bits = 0
        for k in range(60):  # 0.6 s at rest, then the reading moves
            theta = math.radians(-60.0 + max(0, k - 30) * deg_per_tick)
            bits |= sup.check_rate(0.02 * k, theta, 0.0, volts, 0.0)
        return bits

    assert rise(0.0, 8.0) == FAULT_IMPLAUSIBLE  # 400 deg/s with no voltage
    assert rise(24.0, 8.0) == 0
    assert rise(24.0, 15.0) == FAULT_PITCH_RATE  # 750 deg/s: beyond any voltage


# ---------------------------------------------------------------------- signals from outside


@pytest.mark.realtime
def test_sigabrt_sent_by_another_process_ramps_to_0_v_and_exits_0(tmp_path: Path) -> None:
    rec = tmp_path / "r.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--duration", "3", "--no-telemetry",
         "--quiet", "--disturb", "none", "--rt", "none", "--record", str(rec)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("run: scheduling:"):
            break
    time.sleep(0.5)  # flying
    os.kill(proc.pid, signal.SIGABRT)  # as systemd's watchdog does
    out = proc.stdout.read()
    assert proc.wait(timeout=30) == 0, out
    assert "run: stopped (orderly ramp-down): SIGABRT" in out, out
    rows = read_record(rec)
    assert rows["v_pitch"][-1] == 0.0 and rows["v_yaw"][-1] == 0.0
    assert np.any(rows["fault"] & STOP_SIGNAL) and not np.any(rows["fault"] & FAULT_SIGNAL)


_SEGFAULTING_RUN = """
import ctypes, numpy as np
from aero_rt.runtime.loop import ControlLoop
from aero_rt.model.config import SafetyConfig
from aero_rt.runtime.safety import Supervisor
from aero_rt.drivers.sim import SimDriver

class Bank:
    i_s = fault = n = 0
    def reset(self, y, r): pass
    def step(self, t, y, r):
        self.n += 1
        if self.n == 20:
            print("faulting", flush=True)
            ctypes.string_at(0)  # a real SIGSEGV, in the loop's own thread
        return np.array([12.0, 0.0])

class Profile:
    def at(self, t): return (0.0, 0.0)

loop = ControlLoop(SimDriver(realtime=False).open(), Bank(), Profile(),
                   Supervisor(SafetyConfig()), period_s=0.02, duration_s=2.0, freeze_gc=False)
print("survived:", loop.run().reason)
"""


def test_a_real_fault_of_the_loop_ends_the_process_at_once() -> None:
    # held SIGSEGV is no stop signal for a fault of the process itself: the kernel ends it
    # (the device is closed with it, the board's watchdog leaves 0 V); no Python code runs
    # on in a faulted process, and the run does not report an orderly stop
    proc = subprocess.run([sys.executable, "-c", _SEGFAULTING_RUN], capture_output=True,
                          text=True, timeout=60, cwd=Path(__file__).resolve().parents[1],
                          env={**os.environ, "PYTHONFAULTHANDLER": ""})
    assert proc.stdout.splitlines() == ["faulting"], proc.stdout + proc.stderr
    assert proc.returncode == -signal.SIGSEGV


@pytest.mark.parametrize("options, message", [
    ("pitch_jump_deg=-35", "option pitch_jump_deg: expected a number of degrees from -360 to "
                           "360 (with jump_at_s), got '-35'"),
    ("jump_at_s=6", "option jump_at_s: expected a time >= 0 s (with pitch_jump_deg), got '6'"),
    ("pitch_jump_deg=-400&jump_at_s=6", "option pitch_jump_deg: expected a number of degrees"),
    ("pitch_jump_deg=-35&jump_at_s=-1", "option jump_at_s: expected a time >= 0 s"),
    ("panel_reset_at_s=soon", "option panel_reset_at_s: expected"),
    ("panel_reset_at_s=-1", "option panel_reset_at_s: expected a time >= 0 s, got '-1'"),
    ("pitch_scale=0", "option pitch_scale: expected a factor from 0.1 to 10, got '0'"),
])
def test_the_sim_fault_options_refuse_bad_values(options: str, message: str) -> None:
    from aero_rt.drivers.errors import DriverError
    from aero_rt.drivers.registry import open_driver

    with pytest.raises(DriverError) as err:
        open_driver(f"sim://?{options}")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_the_emulated_panel_jumps_and_restarts_when_told() -> None:
    """``aero-rt emulate --pitch-jump-deg D --jump-at S`` and ``--panel-reset-at S``: the
    panel's pitch counter jumps by D deg (in its 2048 counts) from S on, the helicopter
    unmoved; a restart puts every counter back at 0 there, presets lost."""
    from aero_rt.drivers.emulator import AeroNodes
    from aero_rt.drivers.qflex2_frame import Command, decode_sensors, encode_command
    from aero_rt.drivers.sim import SimDriver

    def pitch_counts(**faults: float) -> list[int]:
        now = [0.0]
        nodes = AeroNodes(SimDriver(None, realtime=False, seed=1), clock=lambda: now[0],
                          **faults)
        out = []
        for k in range(10):
            now[0] = 0.1 * k
            preset = {2: -341} if k == 0 else {}  # the host presets -60 deg at open
            frame = encode_command(Command(0.0, 0.0, enable=False, encoder_preset=preset))
            enc = decode_sensors(nodes.transfer(frame)).encoders[2]
            out.append(enc - (1 << 24 if enc >= 1 << 23 else 0))
        nodes.close()
        return out

    assert pitch_counts() == [-341] * 10  # at rest, 0 V: the preset holds
    assert pitch_counts(pitch_jump_deg=-35.0, jump_after_s=0.5) == [-341] * 5 + [-540] * 5
    assert pitch_counts(panel_reset_after_s=0.5) == [-341] * 5 + [0] * 5
