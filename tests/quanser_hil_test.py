"""quanser-hil:// against a fake of the small part of Quanser's HIL API it uses.

No Quanser SDK or board exists here, so ``FakeHIL`` stands in for
``quanser.hardware.HIL``: the method names and argument layout are those of the public
call pattern (hardware notes: ``open(board, id)``, ``read_encoder(channels, n, buffer)``,
``write_analog``, ``write_digital``, ``write_other``, ``set_encoder_counts``,
``watchdog_set_*_expiration_state``, ``watchdog_start/reload/is_expired/clear/stop``,
``close``). It checks each call's shape like the SDK does (channel arrays, counts, buffer
types and sizes), records every call, and keeps the outputs' state so that the tests can
assert what the board is left in. It is installed as the module ``quanser.hardware``.

For ``clock=hardware`` it also has the hardware-timed reader of Quanser's Python classes
(``task_create_encoder_reader(samples_in_buffer, channels, n)``, ``task_start(task,
Clock.HARDWARE_CLOCK_0, frequency, HIL.INFINITE)``, ``task_read_encoder(task, n, buffer)``,
which blocks until the board has taken the next sample, ``task_stop``, ``task_delete``) on
a simulated board clock: sample ``j`` is taken at ``start + (j + 1) / frequency * (1 +
ppm 1e-6)`` of the host's monotonic clock (``FakeHIL.clock_ppm``, the crystal's error); a
read more than the buffer behind fails (overflow); test hooks stop the clock for a while
(``FakeHIL.clock_stall``) or make reads return no sample (``FakeHIL.stale_after``), and
``FakeHIL.timed_watchdog`` makes the watchdog expire by itself when not reloaded within
its timeout. The simulated clock and the fake are all that is verified here, not a board.
"""

from __future__ import annotations

import math
import sys
import time
import types
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest
from aero_rt.drivers.errors import DeviceMissing, DriverError
from aero_rt.drivers.quanser_hil import BOARD_LOCKED, QuanserHILDriver
from aero_rt.drivers.registry import open_driver


class HILError(Exception):
    """As the SDK's: an ``error_code`` and ``get_error_message()``."""

    def __init__(self, error_code: int, message: str = "") -> None:
        super().__init__(message or f"HIL error {error_code}")
        self.error_code = error_code
        self._message = message or f"HIL error {error_code}"

    def get_error_message(self) -> str:
        return self._message


class Clock:
    """As the SDK's ``quanser.hardware.Clock`` (the one member used)."""

    HARDWARE_CLOCK_0 = 0


class FakeHIL:
    """A QFLEX 2 USB board as seen through the HIL API (one instance per ``HIL()``)."""

    instances: ClassVar[list[FakeHIL]] = []
    locked = False
    fail: ClassVar[dict[str, HILError]] = {}
    INFINITE = -1
    # -- the simulated board clock (clock=hardware)
    clock_ppm = 0.0
    clock_stall: ClassVar[tuple[int, float] | None] = None  # (after sample j, for s)
    stale_after: ClassVar[int | None] = None  # reads after this many samples bring none
    timed_watchdog = False

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.is_open = False
        self.encoders = {0: 0, 1: 0, 2: 0, 3: 0}
        self.analog_out = {0: math.nan, 1: math.nan}
        self.digital_out = {0: -1, 1: -1}
        self.other_out = {11000: math.nan, 11001: math.nan, 11002: math.nan}
        self.currents = (0.25, -0.5)
        self.tach = (2048.0, -4096.0)
        self.expiry: dict[str, dict[int, float]] = {"analog": {}, "digital": {}, "other": {}}
        self.watchdog = "stopped"  # stopped | running | expired
        self.watchdog_timeout = 0.0
        self.last_reload = 0.0
        self.expiries = 0
        self.tasks: dict[int, dict[str, Any]] = {}
        FakeHIL.instances.append(self)

    # -- helpers
    def _log(self, name: str, *args: Any) -> None:
        self.calls.append((name, tuple(np.array(a).copy() if isinstance(a, np.ndarray) else a
                                       for a in args)))
        if name in FakeHIL.fail:
            raise FakeHIL.fail[name]

    def _check(self, channels: Any, n: Any, buffer: Any, dtype: Any) -> None:
        assert self.is_open, "call on a closed board"
        assert isinstance(channels, np.ndarray) and channels.dtype == np.uint32, channels
        assert isinstance(n, int) and n == len(channels), (n, channels)
        assert isinstance(buffer, np.ndarray) and buffer.dtype == dtype, buffer
        assert len(buffer) >= n

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    # -- API
    def open(self, card_type: str, card_identifier: str) -> None:
        self._log("open", card_type, card_identifier)
        if FakeHIL.locked:
            raise HILError(-BOARD_LOCKED, "The board is already open")
        self.is_open = True

    def close(self) -> None:
        self._log("close")
        self.is_open = False

    def set_encoder_counts(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("set_encoder_counts", channels, n, buffer)
        self._check(channels, n, buffer, np.int32)
        for c, v in zip(channels, buffer, strict=False):
            self.encoders[int(c)] = int(v)

    def read_encoder(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("read_encoder", channels, n)
        self._check(channels, n, buffer, np.int32)
        for i, c in enumerate(channels):
            buffer[i] = self.encoders[int(c)]

    def read_analog(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("read_analog", channels, n)
        self._check(channels, n, buffer, np.float64)
        for i, c in enumerate(channels):
            buffer[i] = self.currents[int(c)]

    def read_other(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("read_other", channels, n)
        self._check(channels, n, buffer, np.float64)
        for i, c in enumerate(channels):
            buffer[i] = self.tach[int(c) - 14002]

    def _expired_write(self) -> None:
        if self.watchdog == "expired":
            raise HILError(-1074, "The watchdog has expired")

    def write_analog(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("write_analog", channels, n, buffer)
        self._check(channels, n, buffer, np.float64)
        self._expired_write()
        for c, v in zip(channels, buffer, strict=False):
            self.analog_out[int(c)] = float(v)

    def write_digital(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("write_digital", channels, n, buffer)
        self._check(channels, n, buffer, np.int8)
        self._expired_write()
        for c, v in zip(channels, buffer, strict=False):
            self.digital_out[int(c)] = int(v)

    def write_other(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("write_other", channels, n, buffer)
        self._check(channels, n, buffer, np.float64)
        self._expired_write()
        for c, v in zip(channels, buffer, strict=False):
            self.other_out[int(c)] = float(v)

    def watchdog_set_analog_expiration_state(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("watchdog_set_analog_expiration_state", channels, n, buffer)
        self._check(channels, n, buffer, np.float64)
        self.expiry["analog"].update({int(c): float(v) for c, v in zip(channels, buffer,
                                                                       strict=False)})

    def watchdog_set_digital_expiration_state(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("watchdog_set_digital_expiration_state", channels, n, buffer)
        self._check(channels, n, buffer, np.int32)
        self.expiry["digital"].update({int(c): float(v) for c, v in zip(channels, buffer,
                                                                        strict=False)})

    def watchdog_set_other_expiration_state(self, channels: Any, n: int, buffer: Any) -> None:
        self._log("watchdog_set_other_expiration_state", channels, n, buffer)
        self._check(channels, n, buffer, np.float64)
        self.expiry["other"].update({int(c): float(v) for c, v in zip(channels, buffer,
                                                                      strict=False)})

    def watchdog_start(self, timeout: float) -> None:
        self._log("watchdog_start", timeout)
        assert self.watchdog == "stopped", f"watchdog_start while {self.watchdog}"
        self.watchdog = "running"
        self.watchdog_timeout = float(timeout)
        self.last_reload = time.monotonic()

    def watchdog_reload(self) -> bool:
        self._log("watchdog_reload")
        now = time.monotonic()
        if (FakeHIL.timed_watchdog and self.watchdog == "running"
                and now - self.last_reload > self.watchdog_timeout):
            self.expire()  # the board's own timer ran out before this reload
        self.last_reload = now
        return self.watchdog == "running"

    # -- the hardware-timed reader
    def task_create_encoder_reader(self, samples_in_buffer: int, channels: Any,
                                   num_channels: int) -> int:
        self._log("task_create_encoder_reader", samples_in_buffer, channels, num_channels)
        assert self.is_open, "call on a closed board"
        assert isinstance(samples_in_buffer, int) and samples_in_buffer >= 1
        assert isinstance(channels, np.ndarray) and channels.dtype == np.uint32
        assert num_channels == len(channels)
        handle = len(self.tasks) + 1
        self.tasks[handle] = {"buffer": samples_in_buffer, "channels": channels.copy(),
                              "state": "created", "read": 0}
        return handle

    def task_start(self, task: int, clock: int, frequency: float, num_samples: int) -> None:
        self._log("task_start", task, clock, frequency, num_samples)
        t = self.tasks[task]
        assert t["state"] == "created", f"task_start while {t['state']}"
        assert clock == Clock.HARDWARE_CLOCK_0 and num_samples == FakeHIL.INFINITE
        t.update(state="running", start=time.monotonic(),
                 period=(1.0 + FakeHIL.clock_ppm * 1e-6) / float(frequency))

    def _sample_time(self, t: dict[str, Any], j: int) -> float:
        """When the board takes sample ``j`` (0-based), host monotonic s."""
        at = t["start"] + (j + 1) * t["period"]
        stall = FakeHIL.clock_stall
        return at + stall[1] if stall is not None and j > stall[0] else at

    def task_read_encoder(self, task: int, num_samples: int, buffer: Any) -> int:
        self._log("task_read_encoder", task, num_samples)
        t = self.tasks[task]
        assert t["state"] == "running", f"task_read_encoder while {t['state']}"
        assert num_samples == 1 and isinstance(buffer, np.ndarray) and buffer.dtype == np.int32
        j = t["read"]
        if FakeHIL.stale_after is not None and j >= FakeHIL.stale_after:
            time.sleep(t["period"])
            return 0  # no new sample
        due = self._sample_time(t, j)
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)  # blocks until the board takes it
        elif self._sample_time(t, j + t["buffer"]) <= now:  # the buffer filled up
            raise HILError(-1, "The task buffer overflowed")
        for i, c in enumerate(t["channels"]):
            buffer[i] = self.encoders[int(c)]
        t["read"] = j + 1
        return 1

    def task_stop(self, task: int) -> None:
        self._log("task_stop", task)
        self.tasks[task]["state"] = "stopped"

    def task_delete(self, task: int) -> None:
        self._log("task_delete", task)
        assert self.tasks[task]["state"] != "running", "task_delete of a running task"
        self.tasks[task]["state"] = "deleted"

    def watchdog_is_expired(self) -> bool:
        self._log("watchdog_is_expired")
        return self.watchdog == "expired"

    def watchdog_clear(self) -> None:
        self._log("watchdog_clear")
        self.watchdog = "stopped"

    def watchdog_stop(self) -> None:
        self._log("watchdog_stop")
        if self.watchdog == "running":
            self.watchdog = "stopped"

    # -- test hook: what the board does when the watchdog runs out
    def expire(self) -> None:
        self.expiries += 1
        self.watchdog = "expired"
        self.analog_out.update(self.expiry["analog"])
        self.digital_out.update({c: int(v) for c, v in self.expiry["digital"].items()})
        self.other_out.update(self.expiry["other"])


@pytest.fixture
def sdk(monkeypatch: pytest.MonkeyPatch) -> Iterator[type[FakeHIL]]:
    """Install the fake as ``quanser.hardware`` for the duration of a test."""
    hardware = types.ModuleType("quanser.hardware")
    hardware.HIL = FakeHIL  # type: ignore[attr-defined]
    hardware.HILError = HILError  # type: ignore[attr-defined]
    hardware.Clock = Clock  # type: ignore[attr-defined]
    quanser = types.ModuleType("quanser")
    quanser.hardware = hardware  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "quanser", quanser)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hardware)
    FakeHIL.instances = []
    FakeHIL.locked = False
    FakeHIL.fail = {}
    FakeHIL.clock_ppm = 0.0
    FakeHIL.clock_stall = None
    FakeHIL.stale_after = None
    FakeHIL.timed_watchdog = False
    yield FakeHIL


def board() -> FakeHIL:
    assert len(FakeHIL.instances) == 1
    return FakeHIL.instances[0]


def assert_safe(card: FakeHIL) -> None:
    """0 V, amplifiers off, watchdog stopped, board closed."""
    assert card.analog_out == {0: 0.0, 1: 0.0}
    assert card.digital_out == {0: 0, 1: 0}
    assert card.watchdog != "running"
    assert not card.is_open
    assert card.names()[-1] == "close"


# --------------------------------------------------------------------------- tests


def test_sdk_missing_says_so_and_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "quanser", None)
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    drv = open_driver("quanser-hil://0")
    with pytest.raises(DeviceMissing, match=r"not installed.*quanser-sdk"):
        drv.open()


def test_sdk_is_imported_only_when_opened(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "quanser", None)
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    drv = open_driver("quanser-hil://0?board=quanser_aero2_usb")  # builds without the SDK
    assert drv.describe() == "quanser-hil://0?board=quanser_aero2_usb"


def test_board_selectable_and_target_is_board_id(sdk: type[FakeHIL]) -> None:
    with open_driver("quanser-hil://0?board=quanser_aero2_usb"):
        pass
    assert board().calls[0] == ("open", ("quanser_aero2_usb", "0"))
    FakeHIL.instances = []
    with open_driver("quanser-hil://0@tcpip://localhost:18950"):
        pass
    assert board().calls[0] == ("open", ("quanser_aero_usb", "0@tcpip://localhost:18950"))


@pytest.mark.parametrize("url, match", [
    ("quanser-hil://0?board=quanser_qube", r"option board: expected one of quanser_aero_usb"),
    ("quanser-hil://0?watchdog_s=0", r"option watchdog_s: expected a number > 0.02 and <= 0.5"),
    ("quanser-hil://0?pitch_cpr=abc", r"option pitch_cpr: expected an integer >= 64 and <= 1677"),
    ("quanser-hil://0?pitch_sign=2", r"option pitch_sign: expected 1 or -1"),
    ("quanser-hil://0?speed=3", r"unknown option 'speed'"),
])
def test_bad_url_options_one_line(url: str, match: str) -> None:
    with pytest.raises(DriverError, match=match) as info:
        open_driver(url)
    assert "\n" not in str(info.value)


def test_board_locked_1073_reported_with_fix(sdk: type[FakeHIL]) -> None:
    FakeHIL.locked = True
    drv = open_driver("quanser-hil://0")
    with pytest.raises(DeviceMissing, match=r"already open \(HIL error 1073\).*/dev/shm"):
        drv.open()


def test_open_sequence(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0?watchdog_s=0.05")
    drv.open()
    card = board()
    assert card.names() == [
        "open", "set_encoder_counts", "write_analog", "write_digital", "write_other",
        "watchdog_set_analog_expiration_state", "watchdog_set_digital_expiration_state",
        "watchdog_set_other_expiration_state",
    ]
    # pitch preset so the rest angle (-60 deg) reads back: 2048 counts/rev -> -341
    assert list(card.calls[1][1][2]) == [0, 0, round(-60 / 360 * 2048), 0]
    assert card.analog_out == {0: 0.0, 1: 0.0}
    assert card.digital_out == {0: 0, 1: 0}
    assert card.other_out == {11000: 1.0, 11001: 0.0, 11002: 0.0}  # red: stopped
    assert card.expiry == {"analog": {0: 0.0, 1: 0.0}, "digital": {0: 0.0, 1: 0.0},
                           "other": {11000: 0.0, 11001: 0.0, 11002: 1.0}}  # 0 V, off, blue
    assert card.watchdog == "stopped"  # armed only while the amplifiers are on
    m = drv.read()
    assert m.theta == pytest.approx(math.radians(-60.0), abs=2 * math.pi / 2048)
    drv.close()
    assert_safe(card)


def test_each_tick_reloads_watchdog_then_reads_and_writes(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0?watchdog_s=0.05")
    with drv:
        card = board()
        drv.activate()
        assert card.watchdog == "running"
        assert ("watchdog_start", (0.05,)) in card.calls
        assert card.digital_out == {0: 1, 1: 1}
        assert card.other_out == {11000: 0.0, 11001: 1.0, 11002: 0.0}  # green: running
        for k in range(3):
            start = len(card.calls)
            card.encoders[3] = 4096 * (k + 1)  # yaw one turn per tick
            drv.read()
            drv.write(5.0, -30.0)
            assert card.names()[start:] == ["watchdog_reload", "read_encoder", "read_analog",
                                            "read_other", "write_analog"]
        assert list(card.calls[-1][1][2]) == [5.0, -24.0]  # clamped to the voltage limit
        m = drv.read()
        assert m.psi == pytest.approx(3 * 2 * math.pi)  # multi-turn, never wrapped
        assert m.current_pitch == 0.25 and m.current_yaw == -0.5
        assert m.theta_dot == pytest.approx(2 * math.pi)  # 2048 counts/s at 2048 counts/rev
        assert m.psi_dot == pytest.approx(-2 * math.pi)
    assert_safe(card)
    tail = card.names()[-5:]
    assert tail == ["write_analog", "write_digital", "write_other", "watchdog_stop", "close"]
    assert card.other_out[11000] == 1.0  # red on exit


def test_exit_through_exception_is_safe(sdk: type[FakeHIL]) -> None:
    with pytest.raises(RuntimeError, match="controller blew up"), \
            open_driver("quanser-hil://0") as drv:
        drv.activate()
        drv.read()
        drv.write(10.0, 3.0)
        raise RuntimeError("controller blew up")
    assert_safe(board())


def test_read_error_raises_driver_error_and_exit_stays_safe(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0")
    with drv:
        card = board()
        drv.activate()
        drv.write(6.0, 1.0)
        FakeHIL.fail = {"read_encoder": HILError(-43, "The device is not responding")}
        with pytest.raises(DriverError, match=r"read_encoder failed: The device is not "
                                              r"responding \(error 43\)"):
            drv.read()
        FakeHIL.fail = {}
    assert_safe(card)


def test_safe_path_goes_on_when_a_step_fails(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0")
    drv.open()
    card = board()
    drv.activate()
    FakeHIL.fail = {"write_analog": HILError(-43, "USB transfer failed")}
    drv.close()  # never raises
    FakeHIL.fail = {}
    assert isinstance(drv.last_error, DriverError)
    assert card.digital_out == {0: 0, 1: 0}  # amplifiers still switched off
    assert card.watchdog == "stopped" and not card.is_open


def test_watchdog_expiry_trips_and_board_holds_safe_state(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0")
    drv.open()
    card = board()
    drv.activate()
    drv.read()
    drv.write(8.0, 2.0)
    card.expire()  # the loop stalled past watchdog_s
    assert card.analog_out == {0: 0.0, 1: 0.0} and card.digital_out == {0: 0, 1: 0}
    assert card.other_out[11002] == 1.0  # blue
    with pytest.raises(DriverError, match="hardware watchdog expired"):
        drv.read()
    drv.close()
    assert isinstance(drv.last_error, DriverError)  # writes refused after expiry: kept
    assert not card.is_open and card.names()[-1] == "close"
    assert card.analog_out == {0: 0.0, 1: 0.0} and card.digital_out == {0: 0, 1: 0}


def test_reactivation_clears_an_expired_watchdog(sdk: type[FakeHIL]) -> None:
    drv = QuanserHILDriver("0")
    with drv:
        card = board()
        drv.activate()
        drv.deactivate()
        assert card.watchdog == "stopped"
        card.watchdog = "expired"
        drv.activate()
        names = card.names()
        i = len(names) - 1 - names[::-1].index("watchdog_clear")
        assert names[i - 1:i + 2] == ["watchdog_is_expired", "watchdog_clear", "write_analog"]
        assert card.watchdog == "running"
    assert_safe(card)


def test_yaw_counter_wrap_is_unwrapped(sdk: type[FakeHIL]) -> None:
    drv = QuanserHILDriver("0")
    with drv:
        card = board()
        top = (1 << 23) - 100
        card.encoders[3] = top
        first = drv.read().psi
        card.encoders[3] = -(1 << 23) + 100  # the 24-bit counter rolled over: +200 counts
        assert drv.read().psi - first == pytest.approx(200 * 2 * math.pi / 4096)


# --------------------------------------------------------------------------- clock=hardware


def _paced_loop(url: str, duration_s: float, period_s: float = 0.002,
                max_miss_s: float | None = None, **safety: Any) -> Any:
    """The real loop on ``url`` at ``period_s``, on the board's sample clock, with a fake
    bank (the subject is the timebase and the safety rules, not the controller)."""
    from aero_rt.drivers.base import DriverContext
    from loop_fakes import ConstantProfile, FakeBank

    from aero_rt.model.config import SafetyConfig
    from aero_rt.model.rig import Rig
    from aero_rt.runtime.loop import ControlLoop
    from aero_rt.runtime.safety import Supervisor

    rig = Rig(period_s=period_s, rest_pitch=0.0)
    drv = open_driver(url, DriverContext(rig))
    drv.open()
    clock = drv.sample_clock()
    assert clock is not None
    sup = Supervisor(SafetyConfig(rampdown_s=0.0, **safety),
                     max_miss_s=20 * period_s if max_miss_s is None else max_miss_s, rig=rig)
    loop = ControlLoop(drv, FakeBank(volts=(2.0, -1.0)), ConstantProfile(0.0), sup,
                       period_s=period_s, duration_s=duration_s, clock=clock)
    return loop, drv


def test_hardware_clock_option_creates_the_reader_and_closes_it(sdk: type[FakeHIL]) -> None:
    drv = open_driver("quanser-hil://0?clock=hardware", _context(0.002))
    assert drv.describe() == "quanser-hil://0?board=quanser_aero_usb&clock=hardware"
    drv.open()
    card = board()
    assert card.tasks[1]["buffer"] == 50 and list(card.tasks[1]["channels"]) == [2, 3]
    assert "task_start" not in card.names()  # started by the loop's start, not at open
    drv.close()
    names = card.names()
    assert names[-2:] == ["task_delete", "close"]
    assert open_driver("quanser-hil://0", _context(0.002)).sample_clock() is None


def _context(period_s: float) -> Any:
    from aero_rt.drivers.base import DriverContext

    from aero_rt.model.rig import Rig

    return DriverContext(Rig(period_s=period_s, rest_pitch=0.0))


def test_bad_clock_option_one_line() -> None:
    with pytest.raises(DriverError, match=r"option clock: expected one of host, hardware") as e:
        open_driver("quanser-hil://0?clock=gps")
    assert "\n" not in str(e.value)


@pytest.mark.realtime
def test_a_500_hz_run_wakes_on_the_boards_samples_with_the_loops_accounting(
        sdk: type[FakeHIL]) -> None:
    """1 s at 500 Hz on the board's clock, which runs 2000 ppm slow of the host's: the loop's
    period is the board's (not the host timer's), its time the board's grid, every tick
    reloads the watchdog and reads a sample of its own; a 3.5-period host stall at row 200
    skips the samples of the deadlines it passed, as on the host's timer."""
    from timing_bounds import assert_grid_exact

    FakeHIL.clock_ppm = 2000.0
    loop, drv = _paced_loop("quanser-hil://0?clock=hardware&theta0_deg=0", 1.0)
    real_read = drv.read
    reads = {"n": 0}

    def stalling_read() -> Any:
        reads["n"] += 1
        if reads["n"] == 202:  # read 1 is the start-up read: read 202 is row 200
            time.sleep(3.5 * 0.002)
        return real_read()

    drv.read = stalling_read
    with drv:
        res = loop.run()
        card = board()
    assert res.clean, res.reason
    rec = res.records
    assert_grid_exact(rec, deadlines=500)  # every sample ran or is counted skipped
    names = card.names()
    start = card.calls[names.index("task_start")][1]
    assert start[1:] == (Clock.HARDWARE_CLOCK_0, 500.0, FakeHIL.INFINITE)
    # the loop's time is the board's grid, and its period the board's: 2000 ppm above 2 ms
    assert np.allclose(rec["t_s"], rec["tick"] * 0.002)
    # the slope of the wake-up times over the deadlines, robust (Theil-Sen) to the few
    # wake-ups a loaded host delays: a late first or last one moves a plain mean by ms / 500
    from scipy.stats import theilslopes

    wake_us = np.cumsum(rec["period_us"][1:].astype(float))
    slope = float(theilslopes(wake_us, rec["tick"][1:].astype(float))[0])
    assert abs(slope - 2004.0) < abs(slope - 2000.0), slope
    # each tick: a watchdog reload and a sample of its own (the skipped ones were read too)
    ticks = names[names.index("task_start"):]
    assert ticks.count("watchdog_reload") == len(rec)
    # one sample per deadline, the skipped ones included: deadline 0 is the start's sample
    assert ticks.count("task_read_encoder") == card.tasks[1]["read"] == rec["tick"][-1] + 1
    j = 200  # the stalled row (unless the machine skipped a deadline before it)
    # 3.5 periods from deadline 200: deadlines 201 and 202 passed, 203 is half a period late
    assert rec["missed"][j + 1] >= 2 and rec["tick"][j + 1] == rec["tick"][j] + 1 + \
        rec["missed"][j + 1]
    assert res.missed == int(rec["missed"].sum()) >= 2
    assert res.late_ticks >= 1
    assert_safe(card)


@pytest.mark.realtime
def test_a_board_clock_that_brings_no_new_sample_trips_the_stale_watchdog(
        sdk: type[FakeHIL]) -> None:
    """After 100 samples the reads return none: the time stamp stops, the stale watchdog
    trips on the 10th row after the last sample's (``stale_s`` = 10 periods), and the board
    is left at 0 V, amplifiers off. Each read that brings no sample waits a period, so the
    grid counts missed deadlines meanwhile: the overrun limit (tested on its own) is set out
    of the stale watchdog's way."""
    from aero_rt.runtime.faults import FAULT_STALE

    FakeHIL.stale_after = 100
    loop, drv = _paced_loop("quanser-hil://0?clock=hardware&theta0_deg=0", 2.0,
                            max_miss_s=0.5, stale_s=0.02)
    with drv:
        res = loop.run()
        card = board()
    assert not res.clean and res.fault & FAULT_STALE, res.reason
    assert "stale measurement" in res.reason and "for 10 ticks" in res.reason, res.reason
    # one watchdog reload per row: the last sample's row, then the 10 stale ones
    names = card.names()
    reads = [j for j, name in enumerate(names) if name == "task_read_encoder"]
    assert names[reads[FakeHIL.stale_after - 1]:].count("watchdog_reload") == 1 + 10
    assert_safe(card)


@pytest.mark.realtime
def test_a_stalled_board_clock_expires_the_watchdog_and_trips(sdk: type[FakeHIL]) -> None:
    """The board's clock stops for 0.5 s after sample 100: nothing reloads the 0.2 s
    watchdog meanwhile, so the board applies its expiry state (0 V, amplifiers off, blue)
    by itself and the next read trips the run. (The overrun limit is raised past the
    stall, so that the watchdog is what trips, whatever a shared machine's host adds.)"""
    from aero_rt.runtime.faults import FAULT_DRIVER

    FakeHIL.clock_stall = (100, 0.5)
    FakeHIL.timed_watchdog = True
    loop, drv = _paced_loop("quanser-hil://0?clock=hardware&theta0_deg=0&watchdog_s=0.2", 2.0,
                            max_miss_s=1.5)
    with drv:
        res = loop.run()
        card = board()
    assert not res.clean and res.fault & FAULT_DRIVER, res.reason
    assert "hardware watchdog expired" in res.reason
    assert card.expiries == 1  # the board's own timer put it in its expiry state
    # nothing flown past the first read after the stall (its row, the deadline skipped to);
    # the fake's timer runs on the host's clock, so a loaded host's own stall of 0.2 s can
    # expire it before the stall
    assert np.count_nonzero(res.records["tick"] > 100) <= 1
    assert_safe(card)


@pytest.mark.realtime
def test_aero_rt_run_flies_on_the_boards_clock(sdk: type[FakeHIL],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """``aero-rt run --driver quanser-hil://0?clock=hardware`` flies the loop on the board's
    sample clock (the run's hook: the driver's sample_clock)."""
    from aero_rt.cli import main

    rc = main(["run", "--driver", "quanser-hil://0?clock=hardware", "--duration", "0.5",
               "--disturb", "none", "--quiet", "--no-telemetry", "--rt", "none"])
    out = capsys.readouterr().out
    card = board()
    assert "task_start" in card.names(), out
    # 25 deadlines of 20 ms and the ramp-down's on the board's clock, a sample each
    assert card.tasks[1]["read"] >= 25 + 25, out
    assert rc == 0 and "ended cleanly" in out, out
    assert_safe(card)


@pytest.mark.realtime
def test_a_short_hiccup_of_the_boards_clock_moves_the_grid_not_a_miss(
        sdk: type[FakeHIL]) -> None:
    """The board's clock stops for 5 periods (10 ms, within the watchdog) after sample 100:
    the loop waited for that sample, so the grid moves to it (a resync) instead of the
    loop counting itself behind; the run flies on clean, on time after the hiccup."""
    FakeHIL.clock_stall = (100, 0.010)
    loop, drv = _paced_loop("quanser-hil://0?clock=hardware&theta0_deg=0", 0.6)
    clock = loop.clock
    with drv:
        res = loop.run()
        card = board()
    assert res.clean, res.reason
    rec = res.records
    # the hiccup is a resync; the fake's board runs on the host's clock, so a stall of a
    # loaded host can add another
    assert clock.resyncs >= 1
    gap = int(np.argmax(rec["period_us"]))
    assert rec["period_us"][gap] >= 0.010 * 1e6  # the hiccup shows as the row's gap
    assert rec["missed"][gap] == 0  # not taken for the loop falling behind
    assert np.median(rec["late_us"][gap + 1:]) < 0.1 * 2000  # on time on the moved grid
    assert_safe(card)
