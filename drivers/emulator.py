"""An emulated AERO behind the aero-rt bridge framing, on a pseudo-terminal.

A fake written from the documented interfaces (Quanser's public Base/Core SPI frame and the
bridge specification, deploy/bridge.md), not checked against a real panel or bridge.

:class:`AeroNodes` (the SPI device, in front of a real-time
:class:`~aero_rt.drivers.sim.SimDriver`), :class:`BridgeEmulator` (the bridge protocol, with
:class:`WireFaults`) and :class:`PtyEmulator` (it on a pseudo-terminal) each work alone.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from aero_rt.drivers.base import Measurement
from aero_rt.drivers.bridge import (
    BRIDGE_WATCHDOG_MS,
    ERR_BAD_LENGTH,
    ERR_UNKNOWN_TYPE,
    ERROR,
    HELLO,
    HELLO_REPLY,
    TRANSFER,
    TRANSFER_REPLY,
    FrameDecoder,
    encode_hello_reply,
    encode_message,
    encode_transfer_reply,
)
from aero_rt.drivers.errors import ProtocolError
from aero_rt.drivers.qflex2_frame import (
    BASE_MODULE_ID,
    CORE_MODULE_ID,
    FRAME_LEN,
    S24_MIN,
    Sensors,
    decode_command,
    duty_to_volts,
    encode_sensors,
)
from aero_rt.drivers.sim import SimDriver

__all__ = ["AeroNodes", "BridgeEmulator", "EmulatorStats", "PtyEmulator", "WireFaults"]

TWO_PI = 2.0 * math.pi


def _wrap24(n: int) -> int:
    return ((n - S24_MIN) % (1 << 24)) + S24_MIN


def _clamp24(n: int) -> int:
    return max(-(1 << 23), min((1 << 23) - 1, n))


class AeroNodes:
    """The AERO's Base and Core nodes as an SPI device in front of ``sim`` (real time, opened
    here), with the panel's ``pitch_cpr``/``yaw_cpr``, signs and module IDs. Faults, s after the
    first transfer: ``stuck_pitch_after_s`` stops the pitch counter, ``pitch_jump_deg`` is
    added to it from ``jump_after_s``, ``panel_reset_after_s`` restarts the panel."""

    def __init__(self, sim: SimDriver, pitch_cpr: int = 2048, yaw_cpr: int = 4096,
                 pitch_sign: int = 1, yaw_sign: int = 1, base_id: int = BASE_MODULE_ID,
                 core_id: int = CORE_MODULE_ID, stuck_pitch_after_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic, pitch_jump_deg: float = 0.0,
                 jump_after_s: float | None = None,
                 panel_reset_after_s: float | None = None) -> None:
        for name, t in (("stuck_pitch_after_s", stuck_pitch_after_s),
                        ("jump_after_s", jump_after_s),
                        ("panel_reset_after_s", panel_reset_after_s)):
            if t is not None and not (math.isfinite(t) and t >= 0.0):
                raise ValueError(f"{name} {t!r}: expected a time >= 0 s")
        if not (math.isfinite(pitch_jump_deg) and abs(pitch_jump_deg) <= 360.0):
            raise ValueError(f"pitch_jump_deg {pitch_jump_deg!r}: expected -360 to 360 deg")
        self.stuck_pitch_after_s = stuck_pitch_after_s
        self.jump_after_s = jump_after_s
        self.jump_counts = round(pitch_jump_deg / 360.0 * pitch_cpr)
        self.panel_reset_after_s = panel_reset_after_s
        self._reset_done = False
        self._clock = clock
        self._t_first: float | None = None
        self._stuck: int | None = None
        self.sim = sim
        self.cpr = (pitch_cpr, yaw_cpr)
        # the panel's encoders do the counting: the plant's angles (with their noise) are
        # rounded once, at the panel's resolution (rounding [sim]'s counts again, to half
        # as many, put every other angle on a half count that round() sends to the even
        # neighbour: 0.38 counts RMS of error against a single rounding's 0.29)
        sim.use_encoder(pitch_cpr, yaw_cpr)
        self.signs = (pitch_sign, yaw_sign)
        self.base_id, self.core_id = base_id, core_id
        self.led = (0, 0, 0)
        self.frames = 0
        self._offset = [0, 0, 0, 0]
        sim.open()
        pitch, yaw = self._true_counts(sim.read())
        self._offset[2], self._offset[3] = -pitch, -yaw  # counters read 0 at power-on

    def _true_counts(self, m: Measurement) -> tuple[int, int]:
        theta, psi = m.theta, m.psi
        return (self.signs[0] * round(theta / TWO_PI * self.cpr[0]),
                self.signs[1] * round(psi / TWO_PI * self.cpr[1]))

    def transfer(self, mosi: bytes) -> bytes:
        """One chip-select transaction: sample the sensors, latch the command, answer."""
        cmd = decode_command(mosi)
        self.frames += 1
        m = self.sim.read()
        pitch, yaw = self._true_counts(m)
        now = self._clock()
        self._t_first = now if self._t_first is None else self._t_first
        since = now - self._t_first
        if self.stuck_pitch_after_s is not None and since >= self.stuck_pitch_after_s:
            self._stuck = pitch if self._stuck is None else self._stuck
            pitch = self._stuck
        if self.jump_after_s is not None and since >= self.jump_after_s:
            pitch += self.jump_counts
        if (self.panel_reset_after_s is not None and not self._reset_done
                and since >= self.panel_reset_after_s):
            self._reset_done = True
            self._offset = [0, 0, -pitch, -yaw]  # the panel restarted: counters at 0
        true = (0, 0, pitch, yaw)
        for ch, count in cmd.encoder_preset.items():
            self._offset[ch] = count - true[ch]
        counts = tuple(_wrap24(true[i] + self._offset[i]) for i in range(4))
        rates = (0, 0,
                 _clamp24(round(self.signs[0] * m.theta_dot / TWO_PI * self.cpr[0])),
                 _clamp24(round(self.signs[1] * m.psi_dot / TWO_PI * self.cpr[1])))
        reply = encode_sensors(Sensors(
            base_id=self.base_id, core_id=self.core_id,
            encoders=(counts[0], counts[1], counts[2], counts[3]),
            tach=rates, currents=(0, 0), status=0,
        ))
        if cmd.base_mask & 0x07:
            self.led = cmd.led_levels
        if cmd.motors_written:
            (d0, e0), (d1, e1) = cmd.motor(0), cmd.motor(1)
            self._drive(e0 or e1, duty_to_volts(d0) if e0 else 0.0,
                        duty_to_volts(d1) if e1 else 0.0)
        return reply

    def _drive(self, enable: bool, v_pitch: float, v_yaw: float) -> None:
        sim = self.sim
        if enable:
            sim.activate()
            sim.write(v_pitch, v_yaw)
        else:
            sim.deactivate()

    def power_on(self) -> None:
        """The panel restarts: every encoder counter reads 0 again (presets lost)."""
        pitch, yaw = self._true_counts(self.sim.read())
        self._offset = [0, 0, -pitch, -yaw]

    def advance(self) -> None:
        """Let the simulated plant catch up with the clock (no frame exchanged)."""
        self.sim.read()

    @property
    def amplifiers_on(self) -> bool:
        """Whether the emulated amplifiers are enabled."""
        return self.sim.amplifiers_on

    def safe_stop(self) -> None:
        """0 V and amplifiers off (the bridge watchdog's action)."""
        self.sim.deactivate()

    def close(self) -> None:
        """Power off."""
        self.sim.close()


@dataclass
class WireFaults:
    """Faults the emulated bridge injects on the wire (rates are per reply, 0..1)."""

    crc_error_rate: float = 0.0  #: reply sent with one CRC bit flipped
    drop_rate: float = 0.0  #: reply not sent
    delay_rate: float = 0.0  #: reply sent ``delay_s`` late
    delay_s: float = 0.05
    garbage_rate: float = 0.0  #: 1-16 random bytes sent before the reply
    #: stop answering this long after the first host message (the port stays open)
    stall_after_s: float | None = None
    #: close the port this long after the first host message (pty only)
    vanish_after_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("crc_error_rate", "drop_rate", "delay_rate", "garbage_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"fault {name} {v!r}: expected a probability from 0 to 1")
        for name in ("delay_s", "stall_after_s", "vanish_after_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"fault {name} {v!r}: expected a time >= 0 s")


@dataclass
class EmulatorStats:
    """What the emulated bridge did (its side of the wire)."""

    requests: int = 0  #: valid messages received
    replies: int = 0  #: replies put on the wire
    rejected: int = 0  #: host messages dropped (bad CRC or length)
    crc_corrupted: int = 0
    dropped: int = 0
    delayed: int = 0
    garbage: int = 0
    ignored_stalled: int = 0  #: messages ignored while stalled
    watchdog_stops: int = 0  #: times the bridge watchdog turned the motors off
    overflow: int = 0  #: replies the host did not take (pty buffer full)
    max_loop_gap_ms: float = 0.0  #: longest time the pty server spent away from its port
    max_service_ms: float = 0.0  #: longest time from a request read to its reply written

    def summary(self) -> str:
        return (f"{self.requests} requests, {self.replies} replies; injected: "
                f"{self.crc_corrupted} bad CRC, {self.dropped} dropped, {self.delayed} delayed, "
                f"{self.garbage} garbage; {self.rejected} host messages rejected, "
                f"{self.ignored_stalled} ignored while stalled, "
                f"{self.watchdog_stops} watchdog stops; longest loop gap "
                f"{self.max_loop_gap_ms:.1f} ms, longest service {self.max_service_ms:.1f} ms")


class BridgeEmulator:
    """The bridge firmware's protocol with fault injection: bytes in with :meth:`receive`,
    replies out with :meth:`due`, :meth:`poll` for the watchdog and scheduled faults."""

    def __init__(self, nodes: AeroNodes, faults: WireFaults | None = None, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic,
                 name: str = "aero-rt emulator", t_us_start: int = 0) -> None:
        self.nodes = nodes
        self.faults = faults or WireFaults()
        self.name = name
        self.stats = EmulatorStats()
        self._rng = random.Random(seed)
        self._clock = clock
        self._t0 = clock()
        self._t_us_start = t_us_start
        self._decoder = FrameDecoder()
        self._out: list[tuple[float, int, bytes]] = []
        self._n = 0
        self._last_transfer = self._t0
        self._last_advance = self._t0
        self._t_first: float | None = None
        self._stalled = False

    # ------------------------------------------------------------------ control
    @property
    def elapsed_s(self) -> float:
        """Time since the emulator started, s."""
        return self._clock() - self._t0

    @property
    def served_s(self) -> float | None:
        """Time since the first valid host message, s (``None`` before it)."""
        return None if self._t_first is None else self._clock() - self._t_first

    def reset(self) -> None:
        """The bridge reboots (a brown-out, its reset button): its microsecond clock starts
        again at 0 and the panel's encoder counters at 0, the host's presets lost."""
        self._t0 = self._clock()
        self._t_us_start = 0
        self.nodes.power_on()

    def stall(self) -> None:
        """Stop answering from now on (the port stays open)."""
        self._stalled = True

    @property
    def stalled(self) -> bool:
        f, served = self.faults.stall_after_s, self.served_s
        return self._stalled or (f is not None and served is not None and served >= f)

    # ------------------------------------------------------------------ wire
    def receive(self, data: bytes) -> None:
        """Bytes from the host."""
        dec = self._decoder
        before = dec.crc_errors + dec.length_errors
        msgs = dec.feed(data)
        self.stats.rejected += dec.crc_errors + dec.length_errors - before
        for msg in msgs:
            if self._t_first is None:
                self._t_first = self._clock()
            if self.stalled:
                self.stats.ignored_stalled += 1
                continue
            self.stats.requests += 1
            now = self._clock()
            if msg.type == HELLO:
                self._reply(now, HELLO_REPLY, msg.seq, encode_hello_reply(self.name))
            elif msg.type == TRANSFER:
                if len(msg.payload) != FRAME_LEN:
                    self._reply(now, ERROR, msg.seq, bytes((ERR_BAD_LENGTH,)))
                    continue
                try:
                    miso = self.nodes.transfer(msg.payload)
                except ProtocolError:
                    self._reply(now, ERROR, msg.seq, bytes((ERR_BAD_LENGTH,)))
                    continue
                self._last_transfer = now
                t_us = self._t_us_start + round((now - self._t0) * 1e6)
                payload = encode_transfer_reply(self.stats.rejected, t_us, miso)
                self._reply(now, TRANSFER_REPLY, msg.seq, payload)
            else:
                self._reply(now, ERROR, msg.seq, bytes((ERR_UNKNOWN_TYPE,)))

    def _reply(self, now: float, msg_type: int, seq: int, payload: bytes) -> None:
        f, rng, st = self.faults, self._rng, self.stats
        if f.drop_rate and rng.random() < f.drop_rate:
            st.dropped += 1
            return
        data = bytearray(encode_message(msg_type, seq, payload))
        if f.crc_error_rate and rng.random() < f.crc_error_rate:
            data[-1] ^= 1 << rng.randrange(8)
            st.crc_corrupted += 1
        if f.garbage_rate and rng.random() < f.garbage_rate:
            junk = bytes(rng.choice((0xA5, 0x5A, rng.randrange(256)))
                         for _ in range(rng.randint(1, 16)))
            data[:0] = junk
            st.garbage += 1
        at = now
        if f.delay_rate and rng.random() < f.delay_rate:
            at += f.delay_s
            st.delayed += 1
        self._n += 1
        self._out.append((at, self._n, bytes(data)))
        self._out.sort()

    def next_due(self) -> float | None:
        """Clock time of the next scheduled reply, if any."""
        return self._out[0][0] if self._out else None

    def due(self) -> list[bytes]:
        """Replies whose time has come, in order."""
        now = self._clock()
        out = []
        while self._out and self._out[0][0] <= now:
            out.append(self._out.pop(0)[2])
        self.stats.replies += len(out)
        return out

    def poll(self) -> None:
        """Bridge watchdog (motors off when no valid transfer came for the watchdog time);
        while idle, keep the plant on the wall clock so the next transfer is quick."""
        now = self._clock()
        idle = now - self._last_transfer
        if self.nodes.amplifiers_on and idle > BRIDGE_WATCHDOG_MS * 1e-3:
            self.nodes.safe_stop()
            self.stats.watchdog_stops += 1
        if idle > 0.02 and now - self._last_advance > 0.02:
            self.nodes.advance()
            self._last_advance = now


class PtyEmulator:
    """Serve a :class:`BridgeEmulator` on a pseudo-terminal (``path``) in real time:
    :meth:`start` (a thread) or :meth:`serve`; :meth:`vanish` closes both ends of the pty."""

    def __init__(self, bridge: BridgeEmulator) -> None:
        self.bridge = bridge
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master: int | None = master
        self._slave: int | None = slave  # held open so the pty survives host reconnects
        self.path = os.ttyname(slave)
        self.vanished = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> PtyEmulator:
        """Serve in a daemon thread."""
        self._thread = threading.Thread(target=self.serve, name="aero-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, power the emulated AERO off and close the pty."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_fds()
        self.bridge.nodes.close()

    def request_stop(self) -> None:
        """Ask :meth:`serve` to return (safe from a signal handler or another thread)."""
        self._stop.set()

    def vanish(self) -> None:
        """Close the port mid-run (both pty ends): the host's next I/O fails."""
        self.vanished = True
        self._close_fds()

    def _close_fds(self) -> None:
        with self._lock:
            for name in ("_master", "_slave"):
                fd = getattr(self, name)
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
                    setattr(self, name, None)

    def __enter__(self) -> PtyEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve(self, until_vanished: bool = False) -> None:
        """Run until :meth:`stop`; with ``until_vanished``, also return once the port vanished."""
        bridge = self.bridge
        st = bridge.stats
        vanish_at = bridge.faults.vanish_after_s
        last = time.monotonic()
        while not self._stop.is_set():
            served = bridge.served_s
            if (vanish_at is not None and not self.vanished and served is not None
                    and served >= vanish_at):
                self.vanish()
            master = self._master
            if master is None:  # vanished: the device is gone, keep its motors safe
                bridge.nodes.safe_stop()
                if until_vanished:
                    return
                self._stop.wait(0.01)
                continue
            nxt = bridge.next_due()
            wait = 0.005 if nxt is None else min(0.005, max(0.0, nxt - time.monotonic()))
            try:
                ready, _, _ = select.select([master], [], [], wait)
                t_in = time.monotonic()
                st.max_loop_gap_ms = max(st.max_loop_gap_ms, 1e3 * (t_in - last - wait))
                if ready:
                    data = os.read(master, 4096)
                    if data:
                        bridge.receive(data)
                replies = bridge.due()
                for reply in replies:
                    try:
                        os.write(master, reply)
                    except BlockingIOError:
                        st.overflow += 1
                if ready and replies:
                    st.max_service_ms = max(st.max_service_ms, 1e3 * (time.monotonic() - t_in))
                last = time.monotonic()
            except (OSError, ValueError):
                if self._master is None:
                    continue  # closed under us by vanish()
                raise
            bridge.poll()
