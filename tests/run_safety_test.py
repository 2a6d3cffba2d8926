"""The run path's safety on every exit: the reference within limits on every tick, the
record never wiped by a failed start, never ending in a partial line, synced to disk, and
truthful about a failed read or an unacknowledged write.

Loop cases use the fakes of ``loop_fakes`` (deterministic); the CLI cases run ``aero-rt
run`` (in-process where a system call is replaced, else as a real subprocess).
"""

from __future__ import annotations

import errno
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aero_rt.drivers.errors import DriverTimeout
from loop_fakes import ConstantProfile, FakeBank, FakeClock, FakeDriver
from timing_bounds import SHARED_MACHINE_CONFIG, assert_grid_exact

import aero_rt.runtime.recorder as recorder_mod
from aero_rt.cli import main
from aero_rt.model.config import SafetyConfig
from aero_rt.runtime.faults import FAULT_DRIVER, FAULT_PITCH_LIMIT, FAULT_RECORD
from aero_rt.runtime.loop import ControlLoop, driver_context
from aero_rt.runtime.profiles import make_profile
from aero_rt.runtime.record import RECORD_DTYPE
from aero_rt.runtime.recorder import CsvRecorder, read_record
from aero_rt.runtime.safety import Supervisor

DEG = math.radians(1.0)


def make_loop(driver: FakeDriver, *, duration_s: float = 1.0, rampdown_s: float = 0.0,
              bank: FakeBank | None = None, profile: Any = None,
              **kw: Any) -> tuple[ControlLoop, FakeBank]:
    bank = bank or FakeBank()
    sup = Supervisor(SafetyConfig(rampdown_s=rampdown_s), max_miss_s=0.1)
    loop = ControlLoop(driver.open(), bank, profile or ConstantProfile(), sup, period_s=0.02,
                       duration_s=duration_s, clock=FakeClock(), freeze_gc=False, **kw)
    return loop, bank


# --------------------------------------------------------------------------- reference


def test_a_step_that_the_profile_would_carry_past_the_limit_is_refused() -> None:
    # at -25 deg (first 5 s of the paper profile) a +50 deg step is 25 deg now,
    # but 75 deg once the profile goes to +25 deg
    loop, _ = make_loop(FakeDriver(), profile=make_profile("paper"))
    rep = loop.handle_command({"cmd": "reference", "mode": "step", "theta_deg": 50.0,
                               "psi_deg": None})
    assert rep["ok"] is False
    assert "reaches 75.0 deg: expected within +-56.0 deg" in rep["error"]
    ok = loop.handle_command({"cmd": "reference", "mode": "step", "theta_deg": 20.0,
                              "psi_deg": None})
    assert ok["ok"] is True and ok["theta_ref_deg"] == pytest.approx(-5.0)


class _RunawayProfile:
    """A profile that does not declare its range and goes to 70 deg after 0.2 s."""

    def at(self, t_s: float) -> tuple[float, float]:
        return (70.0 * DEG if t_s >= 0.2 else 10.0 * DEG), 0.0


def test_the_composed_yaw_reference_is_bounded_like_a_single_request() -> None:
    # twelve steps of 3600 deg, each one a valid request: the first is accepted (the yaw
    # reference 3600 deg, ten turns), every further one refused with the reason
    loop, _ = make_loop(FakeDriver(), profile=ConstantProfile())
    replies = [loop.handle_command({"cmd": "reference", "mode": "step", "theta_deg": None,
                                    "psi_deg": 3600.0}) for _ in range(12)]
    assert replies[0]["ok"] is True and replies[0]["psi_ref_deg"] == pytest.approx(3600.0)
    assert [r["ok"] for r in replies[1:]] == [False] * 11
    assert "yaw offset by +7200.0 deg" in replies[1]["error"]
    assert "expected within +-3600 deg" in replies[1]["error"]
    assert loop.reference.at(1.0)[1] == pytest.approx(math.radians(3600.0))
    # a set beyond it is refused too; a step back is accepted
    rep = loop.handle_command({"cmd": "reference", "mode": "set", "theta_deg": None,
                               "psi_deg": -3601.0})
    assert rep["ok"] is False and "yaw set to -3601.0 deg" in rep["error"]
    rep = loop.handle_command({"cmd": "reference", "mode": "step", "theta_deg": None,
                               "psi_deg": -3600.0})
    assert rep["ok"] is True and rep["psi_ref_deg"] == pytest.approx(0.0)


def test_rates_below_10_hz_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    for rate in ("5", "9.99", "1"):
        assert main(["run", "--lockstep", "--rate-hz", rate]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--rate-hz {rate}: expected a rate from 10 to 1000 Hz" in err[0]


def test_the_reference_reaching_the_controller_is_clamped_on_every_tick() -> None:
    loop, bank = make_loop(FakeDriver(), profile=_RunawayProfile())
    res = loop.run()
    refs = np.array([r[0] for r in bank.refs])
    assert refs.max() == pytest.approx(58.0 * DEG)  # never past the soft limit
    assert res.ref_clamped == 40 and res.clean  # ticks 10..49, reported
    assert np.all(res.records["theta_ref"] <= 58.0 * DEG + 1e-12)


# --------------------------------------------------------------------------- failed read


@pytest.mark.parametrize("lockstep", [False, True])
def test_the_row_of_a_failed_read_keeps_the_time_and_records_no_angle(lockstep: bool) -> None:
    def on_read(n: int) -> None:
        if n == 8:  # the start-up read is n = 0: this is tick 7
            raise DriverTimeout("no answer from the device within 5 ms")

    loop, _ = make_loop(FakeDriver(on_read=on_read, lockstep=lockstep))
    res = loop.run()
    last = res.records[-1]
    assert res.fault & FAULT_DRIVER and last["fault"] & FAULT_DRIVER
    assert len(res.records) == 8
    assert last["t_s"] == pytest.approx(7 * 0.02)  # not 0
    assert math.isnan(last["theta"]) and math.isnan(last["psi"])  # not a level AERO
    assert last["theta_ref"] == pytest.approx(res.records[-2]["theta_ref"])
    assert last["v_pitch"] == 0.0
    assert res.run_ticks == 7  # the summary's tracking figures leave the NaN row out


# --------------------------------------------------------------------------- unacknowledged write


class _LossyWrites(FakeDriver):
    """A device whose 5th and 6th writes get no acknowledgement."""

    def _write(self, v_pitch: float, v_yaw: float) -> None:
        super()._write(v_pitch, v_yaw)
        self.write_confirmed = len(self.writes) not in (6, 7)  # (the first is activate's)


def test_an_unacknowledged_write_is_recorded_as_unknown_not_as_applied() -> None:
    loop, _ = make_loop(_LossyWrites(), duration_s=0.2, rampdown_s=0.06,
                        bank=FakeBank((12.0, -3.0)))
    res = loop.run()
    v = res.records["v_pitch"]
    assert np.isnan(v[4]) and np.isnan(v[5]) and np.isnan(res.records["v_yaw"][4])
    assert np.all(v[:4] == 12.0) and np.all(v[6:10] == 12.0)
    assert np.allclose(v[10:], [12.0, 8.0, 4.0, 0.0])  # the ramp starts from what was sent


class _FailedTransactions(FakeDriver):
    """A device that counted five failed transactions (a lossy wire's)."""

    @property
    def wire_errors(self) -> int:
        return 5


def test_a_run_with_unknown_voltages_or_failed_transactions_says_so_last() -> None:
    from aero_rt.commands.run import wire_warning

    driver = _LossyWrites()
    loop, _ = make_loop(driver, duration_s=0.2, rampdown_s=0.06, bank=FakeBank((12.0, -3.0)))
    res = loop.run()
    assert res.clean
    assert wire_warning(driver, res) == ("2 of 14 voltages unknown (writes the device did not "
                                         "confirm)")
    wire = _FailedTransactions()
    assert wire_warning(wire, res).startswith("5 failed transactions, 2 of 14 voltages")
    clean_driver = FakeDriver()
    loop, _ = make_loop(clean_driver, duration_s=0.2)
    assert wire_warning(clean_driver, loop.run()) == ""


@pytest.mark.realtime
def test_qflex2_write_without_a_reply_is_unconfirmed() -> None:
    from aero_rt.drivers.emulator import AeroNodes, BridgeEmulator, PtyEmulator
    from aero_rt.drivers.sim import SimDriver
    from emulated import serial_driver

    emu = PtyEmulator(BridgeEmulator(AeroNodes(SimDriver(None, realtime=True)))).start()
    try:
        # a reply budget a loaded machine's emulator thread keeps (emulated.REPLY_S): the
        # tick's 5 ms left a reply late by load unconfirmed
        with serial_driver(emu.path) as drv:
            drv.activate()
            drv.read()
            drv.write(6.0, 0.0)
            assert drv.write_confirmed
            emu.bridge.faults.drop_rate = 1.0
            drv.write(6.0, 0.0)
            assert not drv.write_confirmed
            emu.bridge.faults.drop_rate = 0.0
            time.sleep(0.02)
            drv.read()
            drv.write(6.0, 0.0)
            assert drv.write_confirmed
    finally:
        emu.stop()


# --------------------------------------------------------------------------- ramp-down, status


def test_pitch_limit_holds_during_the_ramp_down() -> None:
    # the duration ends at tick 10; during the ramp the pitch climbs past +58 deg
    def theta(n: int) -> float:
        return 59.0 * DEG if n >= 13 else 10.0 * DEG

    loop, _ = make_loop(FakeDriver(theta_fn=theta), duration_s=0.2, rampdown_s=0.5,
                        bank=FakeBank((20.0, 0.0)))
    res = loop.run()
    assert not res.clean and res.fault == FAULT_PITCH_LIMIT, res.reason
    assert len(res.records) == 13 and res.records["v_pitch"][-1] == 0.0


def test_a_status_line_that_fails_does_not_stop_the_run() -> None:
    calls = []

    def status(loop: ControlLoop) -> None:
        calls.append(loop.n)
        raise OSError(errno.EIO, "Input/output error")  # the terminal hung up

    loop, _ = make_loop(FakeDriver(), status=status, status_every_s=0.1)
    res = loop.run()
    assert res.clean and len(calls) == 1, res.reason


# --------------------------------------------------------------------------- full disk


class _Disk:
    """``os.write`` on a disk with ``room`` bytes left: a short write, then ENOSPC."""

    def __init__(self, room: int) -> None:
        self.room = room
        self.real = os.write

    def write(self, fd: int, data: Any) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self.real(fd, bytes(data[: self.room]))
        self.room -= n
        return n


def _check_whole(path: Path) -> np.ndarray:
    text = path.read_bytes()
    assert text.endswith(b"\n")  # no partial line
    rec = read_record(path)
    assert len(rec) == text.count(b"\n") - 1  # every line is a readable row
    return rec


def test_a_full_disk_mid_run_stops_in_order_with_every_written_row_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    disk = _Disk(20_000)
    monkeypatch.setattr(recorder_mod.os, "write", disk.write)
    path = tmp_path / "rec.csv"
    with CsvRecorder(path, fsync_every_s=0.0) as rec:
        loop, _ = make_loop(FakeDriver(), duration_s=10.0, rampdown_s=0.1, recorder=rec,
                            bank=FakeBank((10.0, 0.0)))
        res = loop.run()
    back = _check_whole(path)
    assert 0 < len(back) == rec.rows < len(res.records)
    assert np.array_equal(back["tick"], np.arange(len(back)))
    assert "No space left on device" in rec.error
    # a trip, in order: a ramp-down from the tick after the failed write, then 0 V
    assert not res.clean and res.fault == FAULT_RECORD
    assert "record: " in res.reason and "No space left on device" in res.reason
    assert np.allclose(res.records["v_pitch"][-6:], [10.0, 8.0, 6.0, 4.0, 2.0, 0.0])
    assert res.records["fault"][-1] == 0  # the ramp's rows: the trip is in the result


def test_the_run_summary_counts_the_rows_the_file_holds(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    disk = _Disk(30_000)
    monkeypatch.setattr(recorder_mod.os, "write", disk.write)
    path = tmp_path / "run.csv"
    code = main(["run", "--lockstep", "--no-telemetry", "--duration", "10", "--record",
                 str(path), "--quiet"])
    out = capsys.readouterr().out
    back = _check_whole(path)
    assert code == 1 and "TRIPPED: record: " in out
    assert f"run: record {path} ({len(back)} rows; write failed after {len(back)} rows " \
           "(No space left on device)" in out


# --------------------------------------------------------------------------- fsync


@pytest.mark.realtime
def test_the_record_is_fsynced_by_a_child_process_and_at_close(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The periodic fsync runs in a child process: the writer's process calls fsync only at
    close, and holds no Python thread for it (one could hold the loop off the GIL)."""
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append(threading.current_thread().name)
        real(fd)

    monkeypatch.setattr(recorder_mod.os, "fsync", fsync)
    rows = np.zeros(50, dtype=RECORD_DTYPE)
    threads = threading.active_count()
    rec = CsvRecorder(tmp_path / "r.csv", fsync_every_s=0.05)
    for _ in range(4):
        rec.write_rows(rows)
        assert threading.active_count() == threads  # no thread of its own
        time.sleep(0.1)
    assert synced == []  # the writer never waits for the disk
    rec.close()
    assert rec.fsyncs >= 3, rec.fsyncs  # the child's, every 50 ms over 0.4 s, and close's
    assert synced == ["MainThread"]  # once more at close
    assert rec.error == ""
    assert len(read_record(tmp_path / "r.csv")) == 200


def test_a_failed_fsync_in_the_child_is_found_at_the_next_write(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The fsync child says ``error ...`` and ends: the next write_rows finds it, writes
    nothing more, and the error names it."""
    monkeypatch.setattr(recorder_mod, "SYNCER", 'print("error Input/output error", flush=True)')
    rows = np.zeros(10, dtype=RECORD_DTYPE)
    rec = CsvRecorder(tmp_path / "r.csv", fsync_every_s=0.05)
    rec.write_rows(rows)
    deadline = time.monotonic() + 5.0
    while not rec.error and time.monotonic() < deadline:
        time.sleep(0.05)
        rec.write_rows(rows)
    written = rec.rows
    rec.write_rows(rows)
    rec.close()
    assert rec.error == "fsync failed (Input/output error)"
    assert rec.rows == written and len(read_record(tmp_path / "r.csv")) == written


# --------------------------------------------------------------------------- failed start


def _aero(cache: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, XDG_CACHE_HOME=str(cache))
    return subprocess.run([sys.executable, "-m", "aero_rt", "run", *args], capture_output=True,
                          text=True, timeout=120, env=env)


def test_a_failed_start_leaves_the_previous_record_alone(tmp_path: Path,
                                                        bank_cache: Path) -> None:
    path = tmp_path / "trip.csv"
    path.write_text("the record of the last trip\n")
    # the device cannot be opened
    out = _aero(bank_cache, "--driver", "qflex2-serial:///dev/does-not-exist", "--disturb",
                "none", "--no-telemetry", "--record", str(path))
    assert out.returncode == 2 and "cannot open" in out.stderr, out.stderr
    assert path.read_text() == "the record of the last trip\n"
    # the telemetry port is taken
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = _aero(bank_cache, "--lockstep", "--pub", f"tcp://127.0.0.1:{port}", "--record",
                    str(path))
    assert out.returncode == 2, out.stderr
    assert path.read_text() == "the record of the last trip\n"
    # a run that starts does write it
    out = _aero(bank_cache, "--lockstep", "--no-telemetry", "--duration", "1", "--record",
                str(path))
    assert out.returncode == 0 and len(read_record(path)) == 51 + 25




def test_a_disk_full_at_start_is_a_one_line_error(bank_cache: Path) -> None:
    out = _aero(bank_cache, "--lockstep", "--no-telemetry", "--record", "/dev/full")
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip() == ("aero-rt run: error: --record /dev/full: write failed after "
                                  "0 rows (No space left on device)")


def test_the_soft_limit_cannot_be_configured_past_the_physical_travel() -> None:
    from aero_rt.model.config import ConfigError, parse_config

    # past the end stops: the key's own bound
    with pytest.raises(ConfigError, match=r"config key 'safety.pitch_soft_limit_deg': expected "
                       r"a number > 0 and < 60, got 90.0"):
        parse_config("[safety]\npitch_soft_limit_deg = 90\n")
    # within the end stops but past a configured (shorter) travel: the cross-check
    with pytest.raises(ConfigError, match=r"config key 'safety.pitch_soft_limit_deg': expected "
                       r"less than safety.pitch_travel_deg = 50.0 deg \(the physical travel\), "
                       r"got 55.0"):
        parse_config("[safety]\npitch_soft_limit_deg = 55\npitch_travel_deg = 50\n")


@pytest.mark.realtime
def test_a_closed_stdout_does_not_end_or_fail_the_run(tmp_path: Path, bank_cache: Path) -> None:
    """`aero-rt run | head -1`: the reader goes away while the AERO flies. The interpreter
    ignores SIGPIPE; the failed writes are dropped and the run ends as it would have."""
    path = tmp_path / "pipe.csv"
    env = dict(os.environ, XDG_CACHE_HOME=str(bank_cache))
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--duration", "2", "--no-telemetry",
         "--rt", "none", "--disturb", "none", "--record", str(path),
         "--config", SHARED_MACHINE_CONFIG],  # a host stall must not trip it
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        assert proc.stdout.readline().startswith("run: ")
        proc.stdout.close()  # the start-up lines are flushed just before the loop starts
        err = proc.stderr.read()
        assert proc.wait(timeout=60) == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err and "Broken pipe" not in err, err
    rec = read_record(path)
    assert assert_grid_exact(rec) >= 100 + 26  # the whole run, then the ramp, all recorded
    ramp = rec["v_pitch"][-26:]
    # the controller faded out to 0 V within a linearly shrinking envelope
    assert np.all(np.abs(ramp) <= 24.0 * np.arange(25, -1, -1) / 25 + 1e-9) and ramp[-1] == 0.0


def test_a_stop_command_is_an_operator_stop_and_its_rows_say_so() -> None:
    from aero_rt.runtime.faults import STOP_COMMAND

    class Control:
        loop: ControlLoop | None = None
        n = 0

        def poll(self) -> int:
            self.n += 1
            if self.n == 10 and self.loop is not None:
                self.loop.handle_command({"cmd": "stop"})
            return 0

    ctl = Control()
    loop, _ = make_loop(FakeDriver(), duration_s=5.0, rampdown_s=0.1,
                        control=lambda _handler: ctl, bank=FakeBank((10.0, 0.0)))
    ctl.loop = loop
    res = loop.run()
    assert res.clean and res.operator_stop and res.exit_code == 0 and res.fault == 0
    assert res.reason == "stop command"
    f = res.records["fault"]
    assert np.all(f[:10] == 0) and np.all(f[10:] == STOP_COMMAND) and len(f) == 16


def test_a_stop_during_a_saturated_climb_fades_out_without_tripping() -> None:
    """The paper profile's pitch steps climb at 24 V; an orderly stop during a climb
    fades the controller out (its output scaled to 0 V over the ramp) instead of holding
    the climb's voltage, which carried the nose past the 58 deg soft limit (59.2 deg,
    measured with a stop 10.2 s into ``aero-rt run --lockstep``)."""
    from aero_rt.controllers.bank import SwitchedBank
    from aero_rt.controllers.design import design_bank
    from aero_rt.drivers.sim import SimDriver

    from aero_rt.model.config import load_config
    from aero_rt.runtime.loop import build_loop
    from aero_rt.runtime.profiles import paper_profile

    cfg = load_config()
    data = design_bank(cfg)
    worst = 0.0
    class Stop:  # the control server: asks for a stop after ``at`` ticks
        def __init__(self, handler: Any, at: int) -> None:
            self.handler, self.at, self.n = handler, at, 0

        def poll(self) -> int:
            self.n += 1
            if self.n == self.at:
                self.handler({"cmd": "stop"})
            return 0

    for stop_tick in range(250, 290, 4):  # across the 5 s climb from -25 to +25 deg
        with SimDriver.from_context(driver_context(cfg), realtime=False) as drv:
            loop = build_loop(cfg, drv, SwitchedBank.from_data(data, cfg.bank, 0.02),
                              paper_profile(), duration_s=20.0, freeze_gc=False,
                              control=lambda handler, at=stop_tick: Stop(handler, at))
            res = loop.run()
        assert res.clean and res.operator_stop, (stop_tick, res.reason)
        worst = max(worst, float(np.max(res.records["theta"])))
    assert math.degrees(worst) < 58.0


def test_a_ramp_down_that_drives_the_aero_onto_its_resting_stop_ends_there() -> None:
    # the stop comes while the controller pushes nose-down at -20 V (a step down); the ramp
    # from -20 V drives the AERO past -58 deg onto its stop at tick 14: 0 V at once, an
    # orderly end (not a trip), the rest of the ramp skipped; it falls 10 deg a tick, a
    # speed the AERO can reach
    def theta(n: int) -> float:
        return -60.0 * DEG if n >= 15 else (-50.0 if n == 14 else -40.0) * DEG

    loop, _ = make_loop(FakeDriver(theta_fn=theta), duration_s=0.2, rampdown_s=0.5,
                        bank=FakeBank((-20.0, 0.0)))
    res = loop.run()
    assert res.clean and res.fault == 0, res.reason
    v = res.records["v_pitch"]
    assert len(v) == 15 and v[-1] == 0.0 and np.allclose(v[10:14], -20.0 * (1 - np.arange(4) / 25))
