"""The live telemetry stream: one ZeroMQ message per tick, out of the loop, never blocking it.

Wire format (written down field by field in ``docs/telemetry.md``): two frames
``[topic, msgpack(payload)]``; the payload is a map holding ``schema``
(:data:`aero_rt.record.SCHEMA_VERSION`), a numeric ``timestamp`` in seconds (the tick's
``t_s``, the field PlotJuggler's ZMQ subscriber can take its time from), every field of
:data:`aero_rt.record.FIELDS` under its own name, and the loop's state
``rt_policy``, ``tripped`` and ``trip_reason`` (:data:`EXTRA_FIELDS`).

:class:`Publisher` binds an XPUB socket with ``XPUB_NODROP``: a plain PUB socket drops
silently at its high-water mark, whereas XPUB_NODROP makes the non-blocking send raise
``zmq.Again``, so every dropped message is counted in :attr:`Publisher.drops` (the loop
copies it into the record's ``drops`` field). The queue per subscriber is bounded by
``SNDHWM``. With no subscriber, a send is discarded at the same cost; a slow subscriber
fills its own queue and only causes drops; a vanished one costs nothing.

:class:`Subscriber` is the matching reader, used by the Rerun bridge
(:mod:`aero_rt.viewer`) and the tests.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from typing import Any, Self

import msgpack
import numpy as np
import zmq

from aero_rt.errors import AeroRtError
from aero_rt.record import FIELD_NAMES, FIELDS, SCHEMA_VERSION

__all__ = [
    "DEFAULT_TOPIC",
    "EXTRA_FIELDS",
    "HEADER_FIELDS",
    "STREAM_FIELDS",
    "Publisher",
    "StreamError",
    "Subscriber",
    "decode_message",
    "encode_payload",
    "zmq_reason",
]

DEFAULT_TOPIC = b"aero.tick"

#: Fields that precede the record fields in every message: (name, type, unit, description).
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("schema", "int", "", "stream schema version (aero_rt.record.SCHEMA_VERSION)"),
    ("timestamp", "float", "s", "the tick's t_s, for PlotJuggler's 'use timestamp field'"),
)

#: Loop state carried after the record fields: (name, type, unit, description).
EXTRA_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("rt_policy", "str", "", "real-time policy in force: fifo, deadline, none or lockstep"),
    ("tripped", "bool", "", "true once the safety supervisor has tripped (0 V, amplifiers off)"),
    ("trip_reason", "str", "", "why it tripped; empty while not tripped"),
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

_EXTRA_DEFAULTS: dict[str, Any] = {"rt_policy": "none", "tripped": False, "trip_reason": ""}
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
        ``rt_policy``, ``tripped``, ``trip_reason`` (missing ones get their defaults:
        ``"none"``, false, ``""``). Other keys are carried too.

    Returns
    -------
    dict
        Plain Python values (float, int, bool, str), ready for msgpack.
    """
    if isinstance(row, np.void):
        values = row.item()
        payload: dict[str, Any] = {"schema": SCHEMA_VERSION, "timestamp": float(values[_T_INDEX])}
        payload.update(zip(FIELD_NAMES, values, strict=True))
    else:
        payload = {"schema": SCHEMA_VERSION, "timestamp": float(row["t_s"])}
        for name in FIELD_NAMES:
            value = row[name]
            payload[name] = value.item() if isinstance(value, np.generic) else value
    payload.update(_EXTRA_DEFAULTS)
    if extra:
        payload.update(extra)
    return payload


def decode_message(frames: list[bytes], topic: bytes = DEFAULT_TOPIC) -> dict[str, Any]:
    """Parse one ``[topic, msgpack payload]`` message; raise :class:`StreamError` if malformed.

    Checks the topic, the schema version and that every record field is present.
    """
    if len(frames) != 2:
        raise StreamError(f"stream message: expected 2 frames [topic, payload], got {len(frames)}")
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
    return payload


def zmq_reason(exc: zmq.ZMQError) -> str:
    """The OS reason of a ZeroMQ error, without pyzmq's address suffix."""
    return os.strerror(exc.errno) if exc.errno else str(exc)


def _bind(sock: zmq.Socket[Any], endpoint: str, what: str) -> None:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        sock.close(linger=0)
        raise StreamError(
            f"{what} endpoint '{endpoint}': cannot bind ({zmq_reason(exc)}); expected a free "
            "endpoint such as tcp://127.0.0.1:9872 (is another aero-rt run using it?)"
        ) from None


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


class Publisher(_SocketOwner):
    """Publishes one message per tick on an XPUB socket; never blocks, counts drops.

    Parameters
    ----------
    endpoint : str
        ZeroMQ endpoint to bind, e.g. ``tcp://127.0.0.1:9872`` (the ``[telemetry]``
        ``pub_endpoint`` default, loopback).
    sndhwm : int
        Send high-water mark: at most this many messages are queued per subscriber.
    topic : bytes
        First frame of every message.
    context : zmq.Context, optional
        Defaults to the process-wide instance.

    Notes
    -----
    Real-time safe in the ros2_control sense: :meth:`publish` returns ``False`` instead of
    waiting. The socket does its I/O in ZeroMQ's own thread.
    """

    def __init__(
        self,
        endpoint: str,
        sndhwm: int = 1000,
        topic: bytes = DEFAULT_TOPIC,
        *,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        if sndhwm < 1:
            raise StreamError(f"telemetry sndhwm: expected an integer >= 1, got {sndhwm!r}")
        self.endpoint = endpoint
        self.topic = bytes(topic)
        self.drops = 0
        self.sent = 0
        ctx = context or zmq.Context.instance()
        sock: zmq.Socket[Any] = ctx.socket(zmq.XPUB)
        sock.setsockopt(zmq.SNDHWM, int(sndhwm))
        sock.setsockopt(zmq.XPUB_NODROP, 1)
        sock.setsockopt(zmq.LINGER, 0)
        _bind(sock, endpoint, "telemetry")
        self._sock: zmq.Socket[Any] | None = sock
        self._packer = msgpack.Packer(use_bin_type=True)
        self.last_endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def publish(self, row: Any, extra: Mapping[str, Any] | None = None) -> bool:
        """Send one tick without blocking.

        Parameters
        ----------
        row : numpy.void or Mapping
            The tick record (see :func:`encode_payload`).
        extra : Mapping, optional
            ``rt_policy``, ``tripped``, ``trip_reason``.

        Returns
        -------
        bool
            ``True`` if queued (or discarded for lack of subscribers), ``False`` if dropped
            because a subscriber's queue is full; then :attr:`drops` is incremented.
        """
        sock = self._sock
        if sock is None:
            self.drops += 1
            return False
        # Subscription messages arrive on the XPUB socket; drain them so they never pile up.
        while int(sock.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
            sock.recv(zmq.NOBLOCK)
        try:
            data = self._packer.pack(encode_payload(row, extra))
        except (TypeError, ValueError, OverflowError):
            self.drops += 1
            return False
        try:
            sock.send_multipart((self.topic, data), flags=zmq.NOBLOCK)
        except zmq.Again:
            self.drops += 1
            return False
        self.sent += 1
        return True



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
    """

    def __init__(
        self,
        endpoint: str,
        topic: bytes = DEFAULT_TOPIC,
        rcvhwm: int = 10000,
        *,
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

