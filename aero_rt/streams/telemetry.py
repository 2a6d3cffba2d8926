"""The live telemetry stream: one ZeroMQ message per tick, out of the loop, never blocking it.

Wire format (written down field by field in ``docs/telemetry.md``): two frames
``[topic, msgpack(payload)]``; the payload is a map holding ``schema``
(:data:`aero_rt.runtime.record.SCHEMA_VERSION`), a numeric ``timestamp`` in seconds (the tick's
``t_s``, the field PlotJuggler's ZMQ subscriber can take its time from), ``t_mono`` (the
publish time on the machine's monotonic clock, which never goes back when the loop
restarts), every field of
:data:`aero_rt.runtime.record.FIELDS` under its own name, and the loop's state
``rt_policy``, ``tripped`` and ``trip_reason`` (:data:`EXTRA_FIELDS`).

Every message carries ``seq``, its number on its topic from 0, so that each reader counts
the messages it lost (:class:`StreamGaps`). When the run ends the publisher sends one
message on :data:`END_TOPIC`: ``sent`` and ``events_sent`` (the ``seq`` each topic
reached), and the last tick's ``timestamp``.

:class:`Publisher` is a ZeroMQ PUB socket (libzmq does the fan-out, one queue per
subscriber, in its own I/O thread); it binds loopback unless CURVE keys are given.

:class:`Subscriber` is the matching reader, used by the Rerun bridge
(:mod:`aero_rt.streams.viewer`), ``aero-rt view`` and the tests.

Events (:mod:`aero_rt.runtime.events`: disturbances and accepted control requests) go on a topic
of their own, :data:`EVENT_TOPIC`, one message each, right after the message of the tick
that accepted them (:meth:`Publisher.publish_event`); a reader subscribed to the tick topic
alone never sees them.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

import msgpack
import numpy as np
import zmq

from aero_rt.model.config import MAX_RUN_S
from aero_rt.runtime.errors import AeroRtError
from aero_rt.runtime.record import FIELD_NAMES, FIELDS, SCHEMA_VERSION
from aero_rt.streams.curve import (
    HANDSHAKE_IVL_MS,
    curve_client,
    curve_server,
    is_loopback,
    raise_open_file_limit,
    zmq_reason,
)

__all__ = [
    "DEFAULT_TOPIC",
    "END_TOPIC",
    "EVENT_TOPIC",
    "EXTRA_FIELDS",
    "HEADER_FIELDS",
    "STREAM_FIELDS",
    "Publisher",
    "StreamError",
    "StreamGaps",
    "Subscriber",
    "decode_message",
    "encode_payload",
    "format_counts",
    "io_thread_cpus",
]

DEFAULT_TOPIC = b"aero.tick"
#: The topic of event messages (:func:`aero_rt.runtime.events.encode_event` payloads).
EVENT_TOPIC = b"aero.event"
#: The topic of the end-of-run message (:meth:`Publisher.end_payload`), sent at close.
END_TOPIC = b"aero.end"

#: Fields that precede the record fields in every message: (name, type, unit, description).
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("schema", "int", "", "stream schema version (aero_rt.runtime.record.SCHEMA_VERSION)"),
    ("seq", "int", "", "message number on the tick topic, from 0: a reader that sees it jump "
     "lost the messages between"),
    ("timestamp", "float", "s", "the tick's t_s (restarts at 0 with the loop)"),
    ("t_mono", "float", "s", "publish time on the machine's monotonic clock (CLOCK_MONOTONIC, "
     "s since boot): never goes back across loop restarts, for PlotJuggler's \"use field as "
     "timestamp if available\""),
)

#: Loop state carried after the record fields: (name, type, unit, description).
EXTRA_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("rt_policy", "str", "", "real-time policy in force: fifo, deadline, none or lockstep"),
    ("tripped", "bool", "", "true once the safety supervisor has tripped (0 V, amplifiers off)"),
    ("trip_reason", "str", "", "why it tripped; empty while not tripped"),
    ("period_s", "float", "s", "the loop period T (0: not known)"),
)

#: Every key of a stream message, in order: (name, type, unit, description).
STREAM_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    HEADER_FIELDS
    + tuple(
        (name, "int" if dt.startswith("i") else "float", unit, desc)
        for name, dt, unit, desc in FIELDS
    )
    + EXTRA_FIELDS
)

_EXTRA_DEFAULTS: dict[str, Any] = {"rt_policy": "none", "tripped": False, "trip_reason": "",
                                   "period_s": 0.0}
_T_INDEX = FIELD_NAMES.index("t_s")


class StreamError(AeroRtError):
    """The telemetry stream cannot be set up, or a message does not follow the schema."""


def encode_payload(row: Any, extra: Mapping[str, Any] | None = None,
                   seq: int = 0) -> dict[str, Any]:
    """The payload map of one tick: header, every record field, then the loop state.

    Parameters
    ----------
    row : numpy.void or Mapping
        One element of a :data:`aero_rt.runtime.record.RECORD_DTYPE` buffer, or a mapping with
        every name of :data:`aero_rt.runtime.record.FIELD_NAMES`.
    extra : Mapping, optional
        ``rt_policy``, ``tripped``, ``trip_reason``, ``period_s`` (missing ones get their
        defaults: ``"none"``, false, ``""``, 0.0: not known). Other keys are carried too.
    seq : int
        The message's number on its topic (:attr:`Publisher.sent`).

    Returns
    -------
    dict
        Plain Python values (float, int, bool, str), ready for msgpack.
    """
    if isinstance(row, np.void):
        values = row.item()
        payload: dict[str, Any] = {"schema": SCHEMA_VERSION, "seq": seq,
                                   "timestamp": float(values[_T_INDEX]),
                                   "t_mono": time.monotonic()}
        payload.update(zip(FIELD_NAMES, values, strict=True))
    else:
        payload = {"schema": SCHEMA_VERSION, "seq": seq, "timestamp": float(row["t_s"]),
                   "t_mono": time.monotonic()}
        for name in FIELD_NAMES:
            value = row[name]
            payload[name] = value.item() if isinstance(value, np.generic) else value
    payload.update(_EXTRA_DEFAULTS)
    if extra:
        payload.update(extra)
    return payload


def decode_message(frames: list[bytes], topic: bytes = DEFAULT_TOPIC) -> dict[str, Any]:
    """Parse one ``[topic, msgpack payload]`` message; raise :class:`StreamError` if malformed.

    Checks the topic, the schema version and that every record field is present. An
    event message (topic :data:`EVENT_TOPIC`) is checked for its schema and its columns
    (:data:`aero_rt.runtime.events.EVENT_FIELDS`) instead; its payload holds ``event`` (the kind).
    """
    if len(frames) != 2:
        raise StreamError(f"stream message: expected 2 frames [topic, payload], got {len(frames)}")
    if frames[0] == EVENT_TOPIC:
        return _decode_event(frames[1])
    if frames[0] != topic:
        raise StreamError(f"stream message: expected topic {topic!r}, got {frames[0]!r}")
    try:
        payload = msgpack.unpackb(frames[1], raw=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise StreamError(f"stream message: payload is not msgpack ({exc})") from None
    if not isinstance(payload, dict):
        raise StreamError(f"stream message: expected a map, got {type(payload).__name__}")
    if payload.get("schema") != SCHEMA_VERSION:
        raise StreamError(
            f"stream message: expected schema {SCHEMA_VERSION}, got {payload.get('schema')!r}; "
            "the publisher and this reader come from different aero-rt versions"
        )
    missing = [name for name in FIELD_NAMES if name not in payload]
    if missing:
        raise StreamError(f"stream message: missing record field(s) {', '.join(missing)}")
    for name in FIELD_NAMES:
        v = payload[name]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise StreamError(f"stream message: field {name}: expected a number, got "
                              f"{str(v)[:20]!r}")
    _check_clock("stream message", payload)
    return payload


#: Latest ``t_s`` and ``tick`` a message may carry (a run is at most a day; the viewer's
#: time axis is in int64 nanoseconds).
_MAX_T_S = 2 * MAX_RUN_S
_MAX_TICK = 2**53


def _check_clock(what: str, payload: Mapping[str, Any]) -> None:
    """``t_s`` a finite time from 0 to :data:`_MAX_T_S`, ``tick`` an integer from 0."""
    t, tick = payload["t_s"], payload["tick"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not 0.0 <= t <= _MAX_T_S:
        raise StreamError(f"{what}: t_s: expected a time from 0 to {_MAX_T_S:g} s, got "
                          f"{str(t)[:20]!r}")
    if isinstance(tick, bool) or not isinstance(tick, int) or not 0 <= tick <= _MAX_TICK:
        raise StreamError(f"{what}: tick: expected an integer from 0, got {str(tick)[:20]!r}")


def _decode_event(data: bytes) -> dict[str, Any]:
    from aero_rt.runtime.events import EVENT_NAMES

    try:
        payload = msgpack.unpackb(data, raw=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise StreamError(f"event message: payload is not msgpack ({exc})") from None
    if not isinstance(payload, dict) or payload.get("schema") != SCHEMA_VERSION:
        raise StreamError(f"event message: expected a map of schema {SCHEMA_VERSION}")
    missing = [name for name in EVENT_NAMES if name not in payload]
    if missing or "event" not in payload:
        raise StreamError(f"event message: missing field(s) {', '.join(missing or ['event'])}")
    _check_clock("event message", payload)
    return payload


def format_counts(c: Mapping[str, int]) -> str:
    """The run summary's telemetry line from :meth:`Publisher.counts`.

    ``"telemetry: 1500 messages published (seq 0..1499, 3 events); 2 connections, 2
    subscriber handshakes, 1 refused, 2 disconnects; a subscriber's losses are counted by
    the subscriber, from seq"``; ``N not sent`` when some could not be handed to libzmq.
    """
    sent, events = c["sent"], c.get("events_sent", 0)
    span = f"seq 0..{sent - 1}" if sent else "none"
    text = f"telemetry: {sent} messages published ({span}" + (f", {events} events)" if events
                                                               else ")")
    if c.get("unsent"):
        text += f", {c['unsent']} not sent"
    text += (f"; {c['connects']} connection{'s' if c['connects'] != 1 else ''}, "
             f"{c['handshakes']} subscriber handshake{'s' if c['handshakes'] != 1 else ''}")
    if c.get("handshake_failures"):
        text += f", {c['handshake_failures']} refused"
    text += (f", {c['disconnects']} disconnect{'s' if c['disconnects'] != 1 else ''}; a "
             "subscriber's losses are counted by the subscriber, from seq")
    return text


class _SocketOwner:
    """Owns one ZeroMQ socket: ``close()`` (linger 0, idempotent) and context-manager use."""

    _sock: Any = None

    def close(self) -> None:
        """Close the socket; queued messages are discarded (linger 0). Idempotent."""
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

def io_thread_cpus(realtime: bool) -> frozenset[int] | None:
    """The CPUs for libzmq's I/O thread when the loop runs real-time and pinned: every CPU
    the process is not pinned to (``taskset -c 1 aero-rt run ...``), if the kernel lets a
    thread of this process run there; ``None`` otherwise (the I/O thread then inherits the
    process's CPUs, and stays at the normal policy: the loop's real-time policy is applied
    to the loop's own thread, after the sockets' threads exist).

    Checked by a short-lived thread that moves itself there (a cpuset may forbid those
    CPUs, and libzmq aborts on an affinity it cannot set).
    """
    if not realtime:
        return None
    n = os.cpu_count() or 1
    mine = os.sched_getaffinity(0)
    others = frozenset(range(n)) - mine
    if not others:
        return None
    result: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setaffinity(0, others)
            result.append(True)
        except OSError:
            result.append(False)

    t = threading.Thread(target=probe, name="aero-rt-cpu-probe")
    t.start()
    t.join()
    return others if result == [True] else None


#: Socket-monitor events the publisher counts, by counter name.
_MONITOR_EVENTS: dict[int, str] = {
    int(zmq.EVENT_ACCEPTED): "connects",
    int(zmq.EVENT_DISCONNECTED): "disconnects",
    int(zmq.EVENT_HANDSHAKE_SUCCEEDED): "handshakes",
    int(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL): "handshake_failures",
    int(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL): "handshake_failures",
    int(zmq.EVENT_HANDSHAKE_FAILED_AUTH): "handshake_failures",
}
_MONITOR_MASK = 0
for _ev in _MONITOR_EVENTS:
    _MONITOR_MASK |= _ev
#: The monitor is read between ticks at most this often, s, and at most
#: :data:`_MONITOR_MAX_READ` events each time; fully at :meth:`Publisher.counts` and close.
_MONITOR_EVERY_S = 0.25
_MONITOR_MAX_READ = 16
#: Largest frame accepted from a subscriber (subscriptions are a topic long): libzmq drops
#: the connection of a peer that sends more.
_MAX_IN_FRAME = 4096
_NOBLOCK, _SNDMORE = int(zmq.NOBLOCK), int(zmq.SNDMORE)


class Publisher:
    """Publishes one message per tick on a ZeroMQ PUB socket; never blocks the tick.

    libzmq does the fan-out in its own I/O thread, outside the GIL: one queue of
    ``sndhwm`` messages per subscriber, in front of its kernel socket buffer; a full queue
    drops the new message for that subscriber only, silently (a PUB socket never blocks
    and never reports it). So every message carries a sequence number, ``seq``, per topic
    from 0, and each reader counts its own gaps (:class:`Subscriber`, the Rerun bridge,
    PlotJuggler's ``seq`` series). The publisher counts what libzmq can tell it: the
    socket monitor's connects, disconnects, handshakes and failed handshakes. At
    :meth:`close` it sends an end-of-run message on :data:`END_TOPIC` (the count of tick
    and event messages sent), which tells a reader the run is over and what its tail gap is.

    Parameters
    ----------
    endpoint : str
        ``tcp://HOST:PORT`` (or ``ipc://``) to bind; port ``0`` or ``*`` picks a free one
        (:attr:`last_endpoint`). Off loopback only with ``curve_dir``: refused otherwise.
    sndhwm : int
        Messages queued per subscriber (``ZMQ_SNDHWM``).
    topic : bytes
        First frame of every tick message.
    curve_dir : str or Path, optional
        Keys of ``aero-rt keys DIR``: the stream becomes a CURVE server that admits only
        the client keys of ``DIR/authorized_clients`` (as the control socket,
        :func:`aero_rt.streams.curve.curve_server`).
    io_cpus : frozenset of int, optional
        CPUs for libzmq's I/O thread (:func:`io_thread_cpus`): set with
        ``ZMQ_THREAD_AFFINITY_CPU_ADD`` and ``ZMQ_THREAD_SCHED_POLICY`` = ``SCHED_OTHER``
        before the thread starts, so that connection traffic runs off the loop's CPU and
        below its real-time priority. (No ``ZMQ_THREAD_PRIORITY``: under ``SCHED_OTHER``
        libzmq turns it into a negative nice value, above the normal priority.)
    sndbuf_bytes : int
        Kernel send buffer per subscriber (``ZMQ_SNDBUF``; Linux doubles it): bounds what
        a stalled subscriber holds beyond its queue. 0 leaves it to the kernel.
    linger_s : float
        How long :meth:`close` lets the last messages (the end-of-run one among them)
        reach the subscribers.

    Attributes
    ----------
    sent, events_sent : int
        Tick and event messages handed to libzmq (the next ``seq`` of each topic).
    unsent : int
        Messages not handed to libzmq (not encodable, or the socket refused: never a full
        queue, which a PUB socket drops silently). The loop records it per tick as
        ``drops``.
    connects, disconnects, handshakes, handshake_failures : int
        The socket monitor's counts (read between ticks, see :meth:`counts`): TCP
        connections accepted, connections gone, ZeroMQ handshakes completed, and refused
        (a peer that is not ZeroMQ, a bad greeting, a CURVE key not allowed).

    Notes
    -----
    :meth:`publish` is one msgpack encoding and two non-blocking ``zmq_send`` calls of
    copied frames (no ``copy=False``: pyzmq's zero-copy sends start a garbage-collection
    thread in the process), plus, every :data:`_MONITOR_EVERY_S`, at most
    :data:`_MONITOR_MAX_READ` non-blocking reads of the monitor; no connection traffic
    reaches the calling thread. The monitor's queue is unbounded: libzmq's I/O thread
    blocks on a full monitor queue, which would stop the stream.
    """

    def __init__(
        self,
        endpoint: str,
        sndhwm: int = 1000,
        topic: bytes = DEFAULT_TOPIC,
        *,
        curve_dir: str | Path | None = None,
        io_cpus: frozenset[int] | None = None,
        sndbuf_bytes: int = 65536,
        linger_s: float = 0.5,
    ) -> None:
        if isinstance(sndhwm, bool) or not isinstance(sndhwm, int) or not 1 <= sndhwm <= 100_000:
            raise StreamError(
                f"telemetry sndhwm: expected an integer >= 1 and <= 100000, got {sndhwm!r}"
            )
        if not 1 <= len(topic) <= 255:
            raise StreamError(f"telemetry topic {topic!r}: expected 1 to 255 bytes")
        if not (math.isfinite(linger_s) and 0.0 <= linger_s <= 10.0):
            raise StreamError(f"telemetry linger_s: expected 0 to 10 s, got {linger_s!r}")
        scheme = endpoint.partition("://")[0]
        if scheme not in ("tcp", "ipc"):
            raise StreamError(
                f"telemetry endpoint '{endpoint}': expected tcp://HOST:PORT, e.g. "
                "tcp://127.0.0.1:9872"
            )
        if not is_loopback(endpoint) and curve_dir is None:
            raise StreamError(
                f"telemetry endpoint '{endpoint}': refusing to publish off loopback without "
                "CURVE keys (anyone reaching it could read every tick); bind "
                "tcp://127.0.0.1:PORT, or create keys with `aero-rt keys DIR` and set "
                "[telemetry] curve_dir"
            )

        raise_open_file_limit()  # every connection holds a descriptor of this process
        self.endpoint = endpoint
        self.topic = bytes(topic)
        self.sndhwm = int(sndhwm)
        self.io_cpus = io_cpus
        self.sent = 0
        self.events_sent = 0
        self.unsent = 0
        self.connects = self.disconnects = self.handshakes = self.handshake_failures = 0
        self.skipped_keys: list[tuple[Path, str]] = []
        self._last_timestamp = 0.0
        self._packer = msgpack.Packer(use_bin_type=True)
        ctx: zmq.Context[Any] = zmq.Context(io_threads=1)
        if io_cpus:  # before the first socket: the I/O thread starts with it
            for cpu in sorted(io_cpus):
                ctx.set(zmq.THREAD_AFFINITY_CPU_ADD, cpu)
            ctx.set(zmq.THREAD_SCHED_POLICY, os.SCHED_OTHER)
        self._ctx: zmq.Context[Any] | None = ctx
        self._auth: Any = None
        sock: zmq.Socket[Any] = ctx.socket(zmq.PUB)
        self._sock: zmq.Socket[Any] | None = sock
        self._mon: zmq.Socket[Any] | None = None
        try:
            sock.setsockopt(zmq.SNDHWM, self.sndhwm)
            sock.setsockopt(zmq.LINGER, round(linger_s * 1000))
            sock.setsockopt(zmq.MAXMSGSIZE, _MAX_IN_FRAME)
            sock.setsockopt(zmq.HANDSHAKE_IVL, HANDSHAKE_IVL_MS)
            if "[" in endpoint:  # an IPv6 address
                sock.setsockopt(zmq.IPV6, 1)
            if sndbuf_bytes > 0:
                sock.setsockopt(zmq.SNDBUF, int(sndbuf_bytes))
            if curve_dir is not None:
                self._auth, self.skipped_keys = curve_server(sock, curve_dir)
            address = f"inproc://aero-rt.telemetry.monitor.{id(self)}"
            sock.monitor(address, _MONITOR_MASK)
            mon: zmq.Socket[Any] = ctx.socket(zmq.PAIR)
            mon.setsockopt(zmq.RCVHWM, 0)  # unbounded: a full monitor queue blocks libzmq
            mon.setsockopt(zmq.LINGER, 0)
            mon.connect(address)
            self._mon = mon
            try:
                sock.bind(endpoint)
            except zmq.ZMQError as exc:
                raise StreamError(
                    f"telemetry endpoint '{endpoint}': cannot bind ({zmq_reason(exc)}); expected "
                    "a free endpoint: if another aero-rt run holds it, stop that run or give "
                    "this one its own (--pub tcp://127.0.0.1:PORT), or fly without the stream "
                    "(--no-telemetry)"
                ) from None
        except BaseException:
            self._teardown(0)
            raise
        self.last_endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._next_monitor_ns = 0
        self._monitor_ns = int(_MONITOR_EVERY_S * 1e9)

    # ------------------------------------------------------------------ counters
    @property
    def drops(self) -> int:
        """Messages not handed to libzmq (:attr:`unsent`); losses at a subscriber's full
        queue are counted by the subscriber, from ``seq``."""
        return self.unsent

    @property
    def connected(self) -> int:
        """Connections open now, from the monitor (reads it: not for the tick)."""
        self._read_monitor(None)
        return self.connects - self.disconnects

    def counts(self) -> dict[str, int]:
        """Every counter by name, for the run summary (reads the whole monitor queue)."""
        self._read_monitor(None)
        return {
            "sent": self.sent, "events_sent": self.events_sent, "unsent": self.unsent,
            "connects": self.connects, "disconnects": self.disconnects,
            "handshakes": self.handshakes, "handshake_failures": self.handshake_failures,
        }

    def _read_monitor(self, limit: int | None) -> None:
        mon = self._mon
        if mon is None:
            return
        n = 0
        while limit is None or n < limit:
            try:
                frames = mon.recv_multipart(_NOBLOCK)
            except zmq.ZMQError:  # zmq.Again: nothing queued
                return
            n += 1
            if len(frames[0]) >= 2:
                name = _MONITOR_EVENTS.get(frames[0][0] | frames[0][1] << 8)
                if name is not None:
                    setattr(self, name, getattr(self, name) + 1)

    # ------------------------------------------------------------------ the tick's call
    def publish(self, row: Any, extra: Mapping[str, Any] | None = None) -> bool:
        """Send one tick without blocking (``seq`` = :attr:`sent`).

        Parameters
        ----------
        row : numpy.void or Mapping
            The tick record (see :func:`encode_payload`).
        extra : Mapping, optional
            ``rt_policy``, ``tripped``, ``trip_reason``, ``period_s``.

        Returns
        -------
        bool
            ``True`` if libzmq took it (whether a subscriber's queue then had room is the
            subscriber's to count), ``False`` if it could not be encoded or sent, or the
            stream is closed (counted in :attr:`unsent`).
        """
        sock = self._sock
        if sock is None:
            return False
        if self._mon is not None:
            now = time.monotonic_ns()
            if now >= self._next_monitor_ns:
                self._next_monitor_ns = now + self._monitor_ns
                self._read_monitor(_MONITOR_MAX_READ)
        try:
            payload = encode_payload(row, extra, seq=self.sent)
            data = self._packer.pack(payload)
        except (TypeError, ValueError, OverflowError, KeyError):
            self._packer.reset()
            self.unsent += 1
            return False
        self._last_timestamp = payload["timestamp"]
        return self._send(self.topic, data, tick=True)

    def publish_event(self, payload: Mapping[str, Any]) -> bool:
        """Send one event (:func:`aero_rt.runtime.events.encode_event`: its ``seq`` is the event's
        number in the run) on :data:`EVENT_TOPIC`, without blocking.

        Parameters
        ----------
        payload : Mapping
            The event's columns; ``schema`` and ``t_mono`` are added.

        Returns
        -------
        bool
            As :meth:`publish`.
        """
        if self._sock is None:
            return False
        body = {"schema": SCHEMA_VERSION, "t_mono": time.monotonic(), **payload}
        try:
            data = self._packer.pack(body)
        except (TypeError, ValueError, OverflowError):
            self._packer.reset()
            self.unsent += 1
            return False
        return self._send(EVENT_TOPIC, data, tick=False)

    def _send(self, topic: bytes, data: bytes, *, tick: bool) -> bool:
        sock = self._sock
        assert sock is not None
        try:
            sock.send(topic, _NOBLOCK | _SNDMORE)
            sock.send(data, _NOBLOCK)
        except zmq.ZMQError:
            self.unsent += 1
            return False
        if tick:
            self.sent += 1
        else:
            self.events_sent += 1
        return True

    def end_payload(self) -> dict[str, Any]:
        """The end-of-run message's payload: ``timestamp`` (the last tick's), ``t_mono``,
        ``sent`` and ``events_sent`` (so a reader knows the ``seq`` it should have reached
        on each topic)."""
        return {"schema": SCHEMA_VERSION, "timestamp": self._last_timestamp,
                "t_mono": time.monotonic(), "end": True, "sent": self.sent,
                "events_sent": self.events_sent}

    def close(self) -> None:
        """Send the end-of-run message (:data:`END_TOPIC`), read the monitor, close; the
        last messages get ``linger_s`` to reach the subscribers. Idempotent."""
        sock = self._sock
        if sock is None:
            return
        with contextlib.suppress(zmq.ZMQError, TypeError, ValueError):
            sock.send(END_TOPIC, _NOBLOCK | _SNDMORE)
            sock.send(self._packer.pack(self.end_payload()), _NOBLOCK)
        self._read_monitor(None)
        self._teardown(None)

    def _teardown(self, linger_ms: int | None) -> None:
        if self._sock is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._sock.disable_monitor()
            self._sock.close(linger=linger_ms)
            self._sock = None
        if self._mon is not None:
            self._mon.close(linger=0)
            self._mon = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._ctx is not None:
            self._ctx.term()  # waits for the linger of what is still queued
            self._ctx = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StreamGaps:
    """What a reader of the stream missed, from the sequence numbers (``seq``, per topic).

    Feed it every decoded message (:meth:`count`) and the end-of-run message
    (:meth:`finish`). A reader counts from the first ``seq`` it gets: messages sent before
    it joined are not losses.

    Attributes
    ----------
    received : int
        Tick messages received in this run.
    lost : int
        Tick messages of this run that never arrived: each jump of ``seq`` past the next
        expected one, and, once the end-of-run message has come, the ticks sent after the
        last one received.
    lost_total : int
        ``lost`` summed over every run seen.
    runs : int
        Runs seen (a new one: ``seq`` going back, or a message after an end-of-run one).
    events_lost : int
        Event messages that never arrived (from the events' ``seq``).
    ended : bool
        The end-of-run message of the current run has come (:attr:`end` holds it).
    """

    def __init__(self) -> None:
        self.received = self.lost = self.lost_total = self.runs = self.events_lost = 0
        self.ended = False
        self.end: dict[str, Any] | None = None
        self._next: int | None = None  # seq expected next on the tick topic (None: none yet)
        self._next_event: int | None = None

    def _new_run(self) -> None:
        self.runs += 1
        self.received = self.lost = 0
        self.ended, self.end = False, None
        self._next = self._next_event = None

    def count(self, msg: Mapping[str, Any]) -> int:
        """Count one decoded message; returns the tick messages lost just before it."""
        if self.ended or not self.runs:  # the first message, or one after the end: a run
            self._new_run()
        seq = msg.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            return 0
        if "event" in msg:
            if self._next_event is not None and seq > self._next_event:
                self.events_lost += seq - self._next_event
            self._next_event = seq + 1
            return 0
        gap = 0
        if self._next is not None:
            if seq < self._next:  # seq went back: the publisher restarted
                self._new_run()
            else:
                gap = seq - self._next
        self.lost += gap
        self.lost_total += gap
        self._next = seq + 1
        self.received += 1
        return gap

    def finish(self, payload: Mapping[str, Any]) -> int:
        """The end-of-run message (:meth:`Publisher.end_payload`): count the tail gap (the
        ticks sent after the last one received), then :attr:`ended`; returns the tail."""
        if self.ended:  # a second end: a run of which nothing came
            self._new_run()
        tail = 0
        sent = payload.get("sent")
        if isinstance(sent, int) and not isinstance(sent, bool) and self._next is not None:
            tail = max(0, sent - self._next)
            self.lost += tail
            self.lost_total += tail
        events = payload.get("events_sent")
        if isinstance(events, int) and self._next_event is not None:
            self.events_lost += max(0, events - self._next_event)
        self.ended, self.end = True, dict(payload)
        return tail


class Subscriber(_SocketOwner):
    """Reads the stream: a SUB socket that connects (and reconnects) to a publisher, and
    counts the messages lost on the way from their sequence numbers.

    Parameters
    ----------
    endpoint : str
        The publisher's endpoint, e.g. ``tcp://127.0.0.1:9872``. ZeroMQ connects in the
        background and reconnects after the publisher restarts.
    topic : bytes
        Subscription prefix.
    rcvhwm : int
        Receive high-water mark: bounds the memory held for a reader that falls behind.
    events : bool
        Subscribe to :data:`EVENT_TOPIC` too: event messages (with an ``event`` key) then
        come in the same batches, in stream order.
    curve_dir : str or Path, optional
        Keys of ``aero-rt keys DIR`` (``client.key_secret``, ``server.key``): connect to a
        publisher with CURVE (:func:`aero_rt.streams.curve.curve_client`).
    rcvbuf_bytes : int
        Kernel receive buffer (``ZMQ_RCVBUF``); 0 leaves it to the kernel, whose autotuning
        lets it grow to megabytes (seconds of a 1 kHz stream in flight).

    Attributes
    ----------
    gaps : StreamGaps
        Messages received and lost on the way, from the sequence numbers; the end of the run.
    malformed : int
        Messages skipped because they do not follow the schema.
    """

    def __init__(
        self,
        endpoint: str,
        topic: bytes = DEFAULT_TOPIC,
        rcvhwm: int = 10000,
        *,
        events: bool = False,
        curve_dir: str | Path | None = None,
        rcvbuf_bytes: int = 0,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.topic = bytes(topic)
        self.malformed = 0
        self.gaps = StreamGaps()
        ctx = context or zmq.Context.instance()
        sock: zmq.Socket[Any] = ctx.socket(zmq.SUB)
        try:
            sock.setsockopt(zmq.RCVHWM, int(rcvhwm))
            sock.setsockopt(zmq.LINGER, 0)
            if rcvbuf_bytes > 0:
                sock.setsockopt(zmq.RCVBUF, int(rcvbuf_bytes))
            # retry every 10 ms without back-off, so a reader started before the loop joins
            # within a tick of the publisher binding (messages before that: slow joiner)
            sock.setsockopt(zmq.RECONNECT_IVL, 10)
            sock.setsockopt(zmq.RECONNECT_IVL_MAX, 0)
            sock.setsockopt(zmq.SUBSCRIBE, self.topic)
            sock.setsockopt(zmq.SUBSCRIBE, END_TOPIC)
            if events:
                sock.setsockopt(zmq.SUBSCRIBE, EVENT_TOPIC)
            if curve_dir is not None:

                curve_client(sock, curve_dir)
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise StreamError(
                f"telemetry endpoint '{endpoint}': cannot connect ({zmq_reason(exc)}); expected "
                "an endpoint such as tcp://127.0.0.1:9872"
            ) from None
        except BaseException:
            sock.close(linger=0)
            raise
        self._sock: zmq.Socket[Any] | None = sock

    def recv_batch(self, max_messages: int = 1000, timeout_s: float = 0.1) -> list[dict[str, Any]]:
        """Wait up to ``timeout_s`` for the first message, then take what is queued; stops
        early at an end-of-run message (``gaps.ended``; it is not returned).

        Malformed messages are skipped and counted in :attr:`malformed`.
        """
        sock = self._sock
        if sock is None:
            return []
        out: list[dict[str, Any]] = []
        if not sock.poll(max(0, math.ceil(timeout_s * 1000.0)), zmq.POLLIN):
            return out
        while len(out) < max_messages:
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            if len(frames) == 2 and frames[0] == END_TOPIC:
                end = _decode_end(frames[1])
                if end is None:
                    self.malformed += 1
                    continue
                self.gaps.finish(end)
                break
            try:
                msg = decode_message(frames, self.topic)
            except StreamError:
                self.malformed += 1
                continue
            self.gaps.count(msg)
            out.append(msg)
        return out

    def recv_until(self, n: int, timeout_s: float) -> list[dict[str, Any]]:
        """Collect messages until ``n`` have arrived, the run has ended or ``timeout_s`` has
        passed."""
        deadline = time.monotonic() + timeout_s
        out: list[dict[str, Any]] = []
        while len(out) < n and not self.gaps.ended:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            out.extend(self.recv_batch(n - len(out), min(left, 0.1)))
        return out


def _decode_end(data: bytes) -> dict[str, Any] | None:
    """An end-of-run payload, or ``None`` if it is not one."""
    try:
        payload = msgpack.unpackb(data, raw=False)
    except (ValueError, msgpack.UnpackException):
        return None
    if not isinstance(payload, dict) or payload.get("schema") != SCHEMA_VERSION:
        return None
    if not isinstance(payload.get("sent"), int):
        return None
    return payload
