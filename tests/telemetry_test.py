"""The telemetry stream: real ZeroMQ sockets on loopback (aero_rt.telemetry)."""

from __future__ import annotations

import re
import socket
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from aero_rt.record import FIELD_NAMES, RECORD_DTYPE, SCHEMA_VERSION
from aero_rt.telemetry import (
    DEFAULT_TOPIC,
    STREAM_FIELDS,
    Publisher,
    StreamError,
    Subscriber,
    decode_message,
    encode_payload,
)

PERIOD_S = 0.02
DOCS = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _bind_retrying(endpoint: str) -> Publisher:
    """ZeroMQ closes a listener asynchronously: a restart may find the port busy briefly."""
    deadline = time.monotonic() + 5.0
    while True:
        try:
            return Publisher(endpoint)
        except StreamError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _row(tick: int = 7) -> np.void:
    """A record whose every field holds a distinct, recognisable value."""
    buf = np.zeros(1, RECORD_DTYPE)
    for i, name in enumerate(FIELD_NAMES):
        buf[name] = (i + 1) * 1.25 if RECORD_DTYPE[name].kind == "f" else i + 1
    buf["tick"] = tick
    buf["t_s"] = tick * PERIOD_S
    return buf[0]


def _raw_sub(endpoint: str, rcvhwm: int = 1000) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, rcvhwm)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SUBSCRIBE, DEFAULT_TOPIC)
    sock.connect(endpoint)
    return sock


def _join(pub: Publisher, sock: zmq.Socket) -> None:
    """Publish probes (tick -1) until the subscription has arrived, then drain them."""
    probe = _row(-1)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        pub.publish(probe)
        if sock.poll(20):
            break
    else:  # pragma: no cover - environment failure
        pytest.fail("subscriber never joined")
    while sock.poll(50):
        sock.recv_multipart()


def test_message_is_topic_and_msgpack_with_schema_timestamp_every_field_and_loop_state() -> None:
    row = _row(42)
    with Publisher("tcp://127.0.0.1:0") as pub:
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        assert pub.publish(row, {"rt_policy": "fifo", "tripped": True, "trip_reason": "pitch"})
        assert sub.poll(2000)
        frames = sub.recv_multipart()
        sub.close()
    assert len(frames) == 2 and frames[0] == b"aero.tick"
    payload = msgpack.unpackb(frames[1], raw=False)
    assert list(payload) == [f[0] for f in STREAM_FIELDS]  # documented order, nothing else
    assert payload["schema"] == SCHEMA_VERSION
    assert payload["timestamp"] == pytest.approx(42 * PERIOD_S, abs=0) and isinstance(
        payload["timestamp"], float
    )
    for name in FIELD_NAMES:
        assert payload[name] == row[name].item(), name
    assert (payload["rt_policy"], payload["tripped"], payload["trip_reason"]) == (
        "fifo", True, "pitch")


def test_encode_payload_takes_a_mapping_row_and_defaults_the_loop_state() -> None:
    row = _row(3)
    as_dict = {name: row[name] for name in FIELD_NAMES}
    a, b = encode_payload(as_dict), encode_payload(row)
    assert 0.0 <= b.pop("t_mono") - a.pop("t_mono") < 1.0  # the publish time: monotonic
    assert a == b
    assert encode_payload(row)["rt_policy"] == "none"
    assert encode_payload(row)["tripped"] is False


def test_without_subscribers_every_publish_succeeds_and_nothing_is_dropped() -> None:
    with Publisher("tcp://127.0.0.1:0", sndhwm=5) as pub:
        results = [pub.publish(_row(k)) for k in range(2000)]
    assert all(results) and pub.drops == 0 and pub.sent == 2000


def test_stalled_subscriber_drops_are_counted_exactly_and_only_dropped_ticks_are_missing() -> None:
    """A reader that does not read: the queue fills (SNDHWM), sends fail instead of
    blocking, each failure is counted; once the reader drains, it holds exactly the
    ticks whose publish returned True, in order (the oldest are kept). The publisher moves
    its queue to the kernel on each call (the loop's tick), so the drain calls flush()."""
    n = 20000
    with Publisher("tcp://127.0.0.1:0", sndhwm=10) as pub:
        sub = _raw_sub(pub.last_endpoint, rcvhwm=1)
        _join(pub, sub)
        ok = np.array([pub.publish(_row(k)) for k in range(n)])
        got = []
        while True:
            pub.flush()
            if not sub.poll(300):
                break
            got.append(msgpack.unpackb(sub.recv_multipart()[1])["tick"])
        sub.close()
    assert pub.drops > 0
    assert pub.drops == np.count_nonzero(~ok)
    assert got == [k for k in range(n) if ok[k]]


def test_publish_does_not_block_on_a_full_queue_timed_side_by_side() -> None:
    """Per-publish cost with a stalled reader (every send refused) against no reader at
    all, measured alternately in the same run: same order of magnitude, and far below
    the period (a blocking send would wait forever)."""
    rows = [_row(k) for k in range(50)]
    with Publisher("tcp://127.0.0.1:0", sndhwm=1) as free, \
            Publisher("tcp://127.0.0.1:0", sndhwm=1) as full:
        sub = _raw_sub(full.last_endpoint, rcvhwm=1)
        _join(full, sub)
        refused, deadline = 0, time.monotonic() + 10.0
        while refused < 500 and time.monotonic() < deadline:  # fill every buffer on the way
            refused = 0 if full.publish(rows[0]) else refused + 1
        assert refused == 500
        t_free, t_full = [], []
        for _ in range(20):
            for pub, acc in ((free, t_free), (full, t_full)):
                t0 = time.perf_counter_ns()
                for r in rows:
                    pub.publish(r)
                acc.append((time.perf_counter_ns() - t0) / len(rows))
        sub.close()
    assert full.drops > 1000
    assert np.median(t_full) < 5.0 * np.median(t_free)
    assert max(t_full) < 0.05 * PERIOD_S * 1e9


def test_serve_every_s_queues_every_tick_and_hands_them_over_in_bursts() -> None:
    """A lockstep run's cadence: between two services each tick is queued, in order, and
    nothing moves to the kernel; the first publish after the interval hands over all."""
    # a 1 s interval: a host stall of up to half a second cannot reach the due time early
    with Publisher("tcp://127.0.0.1:0", serve_every_s=1.0) as pub:
        sub = _raw_sub(pub.last_endpoint)
        deadline = time.monotonic() + 10.0
        while pub.subscribers == 0 and time.monotonic() < deadline:
            pub.publish(_row(-1))  # due after each interval: the handshake arrives at one
            time.sleep(0.01)
        while sub.poll(50):
            sub.recv_multipart()
        time.sleep(1.05)
        assert pub.publish(_row(0))  # due: served and flushed
        t0 = time.monotonic()
        for k in range(1, 100):
            assert pub.publish(_row(k))
        got = [msgpack.unpackb(sub.recv_multipart()[1])["tick"] for _ in range(1)
               if sub.poll(100)]
        assert got == [0] and not sub.poll(50)  # 1-99 queued, not yet handed over
        assert time.monotonic() - t0 < 0.9  # (else the check above proved nothing)
        time.sleep(1.05)
        pub.publish(_row(100))
        while sub.poll(200):
            got.append(msgpack.unpackb(sub.recv_multipart()[1])["tick"])
        sub.close()
    assert got == list(range(101)) and pub.drops == 0
    with pytest.raises(StreamError, match=r"serve_every_s: expected 0 to 1 s, got 2"):
        Publisher("tcp://127.0.0.1:0", serve_every_s=2)


def test_a_subscriber_that_vanishes_changes_nothing_for_the_publisher() -> None:
    with Publisher("tcp://127.0.0.1:0", sndhwm=10) as pub:
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        sub.close()
        time.sleep(0.05)
        assert all(pub.publish(_row(k)) for k in range(5000))
        assert pub.drops == 0


def test_subscriber_reconnects_after_the_publisher_restarts() -> None:
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    with Subscriber(endpoint) as sub:
        for run in range(2):
            with _bind_retrying(endpoint) as pub:
                got: list[dict] = []
                deadline = time.monotonic() + 5.0
                k = 0
                while not got and time.monotonic() < deadline:
                    pub.publish(_row(1000 * run + k))
                    k += 1
                    got = sub.recv_batch(timeout_s=0.01)
                assert got, f"nothing received after publisher start {run}"
                assert got[0]["tick"] >= 1000 * run


def test_subscriber_started_before_the_publisher_gets_data_once_it_binds() -> None:
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    with Subscriber(endpoint) as sub:
        assert sub.recv_batch(timeout_s=0.05) == []
        with Publisher(endpoint) as pub:
            deadline = time.monotonic() + 5.0
            got: list[dict] = []
            while not got and time.monotonic() < deadline:
                pub.publish(_row(5))
                got = sub.recv_batch(timeout_s=0.01)
        assert got and got[0]["tick"] == 5


def test_subscriber_skips_and_counts_malformed_messages() -> None:
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind("tcp://127.0.0.1:0")
    endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
    good = msgpack.packb(encode_payload(_row(9)))
    with Subscriber(endpoint) as sub:
        deadline = time.monotonic() + 5.0
        got: list[dict] = []
        while not got and time.monotonic() < deadline:
            pub.send_multipart([DEFAULT_TOPIC, b"\xc1"])  # never-used msgpack byte
            pub.send_multipart([DEFAULT_TOPIC, good])
            got = sub.recv_batch(timeout_s=0.02)
        assert got and all(m["tick"] == 9 for m in got)
        assert sub.malformed >= 1
    pub.close()


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([DEFAULT_TOPIC], "expected 2 frames"),
        ([b"other", b"\x80"], "expected topic"),
        ([DEFAULT_TOPIC, b"\xc1"], "not msgpack"),
        ([DEFAULT_TOPIC, msgpack.packb([1, 2])], "expected a map"),
        ([DEFAULT_TOPIC, msgpack.packb({"schema": SCHEMA_VERSION + 1})], "expected schema"),
        ([DEFAULT_TOPIC, msgpack.packb({"schema": SCHEMA_VERSION, "t_s": 0.0})], "missing"),
    ],
)
def test_decode_message_rejects_malformed_messages(frames: list[bytes], match: str) -> None:
    with pytest.raises(StreamError, match=match):
        decode_message(frames)


def test_binding_a_busy_endpoint_is_one_clear_line() -> None:
    with Publisher("tcp://127.0.0.1:0") as first, \
            pytest.raises(StreamError, match=r"cannot bind .*expected a free endpoint"):
        Publisher(first.last_endpoint)


def test_sndhwm_must_be_positive() -> None:
    with pytest.raises(StreamError, match="sndhwm"):
        Publisher("tcp://127.0.0.1:0", sndhwm=0)


def test_the_docs_list_every_stream_field_with_its_unit() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for name, _type, unit, _desc in STREAM_FIELDS:
        rows = [ln for ln in text.splitlines() if re.match(rf"^\|\s*`{name}`\s*\|", ln)]
        assert rows, f"docs/telemetry.md has no table row for {name}"
        if unit:
            assert f"| {unit} |" in rows[0], f"{name}: unit {unit} not in {rows[0]!r}"


@pytest.mark.parametrize("endpoint", ["tcp://0.0.0.0:0", "tcp://*:0", "tcp://10.1.2.3:9872"])
def test_the_stream_refuses_to_bind_off_loopback_saying_why(endpoint: str) -> None:
    with pytest.raises(StreamError, match=r"refusing to publish off loopback \(the stream has no "
                                          r"authentication.*SSH tunnel"):
        Publisher(endpoint)


def test_run_pub_off_loopback_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    from aero_rt.cli import main

    rc = main(["run", "--lockstep", "--duration", "1", "--disturb", "none", "--quiet",
               "--pub", "tcp://0.0.0.0:9872"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("aero-rt run: error: telemetry endpoint 'tcp://0.0.0.0:9872': "
                             "refusing to publish off loopback")


def test_publisher_on_ipv6_loopback_serves_a_zeromq_subscriber() -> None:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:  # pragma: no cover - a host without IPv6 loopback
        pytest.skip("no IPv6 loopback on this host")
    with Publisher("tcp://[::1]:0") as pub:
        assert pub.last_endpoint.startswith("tcp://[::1]:")
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.IPV6, 1)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, DEFAULT_TOPIC)
        sub.connect(pub.last_endpoint)
        _join(pub, sub)
        assert pub.publish(_row(3))
        assert sub.poll(2000)
        assert decode_message(sub.recv_multipart())["tick"] == 3
        sub.close()


def test_peers_that_are_not_subscribers_are_closed_and_counted() -> None:
    """A raw TCP client that sends junk (closed and counted as a bad peer) and a ZeroMQ
    PUSH socket (the wrong socket type: whichever side sees the mismatch first closes it):
    both are gone, and a real subscriber is served meanwhile."""
    with Publisher("tcp://127.0.0.1:0") as pub:
        port = int(pub.last_endpoint.rsplit(":", 1)[1])
        junk = socket.create_connection(("127.0.0.1", port))
        junk.sendall(b"GET / HTTP/1.1\r\n\r\n")
        push = zmq.Context.instance().socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(pub.last_endpoint)
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        deadline = time.monotonic() + 5.0
        while pub.connections > 1 and time.monotonic() < deadline:
            pub.flush()
            time.sleep(0.01)
        assert pub.connections == 1 and pub.subscribers == 1 and pub.bad_peers >= 1
        assert pub.publish(_row(4)) and sub.poll(2000)
        assert decode_message(sub.recv_multipart())["tick"] == 4
        junk.close()
        push.close()
        sub.close()


def test_the_summary_line_names_only_the_causes_that_happened() -> None:
    from aero_rt.telemetry import format_counts

    zero = {"sent": 500, "events_sent": 0, "no_subscriber": 0, "dropped_slow": 0,
            "dropped_gone": 0, "dropped_at_close": 0, "in_kernel_at_close": 0}
    assert format_counts(zero) == ("telemetry: 500 messages published, none dropped for a "
                                   "subscriber")
    some = {**zero, "events_sent": 3, "dropped_slow": 30, "dropped_at_close": 10,
            "in_kernel_at_close": 5, "no_subscriber": 12}
    assert format_counts(some) == (
        "telemetry: 500 messages published (3 events), 40 dropped for a subscriber: 30 at a "
        "full queue (a slow subscriber), 10 still queued at close (discarded); 5 still in the "
        "kernel at close (delivered if the subscriber reads on); 12 with no subscriber")
    with Publisher("tcp://127.0.0.1:0") as pub:  # a real publisher's counters, no one there
        pub.publish(_row(1))
    assert format_counts(pub.counts()) == ("telemetry: 1 messages published, none dropped "
                                           "for a subscriber; 1 with no subscriber")


def test_t_mono_keeps_going_when_the_loop_restarts_and_timestamp_does_not() -> None:
    """Two publishers one after the other on the same port (a loop restarted), one
    subscriber across both: `timestamp` starts again at 0, `t_mono` never goes back."""
    got: list[dict[str, object]] = []
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    sub = _raw_sub(endpoint)
    sub.setsockopt(zmq.RECONNECT_IVL, 10)
    try:
        for ticks in (range(50, 53), range(0, 3)):  # the second run starts at tick 0
            with Publisher(endpoint) as pub:
                _join(pub, sub)
                for k in ticks:
                    pub.publish(_row(k))
                    assert sub.poll(2000)
                    got.append(msgpack.unpackb(sub.recv_multipart()[1], raw=False))
    finally:
        sub.close()
    stamps = [m["timestamp"] for m in got]
    mono = [m["t_mono"] for m in got]
    assert stamps[3] < stamps[2]  # the restart: timestamp went back
    assert mono == sorted(mono) and len(set(mono)) == len(mono)  # t_mono did not
    assert all(abs(m - time.monotonic()) < 60.0 for m in mono)  # this machine's clock


def test_a_subscriber_with_too_many_subscriptions_is_closed() -> None:
    """Subscriptions are held per subscriber, so their number is bounded (64): a SUB with
    65 is a bad peer, closed; one with 64 is served."""
    with Publisher("tcp://127.0.0.1:0") as pub:
        many = zmq.Context.instance().socket(zmq.SUB)
        many.setsockopt(zmq.LINGER, 0)
        many.setsockopt(zmq.RECONNECT_IVL, 10_000)  # no quick reconnect after the close
        for i in range(65):
            many.setsockopt(zmq.SUBSCRIBE, b"aero.tick" + bytes([i]) if i else b"aero.tick")
        many.connect(pub.last_endpoint)
        fine = zmq.Context.instance().socket(zmq.SUB)
        fine.setsockopt(zmq.LINGER, 0)
        for i in range(64):
            fine.setsockopt(zmq.SUBSCRIBE, b"aero.tick" + bytes([i]) if i else b"aero.tick")
        fine.connect(pub.last_endpoint)
        _join(pub, fine)
        deadline = time.monotonic() + 5.0
        while pub.bad_peers < 1 and time.monotonic() < deadline:
            pub.flush()
            time.sleep(0.01)
        assert pub.bad_peers == 1 and pub.subscribers == 1
        many.close()
        fine.close()


def test_idle_connections_are_capped_and_closed_after_the_handshake_time() -> None:
    """Raw TCP connections that never speak: at most max_subscribers are held, the rest
    closed at once; those held are closed once the handshake time has passed, so idle
    connections cannot exhaust the loop's file descriptors."""
    with Publisher("tcp://127.0.0.1:0", max_subscribers=4, handshake_s=0.3) as pub:
        port = int(pub.last_endpoint.rsplit(":", 1)[1])
        t0 = time.monotonic()  # before any of them was accepted
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(10)]
        deadline = time.monotonic() + 5.0
        while pub.connections + pub.refused_connections < 10 and time.monotonic() < deadline:
            pub.flush()
            time.sleep(0.01)
        assert (pub.connections, pub.refused_connections) == (4, 6)
        while pub.connections and time.monotonic() < deadline:
            pub.flush()
            time.sleep(0.01)
        assert pub.connections == 0 and pub.bad_peers == 4
        assert time.monotonic() - t0 >= 0.3  # held until the handshake time had passed
        sub = _raw_sub(pub.last_endpoint)  # and a real subscriber is served afterwards
        _join(pub, sub)
        sub.close()
        for s in idle:
            s.close()
