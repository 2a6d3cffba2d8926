"""The driver contract (:mod:`aero_rt.drivers.base`): lifecycle, clamping, the safe exit, errors.

Every test runs against each backend in :data:`BACKENDS` (the spy, ``sim://``,
``qflex2-serial://`` over the emulated AERO on a real pty, ``quanser-hil://`` against the
fake HIL API, and hardware under the marker):

* ``spy``: a fake backend that records every hook call (and can be told to fail), so the
  order of the safe exit (0 V first, then amplifiers off, then close) is checked exactly;
* ``sim``: the simulated AERO, whose motor voltages and amplifier state are observable;
* ``qflex2-emulator`` and ``hil-fake``: the hardware code paths against the emulated AERO
  on a pseudo-terminal and the fake of Quanser's HIL API (their own test files check the
  device side: tests/emulator_test.py, tests/quanser_hil_test.py); here the outputs are
  checked through what the contract reports, as on hardware;
* ``hardware``: the real device at ``$AERO_RT_DRIVER`` (default ``quanser-hil://0``), only
  under the ``hardware`` marker (``AERO_RT_HARDWARE=1``), with a 3 V limit so the AERO
  barely moves; there the outputs are checked through what the contract itself reports
  (``last_applied``, ``state``).
"""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from aero_rt.drivers.base import AeroDriver, Disturbance, DriverState, Measurement
from aero_rt.drivers.errors import (
    DeviceMissing,
    DriverError,
    DriverNotActive,
    DriverNotSupported,
    DriverTimeout,
    ProtocolError,
    UnknownDriver,
)
from aero_rt.drivers.registry import open_driver
from aero_rt.drivers.sim import SimDriver

from aero_rt.model.rig import Rig


class SpyDriver(AeroDriver):
    """A fake backend: logs each hook call; ``fail`` names hooks that raise (device gone)."""

    scheme = "spy"

    def __init__(self, voltage_limit: float = 24.0) -> None:
        super().__init__(voltage_limit)
        self.log: list[tuple[Any, ...]] = []
        self.fail: set[str] = set()
        self.output = (0.0, 0.0)
        self.amps = False
        self.t = 0.0

    def _hook(self, name: str, *args: Any) -> None:
        self.log.append((name, *args))
        if name in self.fail:
            raise ProtocolError(f"spy: {name} failed (device gone)")

    def _open(self) -> None:
        self._hook("open")

    def _close(self) -> None:
        self._hook("close")

    def _read(self) -> Measurement:
        self._hook("read")
        self.t += 0.02
        return Measurement(theta=0.1, psi=-0.2, t_s=self.t)

    def _write(self, v_pitch: float, v_yaw: float) -> None:
        self._hook("write", v_pitch, v_yaw)
        self.output = (v_pitch, v_yaw)

    def _set_amplifiers(self, on: bool) -> None:
        self._hook("amps", on)
        self.amps = on


def _spy() -> AeroDriver:
    return SpyDriver()


def _sim() -> AeroDriver:
    return open_driver("sim://?realtime=0")


#: On a real AERO the tests write at most this much (the clamp test asks for 9 V).
HARDWARE_VOLTAGE_LIMIT = 3.0


def _hardware() -> AeroDriver:
    return open_driver(
        os.environ.get("AERO_RT_DRIVER", "quanser-hil://0"),
        rig=Rig(voltage_limit=HARDWARE_VOLTAGE_LIMIT),
    )


def _qflex2_over_the_emulator(request: pytest.FixtureRequest) -> Callable[[], AeroDriver]:
    """``qflex2-serial://`` on a real pseudo-terminal served by the emulated AERO."""
    from aero_rt.drivers.emulator import AeroNodes, BridgeEmulator, PtyEmulator

    emus: list[Any] = []

    def make() -> AeroDriver:
        emu = PtyEmulator(BridgeEmulator(AeroNodes(SimDriver(None, realtime=True, seed=1)),
                                         None, seed=1)).start()
        emus.append(emu)
        return open_driver(f"qflex2-serial://{emu.path}")

    request.addfinalizer(lambda: [e.stop() for e in emus])
    return make


def _hil_fake(request: pytest.FixtureRequest) -> Callable[[], AeroDriver]:
    """``quanser-hil://`` against the fake of the documented HIL API (quanser_hil_test)."""
    import sys
    import types

    from quanser_hil_test import FakeHIL, HILError

    hardware = types.ModuleType("quanser.hardware")
    hardware.HIL = FakeHIL  # type: ignore[attr-defined]
    hardware.HILError = HILError  # type: ignore[attr-defined]
    quanser = types.ModuleType("quanser")
    quanser.hardware = hardware  # type: ignore[attr-defined]
    mp = request.getfixturevalue("monkeypatch")
    mp.setitem(sys.modules, "quanser", quanser)
    mp.setitem(sys.modules, "quanser.hardware", hardware)
    FakeHIL.instances, FakeHIL.locked, FakeHIL.fail = [], False, {}
    return lambda: open_driver("quanser-hil://0")


BACKENDS = [
    pytest.param(lambda _request: _spy, id="spy"),
    pytest.param(lambda _request: _sim, id="sim"),
    # an emulator thread of this process replies within the wire's 5 ms: wall-clock bound
    pytest.param(_qflex2_over_the_emulator, id="qflex2-emulator", marks=pytest.mark.realtime),
    pytest.param(_hil_fake, id="hil-fake"),
    pytest.param(lambda _request: _hardware, id="hardware", marks=pytest.mark.hardware),
]


@pytest.fixture(params=BACKENDS)
def make(request: pytest.FixtureRequest) -> Callable[[], AeroDriver]:
    """A factory of fresh drivers of one backend (its device, fake or emulator set up)."""
    return request.param(request)


def outputs(d: AeroDriver) -> tuple[tuple[float, float], bool]:
    """What the motors get now: (volts, amplifiers on), seen from the device where it can be."""
    if isinstance(d, SimDriver):  # the DAC register, not the amplifier output: both must be 0
        assert d.motor_voltages == (d.command_voltages if d.amplifiers_on else (0.0, 0.0))
        return d.command_voltages, d.amplifiers_on
    if isinstance(d, SpyDriver):
        return d.output, d.amps
    return d.last_applied, d.state is DriverState.ACTIVE


SAFE = ((0.0, 0.0), False)


# --------------------------------------------------------------------------- lifecycle


def test_lifecycle_follows_the_table(make: Callable[[], AeroDriver]) -> None:
    d = make()
    assert d.state is DriverState.CLOSED
    with pytest.raises(DriverNotActive, match=r"is closed: open it before read\(\)"):
        d.read()
    with pytest.raises(DriverNotActive, match=r"is closed: open it before activate\(\)"):
        d.activate()
    assert d.open() is d and d.state is DriverState.INACTIVE
    d.open()  # idempotent
    m = d.read()  # INACTIVE: measurements readable...
    assert math.isfinite(m.theta) and math.isfinite(m.psi) and math.isfinite(m.t_s)
    with pytest.raises(DriverNotActive, match=r"is inactive: call activate\(\) before write\(\)"):
        d.write(1.0, 1.0)  # ...no commands
    assert outputs(d) == SAFE
    d.activate()
    assert d.state is DriverState.ACTIVE
    assert outputs(d) == ((0.0, 0.0), True)  # amplifiers on, starting from 0 V
    assert d.write(1.5, -0.5) == (1.5, -0.5)
    assert outputs(d) == ((1.5, -0.5), True)
    d.deactivate()
    assert d.state is DriverState.INACTIVE and outputs(d) == SAFE
    with pytest.raises(DriverNotActive):
        d.write(1.0, 1.0)
    d.close()
    assert d.state is DriverState.CLOSED and outputs(d) == SAFE
    d.close()  # idempotent, never raises
    d.open()  # and it can be reopened
    assert d.state is DriverState.INACTIVE
    d.close()


def test_activate_writes_zero_before_enabling_the_amplifiers() -> None:
    d = SpyDriver()
    d.open()
    d.activate()
    assert d.log == [("open",), ("write", 0.0, 0.0), ("amps", True)]


def test_context_manager_opens_and_closes(make: Callable[[], AeroDriver]) -> None:
    d = make()
    with d as entered:
        assert entered is d and d.state is DriverState.INACTIVE
        d.activate()
        d.write(1.0, 1.0)
    assert d.state is DriverState.CLOSED and outputs(d) == SAFE


# --------------------------------------------------------------------------- clamping


def test_clamping_is_applied_and_reported_in_the_next_measurement(
    make: Callable[[], AeroDriver],
) -> None:
    d = make()
    with d:
        d.activate()
        lim = d.voltage_limit
        assert d.write(lim + 6.0, -(lim + 6.0)) == (lim, -lim)
        assert outputs(d)[0] == (lim, -lim)  # the device gets the clamped value
        assert d.read().clamped is True
        assert d.write(1.0, -1.0) == (1.0, -1.0)
        assert d.read().clamped is False
        assert d.write(math.nan, math.inf) == (0.0, 0.0)  # non-finite: 0 V, reported
        assert d.read().clamped is True
        assert d.last_applied == (0.0, 0.0)


def test_a_lower_voltage_limit_clamps_lower() -> None:
    d = SimDriver(realtime=False, voltage_limit=10.0)
    with d:
        d.activate()
        assert d.write(12.0, -3.0) == (10.0, -3.0)
        assert d.motor_voltages == (10.0, -3.0)


@pytest.mark.parametrize("limit", [0.0, -1.0, math.nan, math.inf])
def test_voltage_limit_must_be_a_positive_number(limit: float) -> None:
    with pytest.raises(ValueError, match=r"voltage_limit .*: expected a number > 0 V"):
        SpyDriver(voltage_limit=limit)


# --------------------------------------------------------------------------- safe exit


class LoopBugError(RuntimeError):
    """Raised by the fake loop below."""


def _interrupt() -> None:
    os.kill(os.getpid(), signal.SIGINT)  # a real signal: Python raises KeyboardInterrupt


def _raise(exc: BaseException) -> Callable[[], None]:
    def go() -> None:
        raise exc

    return go


#: (name, what happens at tick 25, the exception that leaves the ``with`` block)
EXITS: list[tuple[str, Callable[[AeroDriver], None] | None, type[BaseException] | None]] = [
    ("normal end", None, None),
    ("exception in the loop", lambda d: _raise(LoopBugError("controller bug"))(), LoopBugError),
    ("SIGINT (KeyboardInterrupt)", lambda d: _interrupt(), KeyboardInterrupt),
    ("SystemExit", lambda d: _raise(SystemExit(3))(), SystemExit),
]


def _run(d: AeroDriver, ticks: int, at_25: Callable[[AeroDriver], None] | None) -> None:
    with d:
        d.activate()
        for k in range(ticks):
            d.read()
            if k == 25 and at_25 is not None:
                at_25(d)
            d.write(2.0, -1.0)  # a run in progress: volts on the motors


@pytest.mark.parametrize(("name", "at_25", "raised"), EXITS, ids=[e[0] for e in EXITS])
def test_every_exit_path_leaves_zero_volts_and_amplifiers_off(
    make: Callable[[], AeroDriver],
    name: str,
    at_25: Callable[[AeroDriver], None] | None,
    raised: type[BaseException] | None,
) -> None:
    d = make()
    if raised is None:
        _run(d, 50, at_25)
    else:
        with pytest.raises(raised):
            _run(d, 50, at_25)
    assert d.state is DriverState.CLOSED
    assert outputs(d) == SAFE
    assert d.last_applied == (0.0, 0.0)


def _fail_hook_once(d: AeroDriver, hook: str, exc: BaseException, after: int) -> None:
    """Make ``d.<hook>`` raise ``exc`` on its ``after``-th call (the device errs mid-run)."""
    original = getattr(d, hook)
    calls = [0]

    def wrapped(*args: Any) -> Any:
        calls[0] += 1
        if calls[0] == after:
            raise exc
        return original(*args)

    setattr(d, hook, wrapped)


@pytest.mark.parametrize(
    ("hook", "exc"),
    [("_read", DriverTimeout("no answer in 0.1 s: check the cable")),
     ("_write", ProtocolError("bad frame: check the bridge firmware"))],
    ids=["read times out", "write fails"],
)
def test_a_device_error_mid_run_still_leaves_zero_volts(
    make: Callable[[], AeroDriver], hook: str, exc: DriverError
) -> None:
    d = make()
    _fail_hook_once(d, hook, exc, after=20)
    with pytest.raises(type(exc)):
        _run(d, 50, None)
    assert d.state is DriverState.CLOSED
    assert outputs(d) == SAFE


def test_the_safe_exit_goes_on_when_the_device_is_gone() -> None:
    """Every hook of the exit fails: close() still tries each one, in order, never raises,
    and keeps the first error."""
    d = SpyDriver()
    d.open()
    d.activate()
    d.write(5.0, 5.0)
    d.fail = {"write", "amps", "close"}
    d.log.clear()
    d.close()
    assert d.log == [("write", 0.0, 0.0), ("amps", False), ("close",)]
    assert d.state is DriverState.CLOSED
    assert isinstance(d.last_error, ProtocolError) and "write failed" in str(d.last_error)
    assert d.last_applied == (0.0, 0.0)


def test_a_failing_write_inside_the_with_block_still_turns_the_amplifiers_off() -> None:
    d = SpyDriver()
    with pytest.raises(ProtocolError), d:
        d.activate()
        d.fail = {"write"}  # the device stops answering writes mid-run
        d.write(3.0, 3.0)
    assert ("amps", False) in d.log and d.log[-1] == ("close",)
    assert d.amps is False and d.state is DriverState.CLOSED


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "cls", [DeviceMissing, DriverNotActive, DriverNotSupported, DriverTimeout, ProtocolError,
            UnknownDriver],
)
def test_driver_errors_are_one_family_on_oserror(cls: type[DriverError]) -> None:
    """Like pyserial's SerialException: ``except OSError`` (or DriverError) catches them all."""
    assert issubclass(cls, DriverError) and issubclass(cls, OSError)


def test_inject_is_refused_by_a_backend_that_cannot_disturb() -> None:
    d = SpyDriver()
    with pytest.raises(DriverNotActive, match=r"is closed: open it before inject\(\)"):
        d.inject(Disturbance("pitch_kick", 0.1))
    d.open()
    with pytest.raises(DriverNotSupported, match="cannot inject disturbances: only simulated"):
        d.inject(Disturbance("pitch_kick", 0.1))
    assert not d.supports_disturbances and SimDriver.supports_disturbances


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "shove", "amplitude": 1.0},
         "expected one of pitch_torque, pitch_kick, yaw_torque"),
        ({"kind": "pitch_kick", "amplitude": math.nan}, "expected a finite number"),
        ({"kind": "pitch_torque", "amplitude": 1.0, "duration_s": -1.0}, "expected a number >= 0"),
        ({"kind": "yaw_torque", "amplitude": 1.0}, "expected a duration > 0 s"),
    ],
)
def test_bad_disturbances_are_refused_in_one_line(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        Disturbance(**kwargs)
    assert "\n" not in str(info.value)


def test_url_errors_are_user_errors_of_the_cli_families() -> None:
    """A bad sim:// option and an unknown scheme are DriverErrors: a family the CLI
    prints as one line, without traceback (exit 2)."""
    from aero_rt.cli import _user_errors

    families = _user_errors()
    for url, cls in (("sim://?seed=x", DriverError), ("nope://", UnknownDriver)):
        with pytest.raises(cls) as info:
            open_driver(url)
        assert isinstance(info.value, families)


@pytest.fixture(autouse=True)
def _no_stray_sigint() -> Iterator[None]:
    """The SIGINT test relies on Python's default handler; make sure it is installed."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_wire_error_count_is_a_never_decreasing_integer(make: Callable[[], AeroDriver]) -> None:
    """The loop records ``wire_errors`` every tick: an int >= 0 that only grows (0 for a
    backend with no wire; the qflex2 backends' own counting is tested in emulator_test)."""
    with make() as d:
        d.activate()
        seen = [d.wire_errors]
        for _ in range(5):
            d.read()
            d.write(0.0, 0.0)
            seen.append(d.wire_errors)
        d.deactivate()
    assert all(isinstance(n, int) and n >= 0 for n in seen)
    assert seen == sorted(seen)


def test_every_registered_driver_defines_from_url() -> None:
    """The contract declares ``from_url`` on the base class; every backend registered
    under the ``aero_rt.drivers`` entry points overrides it."""
    from aero_rt.drivers.base import AeroDriver
    from aero_rt.drivers.registry import known_drivers

    eps = known_drivers()
    assert {"sim", "quanser-hil", "qflex2-serial", "qflex2-hid"} <= set(eps)
    for name, ep in eps.items():
        cls = ep.load()
        assert issubclass(cls, AeroDriver), name
        assert cls.from_url.__func__ is not AeroDriver.from_url.__func__, name
