"""The live telemetry stream: one ZeroMQ message per tick, out of the loop, never blocking it.

Wire format (written down field by field in ``docs/telemetry.md``): two frames
``[topic, msgpack(payload)]``; the payload is a map holding ``schema``
(:data:`aero_rt.record.SCHEMA_VERSION`), a numeric ``timestamp`` in seconds (the tick's
``t_s``, the field PlotJuggler's ZMQ subscriber can take its time from), ``t_mono`` (the
publish time on the machine's monotonic clock, which never goes back when the loop
restarts), every field of
:data:`aero_rt.record.FIELDS` under its own name, and the loop's state
``rt_policy``, ``tripped`` and ``trip_reason`` (:data:`EXTRA_FIELDS`).

:class:`Publisher` serves the stream to every subscriber with a queue of its own (ZeroMQ's
wire protocol on a plain non-blocking TCP listener, so any ZeroMQ SUB socket reads it): a
stalled subscriber loses its own newest messages and nobody else's, and every message that
does not reach a subscriber is counted by cause (full queue, subscriber gone, discarded at
close), as are the messages published with nobody subscribed. It binds loopback only.

:class:`Subscriber` is the matching reader, used by the Rerun bridge
(:mod:`aero_rt.viewer`) and the tests.

Events (:mod:`aero_rt.events`: disturbances and accepted control requests) go on a topic
of their own, :data:`EVENT_TOPIC`, one message each, right after the message of the tick
that accepted them (:meth:`Publisher.publish_event`); a reader subscribed to the tick topic
alone never sees them.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import ipaddress
import math
import os
import select
import socket
import struct
import time
from collections.abc import Mapping
from typing import Any, Self

import msgpack
import numpy as np
import zmq

from aero_rt.errors import AeroRtError
from aero_rt.model.config import MAX_RUN_S
from aero_rt.record import FIELD_NAMES, FIELDS, SCHEMA_VERSION

__all__ = [
    "DEFAULT_TOPIC",
    "EVENT_TOPIC",
    "EXTRA_FIELDS",
    "HEADER_FIELDS",
    "STREAM_FIELDS",
    "Publisher",
    "StreamError",
    "Subscriber",
    "decode_message",
    "encode_payload",
    "format_counts",
    "is_loopback",
    "zmq_reason",
]

DEFAULT_TOPIC = b"aero.tick"
#: The topic of event messages (:func:`aero_rt.events.encode_event` payloads).
EVENT_TOPIC = b"aero.event"

#: Fields that precede the record fields in every message: (name, type, unit, description).
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("schema", "int", "", "stream schema version (aero_rt.record.SCHEMA_VERSION)"),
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


def encode_payload(row: Any, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The payload map of one tick: header, every record field, then the loop state.

    Parameters
    ----------
    row : numpy.void or Mapping
        One element of a :data:`aero_rt.record.RECORD_DTYPE` buffer, or a mapping with
        every name of :data:`aero_rt.record.FIELD_NAMES`.
    extra : Mapping, optional
        ``rt_policy``, ``tripped``, ``trip_reason``, ``period_s`` (missing ones get their
        defaults: ``"none"``, false, ``""``, 0.0: not known). Other keys are carried too.

    Returns
    -------
    dict
        Plain Python values (float, int, bool, str), ready for msgpack.
    """
    if isinstance(row, np.void):
        values = row.item()
        payload: dict[str, Any] = {"schema": SCHEMA_VERSION, "timestamp": float(values[_T_INDEX]),
                                   "t_mono": time.monotonic()}
        payload.update(zip(FIELD_NAMES, values, strict=True))
    else:
        payload = {"schema": SCHEMA_VERSION, "timestamp": float(row["t_s"]),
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
    (:data:`aero_rt.events.EVENT_FIELDS`) instead; its payload holds ``event`` (the kind).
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
    from aero_rt.events import EVENT_NAMES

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
    """The run summary's telemetry line from :meth:`Publisher.counts`: every cause of a
    drop that happened, and only those.

    ``"telemetry: 1500 messages published (3 events), none dropped for a subscriber; 12
    with no subscriber"`` or ``"... 40 dropped for a subscriber: 30 at a full queue (a
    slow subscriber), 10 still queued at close (discarded); 5 still in the kernel at close
    (delivered if the subscriber reads on)"``.
    """
    dropped = c["dropped_slow"] + c["dropped_gone"] + c["dropped_at_close"]
    events = c.get("events_sent", 0)
    text = f"telemetry: {c['sent']} messages published" + (f" ({events} events)" if events
                                                           else "")
    if dropped:
        causes = [f"{n} {what}" for n, what in (
            (c["dropped_slow"], "at a full queue (a slow subscriber)"),
            (c["dropped_gone"], "queued for a subscriber that left"),
            (c["dropped_at_close"], "still queued at close (discarded)")) if n]
        text += f", {dropped} dropped for a subscriber: {', '.join(causes)}"
    else:
        text += ", none dropped for a subscriber"
    if c["in_kernel_at_close"]:
        text += (f"; {c['in_kernel_at_close']} still in the kernel at close (delivered if the "
                 "subscriber reads on)")
    if c["no_subscriber"]:
        text += f"; {c['no_subscriber']} with no subscriber"
    return text


def zmq_reason(exc: zmq.ZMQError) -> str:
    """The OS reason of a ZeroMQ error, without pyzmq's address suffix."""
    return os.strerror(exc.errno) if exc.errno else str(exc)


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


#: ZMTP 3.0 greeting of a NULL-mechanism server (RFC 23): signature, version 3.0, "NULL",
#: as-server 0, filler.
_GREETING = b"\xff" + bytes(8) + b"\x7f" + bytes((3, 0)) + b"NULL".ljust(20, b"\0") + bytes(32)
_READY_BODY = b"\x05READY" + bytes((11,)) + b"Socket-Type" + struct.pack(">I", 3) + b"PUB"
_READY = bytes((0x04, len(_READY_BODY))) + _READY_BODY
#: Peers allowed to talk to the stream: ZeroMQ SUB and XSUB sockets.
_SUB_TYPES = (b"SUB", b"XSUB")
#: Largest frame accepted from a subscriber (subscriptions are a topic long).
_MAX_IN_FRAME = 4096
#: Bytes read from one subscriber per publish at most (a chatty peer cannot stretch a tick).
_MAX_READ = 4096
#: A connection that has not finished its handshake after this long is closed, s.
_HANDSHAKE_S = 5.0
#: Subscriptions one subscriber may hold (a SUB sends one per topic it asked for).
_MAX_SUBS = 64
#: Connections accepted per publish at most.
_MAX_ACCEPT = 8
#: Messages handed to the kernel in one sendmsg call at most.
_MAX_IOV = 64
#: End offsets remembered per subscriber to count what the kernel still holds at close.
_MAX_TRACKED = 1 << 16
_SIOCOUTQ = 0x5411  # Linux: bytes in a socket's send queue not yet acknowledged by the peer


def _frame(body: bytes, more: bool) -> bytes:
    if len(body) <= 255:
        return bytes((1 if more else 0, len(body))) + body
    return bytes((3 if more else 2,)) + struct.pack(">Q", len(body)) + body


def _tcp_address(endpoint: str) -> tuple[int, tuple[Any, ...]]:
    """``tcp://HOST:PORT`` -> (address family, bind address); port ``0`` or ``*``: any."""
    rest = endpoint.partition("://")[2]
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise StreamError(
            f"telemetry endpoint '{endpoint}': expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:9872"
        )
    host = host.split(";")[-1].strip("[]")
    if host in ("lo", "localhost"):
        host = "127.0.0.1"
    try:
        port = 0 if port_text == "*" else int(port_text)
        if not 0 <= port <= 65535:
            raise ValueError
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise StreamError(
            f"telemetry endpoint '{endpoint}': expected tcp://HOST:PORT with a loopback address "
            "and a port number, e.g. tcp://127.0.0.1:9872"
        ) from None
    if addr.version == 6:
        return socket.AF_INET6, (str(addr), port, 0, 0)
    return socket.AF_INET, (str(addr), port)


def is_loopback(endpoint: str) -> bool:
    """True for ``tcp://`` on a loopback address or ``lo``, and for ``ipc://``/``inproc://``."""
    scheme, sep, rest = endpoint.partition("://")
    if not sep:
        return False
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    host, _, _port = rest.rpartition(":")
    host = host.split(";")[-1]  # "tcp://src;dst:port" form: the bind side is after ';'
    host = host.strip("[]")
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Peer:
    """One subscriber connection: its handshake, subscriptions and its own bounded queue."""

    __slots__ = ("dropped", "ends", "fd", "greeted", "head_sent", "live", "out_bytes", "queue",
                 "rbuf", "since", "sock", "subs")

    def __init__(self, sock: socket.socket, now: float) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.rbuf = bytearray()
        self.greeted = False  # its 64-byte ZMTP greeting received
        self.live = False  # greeting and READY received, a SUB or XSUB
        self.since = now
        self.subs: list[bytes] = []
        self.queue: collections.deque[bytes] = collections.deque()
        self.head_sent = 0  # bytes of queue[0] already in the kernel
        self.dropped = 0
        self.out_bytes = 0  # bytes handed to the kernel so far
        self.ends: collections.deque[int] = collections.deque(maxlen=_MAX_TRACKED)


class Publisher:
    """Publishes one message per tick to every subscriber, each with its own queue; never
    blocks, and counts every message that does not reach a subscriber, by cause.

    The stream speaks ZeroMQ's wire protocol (ZMTP 3.0, NULL mechanism, a PUB socket) on a
    plain non-blocking TCP listener, so any ZeroMQ SUB socket (PlotJuggler's, the viewer's,
    :class:`Subscriber`) reads it unchanged. It does the fan-out itself instead of a ZeroMQ
    XPUB socket because XPUB cannot do both things the loop needs: with ``XPUB_NODROP`` a
    single stalled subscriber's full queue refuses the message for *every* subscriber (a
    healthy viewer starved), and without it drops are silent, per subscriber. Here each
    subscriber has a queue of at most ``sndhwm`` messages in front of its kernel socket
    buffer; a full queue drops the new message for that subscriber only, and counts it.

    Parameters
    ----------
    endpoint : str
        ``tcp://HOST:PORT`` to bind on a loopback address (``127.0.0.1``, ``[::1]``,
        ``localhost``); port ``0`` or ``*`` picks a free one (:attr:`last_endpoint`). The
        stream has no authentication, so any other address is refused (an SSH tunnel
        carries it off the machine).
    sndhwm : int
        Messages queued per subscriber, in front of the kernel's socket buffer.
    topic : bytes
        First frame of every message.
    max_subscribers : int
        Connections served at once; more are accepted and closed at once (counted in
        :attr:`refused_connections`).
    sndbuf_bytes : int
        Kernel send buffer per subscriber (``SO_SNDBUF``; Linux doubles it), which bounds
        what a stalled subscriber holds beyond its queue: with the default 64 KiB, some 300
        messages (left to the kernel's autotuning it grew to 4 MB, 10 000 messages, 3 min
        at 50 Hz before the first drop). 0 leaves it to the kernel.
    handshake_s : float
        A connection that has not finished the ZeroMQ handshake within this long is
        closed (counted in :attr:`bad_peers`): idle connections cannot hold descriptors.
    serve_every_s : float
        Wall time between two services of the sockets (accepting connections, reading
        subscriptions, handing queued messages to the kernel); 0: on every
        :meth:`publish`. A lockstep run, whose ticks come tens of microseconds apart, serves
        every millisecond (:data:`aero_rt.loop.LOCKSTEP_SERVE_S`): every tick is still
        queued, in order, for every subscriber, and the queues move in bursts.
    context : zmq.Context, optional
        Unused (the stream needs no ZeroMQ context); accepted for compatibility.

    Attributes
    ----------
    sent : int
        Tick messages published (every call of :meth:`publish` that encoded a message).
    events_sent : int
        Event messages published (:meth:`publish_event`); their drops are counted with the
        ticks' below.
    drops : int
        Messages that did not reach a subscriber that was there, summed over subscribers:
        ``dropped_slow + dropped_gone + dropped_at_close``. The loop records it per tick.
    dropped_slow : int
        Dropped because that subscriber's queue was full (it reads slower than 50 Hz).
    dropped_gone : int
        Queued for a subscriber that disconnected before they were sent.
    dropped_at_close : int
        Still queued (not yet in the kernel) when the stream closed, after one last
        non-blocking flush: discarded.
    in_kernel_at_close : int
        Messages fully handed to the kernel but not yet acknowledged by the subscriber's
        side when the stream closed: the kernel still delivers them if the subscriber reads
        on (counted apart: not lost unless it never reads).
    no_subscriber : int
        Messages published while no subscriber was subscribed (nobody to lose them).
    refused_connections, bad_peers : int
        Connections closed because :attr:`max_subscribers` were connected, and because
        they did not follow the protocol (not a SUB, no handshake within 5 s, frames over
        4 KiB, more than 64 subscriptions).

    Notes
    -----
    Real-time safe in the ros2_control sense: :meth:`publish` does a bounded amount of
    non-blocking socket work (one ``poll``, at most 8 accepts, one read per readable
    subscriber, per subscriber with something queued one ``sendmsg`` of up to 64 messages,
    repeated while the kernel takes them all: at most ``sndhwm / 64``) and returns
    ``False`` instead of waiting. Queued messages move to the kernel on each call (each
    ``serve_every_s``), so the loop's tick drives the stream; :meth:`flush` does the same
    between ticks.
    """

    def __init__(
        self,
        endpoint: str,
        sndhwm: int = 1000,
        topic: bytes = DEFAULT_TOPIC,
        *,
        max_subscribers: int = 32,
        sndbuf_bytes: int = 65536,
        handshake_s: float = _HANDSHAKE_S,
        serve_every_s: float = 0.0,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        if not (math.isfinite(serve_every_s) and 0.0 <= serve_every_s <= 1.0):
            raise StreamError(f"telemetry serve_every_s: expected 0 to 1 s, got {serve_every_s!r}")
        self._serve_ns = int(serve_every_s * 1e9)
        self._next_serve_ns = 0
        if isinstance(sndhwm, bool) or not isinstance(sndhwm, int) or not 1 <= sndhwm <= 100_000:
            raise StreamError(
                f"telemetry sndhwm: expected an integer >= 1 and <= 100000, got {sndhwm!r}"
            )
        if not 1 <= len(topic) <= 255:
            raise StreamError(f"telemetry topic {topic!r}: expected 1 to 255 bytes")
        self.endpoint = endpoint
        self.topic = bytes(topic)
        self.sndhwm = int(sndhwm)
        self.max_subscribers = int(max_subscribers)
        self.sndbuf_bytes = int(sndbuf_bytes)
        self.handshake_s = float(handshake_s)
        self.sent = 0
        self.dropped_slow = 0
        self.dropped_gone = 0
        self.dropped_at_close = 0
        self.in_kernel_at_close = 0
        self.no_subscriber = 0
        self.refused_connections = 0
        self.bad_peers = 0
        self._peers: dict[int, _Peer] = {}
        self._topic_frame = _frame(self.topic, more=True)
        self._event_frame = _frame(EVENT_TOPIC, more=True)
        self.events_sent = 0
        self._packer = msgpack.Packer(use_bin_type=True)
        scheme = endpoint.partition("://")[0]
        if scheme != "tcp":
            raise StreamError(
                f"telemetry endpoint '{endpoint}': expected tcp://HOST:PORT on loopback, e.g. "
                "tcp://127.0.0.1:9872"
            )
        if not is_loopback(endpoint):
            raise StreamError(
                f"telemetry endpoint '{endpoint}': refusing to publish off loopback (the stream "
                "has no authentication: anyone reaching it could read every tick and load the "
                "loop with connections); bind tcp://127.0.0.1:PORT and carry it with an SSH "
                "tunnel (ssh -L 9872:127.0.0.1:9872 lab-pc)"
            )
        family, address = _tcp_address(endpoint)
        listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(address)
            listener.listen(64)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            raise StreamError(
                f"telemetry endpoint '{endpoint}': cannot bind ({exc.strerror}); expected a free "
                "endpoint such as tcp://127.0.0.1:9872 (is another aero-rt run using it?)"
            ) from None
        self._listener: socket.socket | None = listener
        host, port = listener.getsockname()[:2]
        self.last_endpoint = f"tcp://[{host}]:{port}" if family == socket.AF_INET6 else (
            f"tcp://{host}:{port}")
        self._poller = select.poll()
        self._poller.register(listener.fileno(), select.POLLIN)

    # ------------------------------------------------------------------ counters
    @property
    def drops(self) -> int:
        """Messages lost for subscribers that were there (see the class docstring)."""
        return self.dropped_slow + self.dropped_gone + self.dropped_at_close

    @property
    def connections(self) -> int:
        """Connections open now (subscribed or not, handshake done or not)."""
        return len(self._peers)

    @property
    def subscribers(self) -> int:
        """Subscribers connected and subscribed to :attr:`topic` now."""
        return sum(1 for p in self._peers.values() if self._wants(p))

    def per_subscriber(self) -> list[dict[str, Any]]:
        """Each connection now: its address, whether it is subscribed, its queue length
        and the messages dropped for it at a full queue."""
        out = []
        for p in self._peers.values():
            try:
                host, port = p.sock.getpeername()[:2]
                address = f"{host}:{port}"
            except OSError:
                address = "?"
            out.append({"address": address, "subscribed": self._wants(p),
                        "queued": len(p.queue), "dropped": p.dropped})
        return out

    def counts(self) -> dict[str, int]:
        """Every counter by name, for the run summary."""
        return {
            "sent": self.sent, "events_sent": self.events_sent,
            "no_subscriber": self.no_subscriber,
            "dropped_slow": self.dropped_slow, "dropped_gone": self.dropped_gone,
            "dropped_at_close": self.dropped_at_close,
            "in_kernel_at_close": self.in_kernel_at_close,
            "refused_connections": self.refused_connections, "bad_peers": self.bad_peers,
        }

    # ------------------------------------------------------------------ the tick's call
    def publish(self, row: Any, extra: Mapping[str, Any] | None = None) -> bool:
        """Send one tick to every subscriber without blocking.

        Parameters
        ----------
        row : numpy.void or Mapping
            The tick record (see :func:`encode_payload`).
        extra : Mapping, optional
            ``rt_policy``, ``tripped``, ``trip_reason``.

        Returns
        -------
        bool
            ``True`` if every subscriber got it queued (or there was none), ``False`` if it
            was dropped for at least one subscriber whose queue was full (counted in
            :attr:`dropped_slow`, once per such subscriber), or could not be encoded or the
            stream is closed.
        """
        if self._listener is None:
            return False
        serve = self._due()
        if serve:
            self._service()
        elif not self._peers:  # between services, nobody connected: counted, not encoded
            self.sent += 1
            self.no_subscriber += 1
            return True
        hwm = self.sndhwm
        if all(len(p.queue) >= hwm for p in self._peers.values() if self._wants(p)):
            # nobody to take it (no subscriber, or every queue full): counted as sent and as
            # dropped (or unheard) by _queue, but not encoded, a lockstep run's main cost
            self.sent += 1
            return self._queue(b"", self.topic, serve)
        try:
            data = self._topic_frame + _frame(self._packer.pack(encode_payload(row, extra)), False)
        except (TypeError, ValueError, OverflowError):
            self._packer.reset()
            return False
        self.sent += 1
        return self._queue(data, self.topic, serve)

    def _due(self) -> bool:
        """Whether the sockets are to be served now (:attr:`serve_every_s`)."""
        if not self._serve_ns:
            return True
        now = time.monotonic_ns()
        if now < self._next_serve_ns:
            return False
        self._next_serve_ns = now + self._serve_ns
        return True

    def publish_event(self, payload: Mapping[str, Any]) -> bool:
        """Send one event (:func:`aero_rt.events.encode_event`) on :data:`EVENT_TOPIC`,
        without blocking, to the subscribers of that topic; drops are counted as for ticks.

        Parameters
        ----------
        payload : Mapping
            The event's columns; ``schema`` and ``t_mono`` are added.

        Returns
        -------
        bool
            As :meth:`publish`.
        """
        if self._listener is None:
            return False
        body = {"schema": SCHEMA_VERSION, "t_mono": time.monotonic(), **payload}
        try:
            data = self._event_frame + _frame(self._packer.pack(body), False)
        except (TypeError, ValueError, OverflowError):
            self._packer.reset()
            return False
        self.events_sent += 1
        return self._queue(data, EVENT_TOPIC)

    def _queue(self, data: bytes, topic: bytes, flush: bool = True) -> bool:
        ok = True
        anyone = False
        for peer in self._peers.values():
            if not self._wants(peer, topic):
                continue
            anyone = True
            if len(peer.queue) >= self.sndhwm:
                peer.dropped += 1
                self.dropped_slow += 1
                ok = False
            else:
                peer.queue.append(data)
        if not anyone and topic == self.topic:
            self.no_subscriber += 1
        if flush:
            self._flush_all()
        return ok

    def flush(self) -> None:
        """Serve connections and hand queued messages to the kernel, without blocking (what
        :meth:`publish` does before and after queueing; for use between ticks)."""
        if self._listener is not None:
            self._service()
            self._flush_all()

    def close(self) -> None:
        """One last non-blocking flush, then close; what is still queued is counted in
        :attr:`dropped_at_close`, what the kernel holds unread in
        :attr:`in_kernel_at_close`. Idempotent."""
        if self._listener is None:
            return
        self._flush_all()
        for peer in list(self._peers.values()):
            self.dropped_at_close += len(peer.queue)
            self.in_kernel_at_close += self._unacked(peer)
            peer.queue.clear()
            self._drop_peer(peer)
        self._listener.close()
        self._listener = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _wants(self, peer: _Peer, topic: bytes | None = None) -> bool:
        t = self.topic if topic is None else topic
        return peer.live and any(t.startswith(s) for s in peer.subs)

    def _service(self) -> None:
        """Accept, read handshakes and subscriptions, close dead or stuck connections."""
        assert self._listener is not None
        now = time.monotonic()
        events = self._poller.poll(0)
        for fd, ev in events:
            if fd == self._listener.fileno():
                self._accept(now)
                continue
            peer = self._peers.get(fd)
            if peer is None:
                continue
            if ev & (select.POLLIN | select.POLLHUP | select.POLLERR):
                self._read(peer)
        for peer in [p for p in self._peers.values()
                     if not p.live and now - p.since > self.handshake_s]:
            self.bad_peers += 1
            self._drop_peer(peer)

    def _accept(self, now: float) -> None:
        assert self._listener is not None
        for _ in range(_MAX_ACCEPT):
            try:
                conn, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. EMFILE: leave it in the backlog for a later tick
                return
            if len(self._peers) >= self.max_subscribers:
                self.refused_connections += 1
                conn.close()
                continue
            conn.setblocking(False)
            with contextlib.suppress(OSError):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self.sndbuf_bytes > 0:
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf_bytes)
            peer = _Peer(conn, now)
            try:
                conn.send(_GREETING + _READY)  # 90 bytes into an empty buffer: all of it
            except OSError:
                conn.close()
                continue
            self._peers[peer.fd] = peer
            self._poller.register(peer.fd, select.POLLIN)

    def _read(self, peer: _Peer) -> None:
        try:
            data = peer.sock.recv(_MAX_READ)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:  # the subscriber went away
            self._gone(peer)
            return
        peer.rbuf += data
        if not self._parse(peer):
            self.bad_peers += 1
            self._gone(peer)

    def _parse(self, peer: _Peer) -> bool:
        """Consume the greeting, then complete frames of ``peer.rbuf``; False on a
        protocol violation."""
        buf = peer.rbuf
        if not peer.greeted:
            if len(buf) >= 10 and (buf[0] != 0xFF or not buf[9] & 1):
                return False  # no ZMTP signature
            if len(buf) < 64:
                return True
            if buf[10] < 3 or bytes(buf[12:32]).rstrip(b"\0") != b"NULL":
                return False  # ZMTP < 3, or a security mechanism this stream does not offer
            del buf[:64]
            peer.greeted = True
        pos = 0
        while len(buf) - pos >= 2:
            flags = buf[pos]
            if flags & 0x02:
                if len(buf) - pos < 9:
                    break
                size = struct.unpack_from(">Q", buf, pos + 1)[0]
                head = 9
            else:
                size, head = buf[pos + 1], 2
            if size > _MAX_IN_FRAME:
                return False
            if len(buf) - pos < head + size:
                break
            body = bytes(buf[pos + head : pos + head + size])
            pos += head + size
            if flags & 0x04:
                if not self._command(peer, body):
                    return False
            elif not peer.live:
                return False  # a message before READY
            elif body[:1] == b"\x01":
                if len(peer.subs) >= _MAX_SUBS:
                    return False
                peer.subs.append(body[1:])
            elif body[:1] == b"\x00" and body[1:] in peer.subs:
                peer.subs.remove(body[1:])
        del buf[:pos]
        return True

    def _command(self, peer: _Peer, body: bytes) -> bool:
        if not body:
            return False
        name = body[1 : 1 + body[0]]
        rest = body[1 + body[0] :]
        if name == b"READY":
            props = _properties(rest)
            if props is None or props.get(b"socket-type") not in _SUB_TYPES:
                return False
            peer.live = True
        elif name == b"SUBSCRIBE":  # ZMTP 3.1 form
            if len(peer.subs) >= _MAX_SUBS:
                return False
            peer.subs.append(rest)
        elif name == b"CANCEL":
            if rest in peer.subs:
                peer.subs.remove(rest)
        elif name == b"PING":  # heartbeat: answer with its context, as ZMTP 3.1 says
            pong = b"\x04PONG" + rest[2:]
            # ahead of the queued messages, never inside one already half sent
            peer.queue.insert(1 if peer.head_sent else 0, bytes((0x04, len(pong))) + pong)
        elif name == b"ERROR":
            return False
        return True

    def _flush_all(self) -> None:
        for peer in list(self._peers.values()):
            while peer.queue and self._flush(peer):
                pass

    def _flush(self, peer: _Peer) -> bool:
        """One ``sendmsg`` of up to :data:`_MAX_IOV` queued messages; True when the kernel
        took all of them (more may follow at once: at most ``sndhwm / _MAX_IOV`` calls)."""
        q = peer.queue
        bufs = [memoryview(q[0])[peer.head_sent :]]
        for i in range(1, min(len(q), _MAX_IOV)):
            bufs.append(memoryview(q[i]))
        try:
            n = peer.sock.sendmsg(bufs)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            self._gone(peer)
            return False
        peer.out_bytes += n
        n += peer.head_sent
        sent = 0
        while q and n >= len(q[0]):
            n -= len(q[0])
            q.popleft()
            peer.ends.append(peer.out_bytes - n)
            sent += 1
        peer.head_sent = n
        return sent == len(bufs)

    def _unacked(self, peer: _Peer) -> int:
        """Messages in the kernel the subscriber's side has not acknowledged yet."""
        try:
            buf = fcntl.ioctl(peer.fd, _SIOCOUTQ, b"\0\0\0\0")
        except OSError:
            return 0
        pending = struct.unpack("i", buf)[0]
        acked = peer.out_bytes - pending
        return sum(1 for end in peer.ends if end > acked)

    def _gone(self, peer: _Peer) -> None:
        self.dropped_gone += len(peer.queue)
        peer.queue.clear()
        self._drop_peer(peer)

    def _drop_peer(self, peer: _Peer) -> None:
        with contextlib.suppress(KeyError, ValueError):
            self._poller.unregister(peer.fd)
        self._peers.pop(peer.fd, None)
        peer.sock.close()


def _properties(data: bytes) -> dict[bytes, bytes] | None:
    """ZMTP metadata: name-length, name, 4-byte value-length, value; names lower-cased."""
    out: dict[bytes, bytes] = {}
    pos = 0
    while pos < len(data):
        n = data[pos]
        name = data[pos + 1 : pos + 1 + n]
        pos += 1 + n
        if pos + 4 > len(data):
            return None
        (size,) = struct.unpack_from(">I", data, pos)
        pos += 4
        if pos + size > len(data):
            return None
        out[name.lower()] = data[pos : pos + size]
        pos += size
    return out


class Subscriber(_SocketOwner):
    """Reads the stream: a SUB socket that connects (and reconnects) to a publisher.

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
    """

    def __init__(
        self,
        endpoint: str,
        topic: bytes = DEFAULT_TOPIC,
        rcvhwm: int = 10000,
        *,
        events: bool = False,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.topic = bytes(topic)
        self.malformed = 0
        ctx = context or zmq.Context.instance()
        sock: zmq.Socket[Any] = ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.RCVHWM, int(rcvhwm))
        sock.setsockopt(zmq.LINGER, 0)
        # retry every 10 ms without back-off, so a reader started before the loop joins
        # within a tick of the publisher binding (messages before that are lost: slow joiner)
        sock.setsockopt(zmq.RECONNECT_IVL, 10)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, 0)
        sock.setsockopt(zmq.SUBSCRIBE, self.topic)
        if events:
            sock.setsockopt(zmq.SUBSCRIBE, EVENT_TOPIC)
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise StreamError(
                f"telemetry endpoint '{endpoint}': cannot connect ({zmq_reason(exc)}); expected "
                "an endpoint such as tcp://127.0.0.1:9872"
            ) from None
        self._sock: zmq.Socket[Any] | None = sock

    def recv_batch(self, max_messages: int = 1000, timeout_s: float = 0.1) -> list[dict[str, Any]]:
        """Wait up to ``timeout_s`` for the first message, then take what is queued.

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
            try:
                out.append(decode_message(frames, self.topic))
            except StreamError:
                self.malformed += 1
        return out

    def recv_until(self, n: int, timeout_s: float) -> list[dict[str, Any]]:
        """Collect messages until ``n`` have arrived or ``timeout_s`` has passed."""
        deadline = time.monotonic() + timeout_s
        out: list[dict[str, Any]] = []
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            out.extend(self.recv_batch(n - len(out), min(left, 0.1)))
        return out

