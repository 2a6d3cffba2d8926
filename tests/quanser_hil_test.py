"""quanser-hil:// against a fake of the small part of Quanser's HIL API it uses.

No Quanser SDK or board exists here, so ``FakeHIL`` stands in for
``quanser.hardware.HIL``: the method names and argument layout are those of the public
call pattern (hardware notes: ``open(board, id)``, ``read_encoder(channels, n, buffer)``,
``write_analog``, ``write_digital``, ``write_other``, ``set_encoder_counts``,
``watchdog_set_*_expiration_state``, ``watchdog_start/reload/is_expired/clear/stop``,
``close``). It checks each call's shape like the SDK does (channel arrays, counts, buffer
types and sizes), records every call, and keeps the outputs' state so that the tests can
assert what the board is left in. It is installed as the module ``quanser.hardware``.
"""

from __future__ import annotations

import math
import sys
import types
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest

from drivers.errors import DeviceMissing, DriverError
from drivers.quanser_hil import BOARD_LOCKED, QuanserHILDriver
from drivers.registry import open_driver


class HILError(Exception):
    """As the SDK's: an ``error_code`` and ``get_error_message()``."""

    def __init__(self, error_code: int, message: str = "") -> None:
        super().__init__(message or f"HIL error {error_code}")
        self.error_code = error_code
        self._message = message or f"HIL error {error_code}"

    def get_error_message(self) -> str:
        return self._message


class FakeHIL:
    """A QFLEX 2 USB board as seen through the HIL API (one instance per ``HIL()``)."""

    instances: ClassVar[list[FakeHIL]] = []
    locked = False
    fail: ClassVar[dict[str, HILError]] = {}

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

    def watchdog_reload(self) -> bool:
        self._log("watchdog_reload")
        return self.watchdog == "running"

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
    quanser = types.ModuleType("quanser")
    quanser.hardware = hardware  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "quanser", quanser)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hardware)
    FakeHIL.instances = []
    FakeHIL.locked = False
    FakeHIL.fail = {}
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
