"""qflex2-serial:// and qflex2-hid:// against the emulated AERO, and every wire fault.

The serial tests are real: the emulator serves the bridge protocol on a pseudo-terminal and
the driver opens that terminal with pyserial, exactly as it opens a USB CDC bridge. The HID
tests use a fake ``hid`` module (the part of hidapi's ``hid.device`` the transport calls:
``open``, ``set_nonblocking``, ``write``, ``read``, ``close``) wired to the same emulated
bridge, since no USB HID device exists here.

The emulator serves from a thread of the test process, which a loaded machine leaves
without a CPU for 5-20 ms at a time (CFS, a CPU hog beside). The tests that check what the
wire carried and what the driver counted open the port with a reply budget such a wait fits
in (:func:`emulated.serial_driver`); those about the tick's own 5 ms budget keep it and
count a reply that was merely late as a timeout plus a stale reply.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from aero_rt.drivers.base import DriverState
from aero_rt.drivers.bridge import BRIDGE_WATCHDOG_MS
from aero_rt.drivers.emulator import AeroNodes, BridgeEmulator, PtyEmulator, WireFaults
from aero_rt.drivers.errors import DeviceMissing, DriverError, DriverTimeout, ProtocolError
from aero_rt.drivers.qflex2 import STATUS_NO_REPLY, Qflex2Driver
from aero_rt.drivers.registry import open_driver
from aero_rt.drivers.sim import SimDriver
from emulated import REPLY_S, finish, serial_driver, start_emulator
from timing_bounds import SHARED_MACHINE_CONFIG, assert_grid_exact

REPO = Path(__file__).resolve().parents[1]

Factory = Callable[..., PtyEmulator]


@pytest.fixture
def emulator() -> Iterator[Factory]:
    made: list[PtyEmulator] = []

    def make(faults: WireFaults | None = None, seed: int = 1, **nodes: Any) -> PtyEmulator:
        sim = SimDriver(None, realtime=True, seed=seed)
        emu = PtyEmulator(BridgeEmulator(AeroNodes(sim, **nodes), faults, seed=seed)).start()
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.stop()


def drive(drv: Qflex2Driver, ticks: int, volts: tuple[float, float] = (6.0, 0.0)) -> list[Any]:
    """``ticks`` read/write pairs without sleeping; returns the measurements."""
    out = []
    for _ in range(ticks):
        out.append(drv.read())
        drv.write(*volts)
    return out


def collect_late(drv: Qflex2Driver, emu: PtyEmulator) -> None:
    """Faults off; once the bridge has sent every reply it holds, two clean ticks at the
    patient budget: every late reply still on the wire is read (and discarded as stale)
    before the counters are compared."""
    f = emu.bridge.faults
    f.crc_error_rate = f.drop_rate = f.delay_rate = f.garbage_rate = 0.0
    assert wait_until(lambda: emu.bridge.next_due() is None)
    tick, drv.timeout_s = drv.timeout_s, REPLY_S
    try:
        drive(drv, 2)
    finally:
        drv.timeout_s = tick


# On a loaded machine a reply can also be late by itself (the emulator or the pty's kernel
# worker not scheduled for a few ms). Such a reply times out and arrives later, where it is
# discarded as stale. So the counts compared below are: timeouts = replies really lost +
# stale replies, whatever the machine does.


def wait_until(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


# --------------------------------------------------------------------------- clean wire


def test_the_panel_rounds_each_angle_once_at_its_own_resolution() -> None:
    """The emulated panel counts the plant's angles itself: each rounded once, at its 2048 /
    4096 counts per revolution, whatever ``[sim]``'s resolution (4096 / 8192 by default).
    Rounded first at ``[sim]``'s and then again at the panel's, every other angle lands on
    a half count that ``round`` sends to the even neighbour: errors up to 0.75 count, 0.38
    RMS (measured on noise-free emulator flights: residuals 0.39 counts, against 0.29 on
    the lockstep sim at the same counts, a single rounding's 1/sqrt(12))."""
    from aero_rt.drivers.qflex2_frame import Command, decode_sensors, encode_command

    sim = SimDriver(None, realtime=False, seed=1)  # lockstep: one period a transfer
    nodes = AeroNodes(sim)
    q = (2.0 * math.pi / 2048, 2.0 * math.pi / 4096)
    rest = sim.true_state
    c0 = (round(rest[0] / q[0]), round(rest[1] / q[1]))  # the counters read 0 at power-on
    hits = [0, 0]
    for k in range(250):
        volts = (18.0, 4.0) if k < 150 else (6.0, -4.0)  # a climb, then a fall, yaw both ways
        reply = nodes.transfer(encode_command(Command(*volts, enable=True)))
        enc = decode_sensors(reply).encoders
        th, psi = sim.true_state[:2]  # the state the transfer sampled
        for ch, angle in ((0, th), (1, psi)):
            count = enc[2 + ch] - (1 << 24 if enc[2 + ch] >= 1 << 23 else 0)
            assert count == round(angle / q[ch]) - c0[ch], (k, ch)
            hits[ch] += count != 0
    assert min(hits) > 200  # the angles moved: most samples away from the power-on count
    with pytest.raises(ValueError, match=r"sim:// pitch encoder: expected counts per "
                                         r"revolution as an integer > 0, got 0"):
        sim.use_encoder(0, 4096)
    nodes.close()


@pytest.mark.realtime
def test_open_handshake_presets_and_reads_rest_angle(emulator: Factory) -> None:
    emu = emulator()
    drv = serial_driver(emu.path)
    with drv:
        assert drv.bridge_name == "aero-rt emulator"
        m = drv.read()
        # rests on the lower stop (-60 deg); read back through the preset, 2048 counts/rev
        assert m.theta == pytest.approx(math.radians(-60.0), abs=2 * 2 * math.pi / 2048)
        assert m.psi == 0.0
        assert m.status == 0
        assert emu.bridge.nodes.led == (999, 0, 0)  # red: stopped
        assert not emu.bridge.nodes.amplifiers_on
        drv.activate()
        assert emu.bridge.nodes.amplifiers_on and emu.bridge.nodes.led == (0, 999, 0)
        t = [x.t_s for x in drive(drv, 20, (12.0, 3.0))]
        assert all(b > a for a, b in itertools.pairwise(t))  # bridge clock advances
        assert emu.bridge.nodes.sim.motor_voltages == pytest.approx((12.0, 3.0), abs=0.024)
    assert not emu.bridge.nodes.amplifiers_on  # 0 V, amplifiers off on exit
    assert emu.bridge.nodes.sim.motor_voltages == (0.0, 0.0)
    assert emu.bridge.nodes.led == (999, 0, 0)
    assert drv.failed_transactions == 0 and drv.stale_replies == 0


@pytest.mark.realtime
def test_angles_follow_the_simulated_plant(emulator: Factory) -> None:
    emu = emulator()
    sim = emu.bridge.nodes.sim
    with serial_driver(emu.path) as drv:
        drv.activate()
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # full pitch voltage: the nose rises, yaw turns
            m = drv.read()
            drv.write(20.0, 10.0)
            time.sleep(0.01)
        m = drv.read()
        th, psi, _, _ = sim.true_state
    assert m.theta > math.radians(-50)
    assert m.theta == pytest.approx(th, abs=math.radians(1.0))
    assert m.psi == pytest.approx(psi, abs=math.radians(1.0))


def test_wrong_module_ids_refused_on_open(emulator: Factory) -> None:
    emu = emulator(base_id=777)
    drv = serial_driver(emu.path)
    with pytest.raises(ProtocolError, match=r"Base node module ID 777 \(that is a Qube-Servo 2\)"):
        drv.open()
    assert drv.state is DriverState.CLOSED


@pytest.mark.parametrize("url, exc, match", [
    ("qflex2-serial://", DriverError, "expected a serial port"),
    ("qflex2-serial:///dev/does-not-exist", DeviceMissing, "cannot open"),
    ("qflex2-serial:///dev/null?baud=fast", DriverError, "option baud: expected an integer"),
    ("qflex2-serial:///dev/null?timeout_ms=0", DriverError, "option timeout_ms: expected a number"),
    ("qflex2-serial:///dev/null?colour=red", DriverError, "unknown option 'colour'"),
    ("qflex2-hid://2341", DriverError, "expected VID:PID"),
    ("qflex2-hid://zz:01", DriverError, "expected VID:PID"),
])
def test_bad_urls_one_line(url: str, exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match) as info:
        open_driver(url).open()
    assert "\n" not in str(info.value)


@pytest.mark.realtime
def test_no_bridge_on_port_times_out_on_open() -> None:
    master, slave = os.openpty()  # a terminal nobody answers on
    try:
        drv = open_driver(f"qflex2-serial://{os.ttyname(slave)}?open_timeout_ms=300")
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match=r"does not answer HELLO within 0\.3 s"):
            drv.open()
        assert 0.3 <= time.monotonic() - t0 < 0.6
    finally:
        os.close(master)
        os.close(slave)


# --------------------------------------------------------------------------- wire faults


@pytest.mark.realtime
def test_corrupted_crcs_counted_and_tolerated(emulator: Factory) -> None:
    emu = emulator(WireFaults(crc_error_rate=0.1), seed=3)
    with serial_driver(emu.path) as drv:
        drv.activate()
        ms = drive(drv, 60)
        assert drv.state is DriverState.ACTIVE
        collect_late(drv, emu)
    injected = emu.bridge.stats.crc_corrupted
    assert injected > 5, injected
    assert drv.errors["crc_errors"] == injected
    assert drv.bad_replies == injected and drv.timeouts == drv.stale_replies
    assert drv.wire_errors == injected + drv.timeouts  # the count the loop records
    stale = sum(1 for m in ms if m.status & STATUS_NO_REPLY)
    assert 0 < stale <= injected
    assert all(m.t_s == p.t_s for p, m in itertools.pairwise(ms)
               if m.status & STATUS_NO_REPLY)  # a lost read repeats the last time stamp


def test_dropped_replies_are_timeouts(emulator: Factory) -> None:
    emu = emulator(WireFaults(drop_rate=0.1), seed=4)
    # the tick's budget; a wire limit no loaded machine's waits reach (counting, not the limit)
    with open_driver(f"qflex2-serial://{emu.path}?timeout_ms=5&max_bad=50") as drv:
        drv.activate()
        drive(drv, 100)
        collect_late(drv, emu)
    assert emu.bridge.stats.dropped > 5
    assert drv.timeouts == emu.bridge.stats.dropped + drv.stale_replies
    assert drv.errors["crc_errors"] == 0
    assert drv.wire_errors == drv.timeouts  # no bad replies: every loss was a timeout


def test_delayed_replies_time_out_then_are_discarded_as_stale(emulator: Factory) -> None:
    emu = emulator(WireFaults(delay_rate=0.1, delay_s=0.02), seed=5)
    # the tick's budget; a wire limit no loaded machine's waits reach (counting, not the limit)
    with open_driver(f"qflex2-serial://{emu.path}?timeout_ms=5&max_bad=50") as drv:
        drv.activate()
        drive(drv, 100)
        collect_late(drv, emu)
    delayed = emu.bridge.stats.delayed
    assert delayed > 5
    assert drv.timeouts >= delayed
    assert drv.stale_replies == drv.timeouts  # each late reply arrived later, thrown away


@pytest.mark.realtime
def test_amplifier_switching_rides_out_a_slow_link_the_tick_path_does_not(
    emulator: Factory,
) -> None:
    """Every reply 30 ms late (a loaded host's USB or pty hand-over): open and the
    amplifiers on/off, off the tick path, wait up to 100 ms per reply and succeed; a tick's
    read keeps its 5 ms and counts the late reply as lost."""
    emu = emulator(WireFaults(delay_rate=1.0, delay_s=0.03), seed=8)
    with open_driver(f"qflex2-serial://{emu.path}?timeout_ms=5") as drv:
        drv.activate()
        assert drv.state is DriverState.ACTIVE
        before = drv.timeouts
        m = drv.read()
        assert m.status & STATUS_NO_REPLY and drv.timeouts == before + 1
        drv.deactivate()
        assert drv.state is DriverState.INACTIVE


def test_garbage_between_replies_is_skipped(emulator: Factory) -> None:
    emu = emulator(WireFaults(garbage_rate=0.3), seed=6)
    with serial_driver(emu.path) as drv:
        drv.activate()
        drive(drv, 80)
        collect_late(drv, emu)
    assert emu.bridge.stats.garbage > 10
    assert drv.errors["garbage_bytes"] > 0
    # no reply lost to garbage: at worst a fake header in the junk held a reply back until
    # the next bytes came, and it was then read as stale
    assert drv.bad_replies == 0 and drv.timeouts == drv.stale_replies


@pytest.mark.realtime
def test_bad_frames_beyond_the_limit_raise_then_safe_state(emulator: Factory) -> None:
    emu = emulator(WireFaults(), seed=7)
    with serial_driver(emu.path, max_bad=4) as drv:
        drv.activate()
        drive(drv, 5, (10.0, 2.0))
        assert emu.bridge.nodes.amplifiers_on
        emu.bridge.faults.crc_error_rate = 1.0  # every reply broken from now on
        with pytest.raises(ProtocolError, match=r"4 consecutive failed transactions .*bad CRC"):
            drive(drv, 10)
        assert drv.consecutive_bad == 4
    # the commands still reach the bridge: the disable frame switched the amplifiers off
    assert not emu.bridge.nodes.amplifiers_on
    assert isinstance(drv.last_error, DriverTimeout)  # the off switch was never acknowledged


@pytest.mark.realtime
def test_stalled_device_times_out_and_bridge_watchdog_stops_motors(emulator: Factory) -> None:
    emu = emulator()
    drv = serial_driver(emu.path, max_bad=3)
    with drv:
        drv.activate()
        drive(drv, 5, (10.0, 2.0))
        drv.timeout_s = 0.005  # the tick's budget from the stall on
        emu.bridge.stall()
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match=r"3 consecutive .*no reply within 5 ms"):
            drive(drv, 10)
        assert time.monotonic() - t0 < 0.2
        # the stalled bridge's own watchdog stops the motors
        assert wait_until(lambda: not emu.bridge.nodes.amplifiers_on,
                          3 * BRIDGE_WATCHDOG_MS * 1e-3)
    assert emu.bridge.stats.watchdog_stops == 1


@pytest.mark.realtime
def test_stall_after_fault_option(emulator: Factory) -> None:
    emu = emulator(WireFaults(stall_after_s=0.3))
    # 50 transactions (0.25 s of 5 ms budgets) in a row: no loaded machine's wait before
    with open_driver(f"qflex2-serial://{emu.path}?timeout_ms=5&max_bad=50") as drv:
        drv.activate()
        with pytest.raises(DriverTimeout, match="50 consecutive"):
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                drive(drv, 1)
    served = emu.bridge.served_s
    assert served is not None and 0.3 <= served < 3.0
    assert emu.bridge.stats.ignored_stalled > 0


@pytest.mark.realtime
def test_vanished_port_raises_on_the_same_tick_and_close_is_safe(emulator: Factory) -> None:
    emu = emulator()
    drv = serial_driver(emu.path)
    drv.open()
    drv.activate()
    drive(drv, 5, (10.0, 2.0))
    emu.vanish()
    t0 = time.monotonic()
    with pytest.raises(DeviceMissing, match="went away"):
        drive(drv, 1)  # the very next read
    assert time.monotonic() - t0 < REPLY_S  # at once: no reply waited for
    drv.close()  # never raises, even with the device gone
    assert drv.state is DriverState.CLOSED
    assert isinstance(drv.last_error, DeviceMissing)
    assert wait_until(lambda: not emu.bridge.nodes.amplifiers_on, 0.5)  # gone device is safe


@pytest.mark.realtime
def test_host_that_stops_sending_gets_motors_stopped_by_bridge_watchdog(
        emulator: Factory) -> None:
    emu = emulator()
    drv = serial_driver(emu.path)
    drv.open()
    drv.activate()
    drive(drv, 3, (10.0, 0.0))
    assert emu.bridge.nodes.amplifiers_on
    # the host hangs (no close): within the watchdog time the bridge turns the motors off
    assert wait_until(lambda: not emu.bridge.nodes.amplifiers_on,
                      3 * BRIDGE_WATCHDOG_MS * 1e-3)
    drv.transport.close()


def test_host_rejected_messages_reported_by_bridge(emulator: Factory) -> None:
    emu = emulator()
    with serial_driver(emu.path) as drv:
        drv.activate()
        drive(drv, 2)
        drv.transport.write(b"\xa5\x5a\x01\x00\x00\x00\x00")  # bad CRC
        drive(drv, 2)
        assert drv.errors["bridge_rejected"] == 1
    assert emu.bridge.stats.rejected == 1


# --------------------------------------------------------------------------- HID transport


class FakeHidDevice:
    """hidapi's ``hid.device`` as the transport uses it, wired to an emulated bridge."""

    bridge: BridgeEmulator
    vid_pid = (0x2341, 0x8036)
    written: list[bytes]

    def __init__(self) -> None:
        self.opened = False
        self._queue: list[bytes] = []
        self.written = []
        FakeHidDevice.last = self  # type: ignore[attr-defined]

    def open(self, vendor_id: int, product_id: int, serial_number: str | None = None) -> None:
        if (vendor_id, product_id) != self.vid_pid:
            raise OSError("open failed")
        self.opened = True

    def set_nonblocking(self, v: int) -> int:
        return 0

    def write(self, data: bytes | list[int]) -> int:
        data = bytes(data)
        assert len(data) == 65 and data[0] == 0  # report ID 0 + one 64-byte report
        self.written.append(data)
        self.bridge.receive(data[1:])
        return len(data)

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        end = time.monotonic() + timeout_ms / 1000
        while not self._queue:
            self._queue += self.bridge.due()
            if self._queue or time.monotonic() >= end:
                break
            time.sleep(0.0005)
        if not self._queue:
            return []
        report = self._queue.pop(0)
        return list(report + bytes(64 - len(report)))[:max_length]

    def close(self) -> None:
        self.opened = False


@pytest.fixture
def fake_hid(monkeypatch: pytest.MonkeyPatch) -> Iterator[BridgeEmulator]:
    sim = SimDriver(None, realtime=True, seed=2)
    bridge = BridgeEmulator(AeroNodes(sim))
    FakeHidDevice.bridge = bridge
    module = types.ModuleType("hid")
    module.device = FakeHidDevice  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "hid", module)
    yield bridge
    bridge.nodes.close()


@pytest.mark.realtime
def test_hid_transport_same_frames_one_report_each(fake_hid: BridgeEmulator) -> None:
    drv = open_driver("qflex2-hid://2341:8036")
    with drv:
        drv.activate()
        ms = drive(drv, 10, (12.0, -3.0))
        assert fake_hid.nodes.sim.motor_voltages == pytest.approx((12.0, -3.0), abs=0.024)
        dev = FakeHidDevice.last  # type: ignore[attr-defined]
        assert all(len(r) == 65 for r in dev.written)
    assert ms[-1].theta == pytest.approx(math.radians(-60), abs=math.radians(3))
    assert not fake_hid.nodes.amplifiers_on
    assert drv.bad_replies == 0 and drv.errors["crc_errors"] == 0


def test_hid_missing_device_says_what_to_check(fake_hid: BridgeEmulator) -> None:
    with pytest.raises(DeviceMissing, match=r"HID 2341:0001: cannot open .*lsusb"):
        open_driver("qflex2-hid://2341:0001").open()


def test_hid_crc_faults_counted(fake_hid: BridgeEmulator) -> None:
    fake_hid.faults.crc_error_rate = 0.1
    with open_driver("qflex2-hid://2341:8036") as drv:
        drv.activate()
        drive(drv, 100)
        assert drv.bad_replies == fake_hid.stats.crc_corrupted
    assert fake_hid.stats.crc_corrupted > 5
    assert drv.errors["crc_errors"] == fake_hid.stats.crc_corrupted


# --------------------------------------------------------------------------- aero-rt emulate


@pytest.mark.realtime
def test_emulate_command_serves_prints_path_and_stops_on_sigint() -> None:
    proc, path = start_emulator("--seed", "3")
    try:
        with open_driver(f"qflex2-serial://{path}") as drv:
            drv.activate()
            drive(drv, 10)
        proc.send_signal(2)  # Ctrl-C
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "requests" in out and "0 bad CRC" in out


@pytest.mark.realtime
def test_emulate_command_vanish_after() -> None:
    proc, path = start_emulator("--vanish-after", "0.5")
    try:
        drv = open_driver(f"qflex2-serial://{path}")
        drv.open()
        drv.activate()
        with pytest.raises(DeviceMissing):
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                drive(drv, 1)
                time.sleep(0.01)
        drv.close()
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "port closed (vanish)" in out


def test_emulate_run_in_process_ends_under_the_normal_scheduler(
        capsys: pytest.CaptureFixture[str]) -> None:
    """``aero-rt emulate`` called in-process applies its real-time policy and memory lock for
    its run and takes them back at its end: the caller goes on under SCHED_OTHER at the nice
    value it had, unlocked."""
    from aero_rt.cli import main

    nice = os.getpriority(os.PRIO_PROCESS, 0)
    assert main(["emulate", "--duration", "0.3", "--rt", "auto"]) == 0
    assert "aero-rt emulate: scheduling:" in capsys.readouterr().out
    assert os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER
    assert os.getpriority(os.PRIO_PROCESS, 0) == nice
    with open("/proc/self/status", encoding="ascii") as f:
        assert next(int(ln.split()[1]) for ln in f if ln.startswith("VmLck:")) == 0


def test_emulate_command_bad_option_one_line() -> None:
    r = subprocess.run([sys.executable, "-m", "aero_rt", "emulate", "--crc-error-rate", "2"],
                       capture_output=True, text=True, cwd=REPO, timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "--crc-error-rate 2" in r.stderr and "expected a probability from 0 to 1" in r.stderr


# --------------------------------------------------------------------------- end to end
#
# `aero-rt run` flies the emulated AERO through qflex2-serial:// (subprocesses, real time,
# a real pty, the default real-time policy). The tracking pair runs side by side, and the
# two fault runs fly beside it once its start-up is over: about 15 s of wall time.
# Tolerance, stated up front: over the first TRACK_S = 10 s of the paper's profile (a pitch
# step of 50 deg at 5 s, a yaw step of 45 deg at 7.5 s), the run through the emulator
# (on a wire with 2 % corrupted CRCs, 1 % dropped replies, 2 % garbage) has the same IAE as
# the in-process sim run within 2 % per axis, and the two pitch and yaw trajectories differ
# by less than 1 deg RMS. The emulated encoder
# has 2048 counts/rev against the sim's 4096, so the two cannot agree exactly.
TRACK_S = 10.0


def _record(path: Path) -> Any:
    from aero_rt.runtime.recorder import read_record

    return read_record(path)


def _run(driver: str, bank: Path, record: Path, duration: float,
         *config: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--driver", driver, "--bank", str(bank),
         "--duration", str(duration), "--disturb", "none", "--record", str(record),
         "--no-telemetry", "--quiet", "--rt", "auto", *config],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )


def _flying(record: Path) -> bool:
    """Whether a run's record has rows yet (its loop is flying)."""
    try:
        return record.read_bytes().count(b"\n") > 2
    except FileNotFoundError:
        return False


def _aero_rt_processes_holding(path: str) -> list[int]:
    """PIDs of aero-rt processes with ``path`` open (read from /proc)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
            if b"aero_rt" not in cmd and b"aero-rt" not in cmd:
                continue
            if any(os.readlink(fd) == path for fd in (proc / "fd").iterdir()):
                pids.append(int(proc.name))
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return pids


@pytest.mark.slow
@pytest.mark.realtime
def test_end_to_end_aero_rt_run_through_the_emulator(tmp_path: Path) -> None:
    import numpy as np
    from aero_rt.controllers.bankcache import ensure_bank

    from aero_rt.model.config import load_config

    bank = ensure_bank(load_config())  # the paper's bank, designed once and cached
    emu_a, pty_a = start_emulator("--seed", "1", "--crc-error-rate", "0.02", "--drop-rate", "0.01",
                            "--garbage-rate", "0.02")
    # A, B and C are about tracking, counting and a vanished port, not about the limits:
    # they run on the shared-machine config and A's wire tolerates 50 failed transactions,
    # so that a host stall cannot trip them; D, about the wire's limit, has the defaults
    shared = ("--config", SHARED_MACHINE_CONFIG)
    procs = {
        "A": _run(f"qflex2-serial://{pty_a}?max_bad=50", bank, tmp_path / "A.csv", TRACK_S,
                  *shared),
        "B": _run("sim://", bank, tmp_path / "B.csv", TRACK_S, *shared),
    }
    deadline = time.monotonic() + 60  # C and D start once the pair's start-up is over
    while (not all(_flying(tmp_path / f"{k}.csv") for k in "AB") and time.monotonic() < deadline
           and all(p.poll() is None for p in procs.values())):
        time.sleep(0.05)
    # the faults 5 s into 10 s runs: a loaded host's start-up after the port's first
    # message (bank, policy, memory lock) takes seconds, and each run must fly before them
    emu_c, pty_c = start_emulator("--vanish-after", "5")
    emu_d, pty_d = start_emulator("--stall-after", "5")
    procs["C"] = _run(f"qflex2-serial://{pty_c}", bank, tmp_path / "C.csv", 10.0, *shared)
    procs["D"] = _run(f"qflex2-serial://{pty_d}", bank, tmp_path / "D.csv", 10.0)
    out = {k: finish(p) for k, p in procs.items()}
    emu_a.send_signal(2)
    out_a = finish(emu_a, 10)
    out_c = finish(emu_c, 10)  # exits by itself once its port vanished
    emu_d.send_signal(2)
    out_d = finish(emu_d, 10)

    # A vs B: tracking like the in-process sim, frame errors counted
    why = {k: o[0][-900:] + o[1][-400:] for k, o in out.items()}
    assert procs["A"].returncode == 0, why["A"]
    assert procs["B"].returncode == 0, why["B"]
    a, b = _record(tmp_path / "A.csv"), _record(tmp_path / "B.csv")
    # the wire errors are in the record as they happen: a running count on the faulty wire,
    # the driver's own total at close (after the last row only the 0 V write and at most 3
    # amplifiers-off frames remain, so at most 4 more), and none on the simulator
    failed = int(re.search(r"transactions, (\d+) failed", out["A"][1]).group(1))  # type: ignore[union-attr]
    assert np.all(np.diff(a["wire_errors"]) >= 0) and a["wire_errors"][-1] > 10
    assert 0 <= failed - a["wire_errors"][-1] <= 4, (failed, a["wire_errors"][-1])
    assert not np.any(b["wire_errors"])
    # the same ticks of the deadline grid (a loaded machine may skip a period in one run)
    _, ia, ib = np.intersect1d(a["tick"], b["tick"], return_indices=True)
    assert len(ia) >= 0.99 * TRACK_S / 0.02
    assert a["t_s"][-1] >= TRACK_S - 0.1 and b["t_s"][-1] >= TRACK_S - 0.1
    a, b = a[ia], b[ib]
    for y in ("theta", "psi"):
        iae_a = np.sum(np.abs(a[f"{y}_ref"] - a[y])) * 0.02
        iae_b = np.sum(np.abs(b[f"{y}_ref"] - b[y])) * 0.02
        assert iae_a == pytest.approx(iae_b, rel=0.02), y
        assert np.degrees(np.sqrt(np.mean((a[y] - b[y]) ** 2))) < 1.0, y
    crc_injected = int(out_a[0].split(" bad CRC")[0].rsplit(" ", 1)[1])
    assert crc_injected > 10
    assert f"crc_errors {crc_injected}," in out["A"][1]  # the driver counted every one

    # C: the port vanished mid-run: trip on that tick, record complete, emulator gone
    why = {k: o[0][-900:] + o[1][-400:] for k, o in out.items()}
    assert procs["C"].returncode == 1, why["C"]
    assert "TRIPPED: driver" in out["C"][0] and "went away" in out["C"][0], why["C"]
    c = _record(tmp_path / "C.csv")
    assert len(c) > 50 and c["fault"][-1] != 0 and np.all(c["fault"][:-1] == 0)
    assert_grid_exact(c)  # every tick up to the trip is recorded (or counted as skipped)
    assert emu_c.returncode == 0 and "port closed (vanish)" in out_c[0]
    assert _aero_rt_processes_holding(pty_c) == []  # nothing left running on that port
    assert "amplifiers off at exit" in out_c[0]

    # D: the device stalled: bad frames tolerated up to the limit (8 transactions, 4 ticks),
    # then the safe state
    assert procs["D"].returncode == 1, why["D"]
    assert "8 consecutive failed transactions" in out["D"][0], why["D"]
    assert "no reply within 5 ms" in out["D"][0], why["D"]
    d = _record(tmp_path / "D.csv")
    assert len(d) > 50 and d["fault"][-1] != 0 and np.all(d["fault"][:-1] == 0)
    assert d["wire_errors"][0] == 0 and d["wire_errors"][-1] >= 8  # the stall, as it happened
    # the host flew into the stall and the bridge stopped the motors by itself; or a host
    # stall (a vCPU the hypervisor took) kept the emulator off its port for 8 replies'
    # 5 ms before its stall, the host tripped first and its amplifiers-off was taken
    emu = re.search(r"(\d+) ignored while stalled, (\d+) watchdog stops; longest loop gap "
                    r"([\d.]+) ms", out_d[0])
    assert emu is not None, out_d[0]
    ignored, stops, gap_ms = int(emu[1]), int(emu[2]), float(emu[3])
    if ignored:
        assert stops == 1, out_d[0]
    else:
        assert stops == 0 and gap_ms >= 8 * 5.0, out_d[0]
    assert "amplifiers off at exit" in out_d[0]
