"""qflex2-serial:// over a real pseudo-terminal: what the tick path does to the port, a
bridge that resets under the run, a write the bridge never acknowledged, and a bridge that
stops reading."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from typing import Any

import pytest
import serial
from aero_rt.drivers.emulator import AeroNodes, BridgeEmulator, PtyEmulator, WireFaults
from aero_rt.drivers.errors import ProtocolError
from aero_rt.drivers.qflex2_transport import SerialTransport, WriteTimeout
from aero_rt.drivers.registry import open_driver
from aero_rt.drivers.sim import SimDriver

# Every test talks to an emulator thread of this process that must reply within 5 ms.
pytestmark = pytest.mark.realtime


@pytest.fixture
def emu() -> Iterator[PtyEmulator]:
    sim = SimDriver(None, realtime=True, seed=1)
    e = PtyEmulator(BridgeEmulator(AeroNodes(sim), WireFaults(), seed=1)).start()
    yield e
    e.stop()


def _drive(drv: Any, ticks: int, volts: tuple[float, float]) -> list[tuple[float, float]]:
    applied = []
    for _ in range(ticks):
        drv.read()
        applied.append(drv.write(*volts))
    return applied


def test_the_port_is_not_reconfigured_on_every_transaction(
    emu: PtyEmulator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """pyserial reconfigures the port (tcsetattr, flock) each time its timeout is set; the
    remaining time of a transaction differs on every call, so before, every transaction
    reconfigured it (463 flock calls for 462 transactions)."""
    calls = []
    original = serial.Serial._reconfigure_port

    def counting(self: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(serial.Serial, "_reconfigure_port", counting)
    with open_driver(f"qflex2-serial://{emu.path}") as drv:
        drv.activate()
        on_open = len(calls)
        before = drv.transactions
        _drive(drv, 100, (3.0, 0.0))
        done = drv.transactions - before
    assert done == 200  # (a late reply on a loaded host changes nothing here)
    assert on_open == 1  # the open's own configuration
    assert len(calls) == on_open  # none on the tick path


def test_a_bridge_reset_is_a_driver_error_not_a_71_minute_jump(emu: PtyEmulator) -> None:
    with open_driver(f"qflex2-serial://{emu.path}") as drv:
        drv.activate()
        _drive(drv, 10, (3.0, 0.0))
        t_before = drv.read().t_s
        emu.bridge.reset()  # clock back to 0, encoder counters (and presets) back to 0
        with pytest.raises(ProtocolError, match=r"the bridge's clock went from \d+ us to \d+ us "
                           r".*the bridge reset, and its encoder presets are lost") as info:
            drv.read()
        assert "\n" not in str(info.value)
    assert t_before < 5.0


def test_a_write_the_bridge_did_not_acknowledge_reports_what_it_holds(emu: PtyEmulator) -> None:
    with open_driver(f"qflex2-serial://{emu.path}") as drv:
        drv.activate()
        assert _drive(drv, 5, (3.0, -1.0))[-1] == (3.0, -1.0)
        drv.read()
        emu.bridge.faults.drop_rate = 1.0  # no reply from now on
        assert drv.write(6.0, 2.0) == (3.0, -1.0)  # the last acknowledged command
        assert drv.last_applied == (3.0, -1.0)
        emu.bridge.faults.drop_rate = 0.0
        time.sleep(0.02)
        drv.read()  # re-sends the new command; acknowledged now
        assert drv.acknowledged == (6.0, 2.0)  # type: ignore[attr-defined]
        assert drv.write(6.0, 2.0) == (6.0, 2.0)


def test_a_write_to_a_bridge_that_stops_reading_is_bounded_by_the_reply_budget() -> None:
    """A pseudo-terminal whose other side never reads: once its buffer is full a write
    blocks. It gives up after the driver's per-transaction budget (5 ms), not pyserial's
    0.5 s that held one tick for 25 periods."""
    master, slave = os.openpty()
    try:
        port = SerialTransport(os.ttyname(slave), write_timeout_s=0.005)
        port.open()
        chunk = bytes(4096)
        durations = []
        try:
            for _ in range(1000):  # the pty buffer holds some kB
                t0 = time.monotonic()
                try:
                    port.write(chunk)
                except WriteTimeout as exc:
                    durations.append(time.monotonic() - t0)
                    assert "write timed out after 5 ms" in str(exc)
                    if len(durations) == 3:
                        break
        finally:
            port.close()
    finally:
        os.close(master)
        os.close(slave)
    assert len(durations) == 3
    # each timed-out write came back well inside the old 0.5 s (structure, not a figure:
    # a loaded host may add a few ms to the 5 ms)
    assert max(durations) < 0.5 / 2


def test_write_timeouts_count_as_failed_transactions_up_to_max_bad(emu: PtyEmulator) -> None:
    with open_driver(f"qflex2-serial://{emu.path}") as drv:
        drv.activate()
        _drive(drv, 3, (1.0, 0.0))
        real = drv.transport.write  # type: ignore[attr-defined]
        fail = {"n": 2}

        def flaky(data: bytes) -> None:
            if fail["n"] > 0:
                fail["n"] -= 1
                raise WriteTimeout("serial port x: write timed out after 5 ms")
            real(data)

        drv.transport.write = flaky  # type: ignore[attr-defined]
        m = drv.read()  # the first write timed out: tolerated, last sample repeated
        assert drv.write(2.0, 0.0) == (1.0, 0.0)  # the second too: the old command holds
        assert drv.errors["write_timeouts"] == 2  # type: ignore[attr-defined]
        assert drv.failed_transactions == 2  # type: ignore[attr-defined]
        assert m.status != 0
        # a good transaction resets the count; the emulator serves from a thread of this
        # process, which a loaded host can keep past a 5 ms reply, so drive until one is good
        for _ in range(50):
            _drive(drv, 1, (2.0, 0.0))
            if drv.consecutive_bad == 0:  # type: ignore[attr-defined]
                break
        assert drv.consecutive_bad == 0  # type: ignore[attr-defined]
