"""The telemetry stream: real ZeroMQ sockets (aero_rt.streams publisher, subscriber, message):
libzmq's PUB, the sequence numbers and what readers count from them, the end-of-run message,
the socket monitor's counts, CURVE off loopback, libzmq's I/O thread off the loop's CPU."""

from __future__ import annotations

import contextlib
import os
import re
import socket
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from hosts import free_port, host_address

from aero_rt.runtime.record import FIELD_NAMES, RECORD_DTYPE, SCHEMA_VERSION
from aero_rt.streams.message import (
    DEFAULT_TOPIC,
    STREAM_FIELDS,
    StreamError,
    decode_message,
    encode_payload,
)
from aero_rt.streams.publisher import Publisher
from aero_rt.streams.subscriber import Subscriber

PERIOD_S = 0.02
DOCS = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"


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


def test_a_subscriber_that_vanishes_changes_nothing_for_the_publisher() -> None:
    with Publisher("tcp://127.0.0.1:0", sndhwm=10) as pub:
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        sub.close()
        time.sleep(0.05)
        assert all(pub.publish(_row(k)) for k in range(5000))
        assert pub.drops == 0


def test_subscriber_reconnects_after_the_publisher_restarts() -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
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
    endpoint = f"tcp://127.0.0.1:{free_port()}"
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
            pytest.raises(StreamError, match=r"cannot bind .*expected a free endpoint.*"
                                             r"--pub tcp://127.0.0.1:PORT.*--no-telemetry"):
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
    with pytest.raises(StreamError, match=r"refusing to publish off loopback without CURVE keys "
                                          r"\(anyone reaching it could read every tick\); bind "
                                          r"tcp://127.0.0.1:PORT, or create keys with `aero-rt "
                                          r"keys DIR`"):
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

def _ticks(sub: Subscriber, timeout_s: float = 5.0) -> list[int]:
    """Every tick message until the end-of-run message (or the timeout), by seq."""
    got: list[int] = []
    deadline = time.monotonic() + timeout_s
    while not sub.gaps.ended and time.monotonic() < deadline:
        got += [m["seq"] for m in sub.recv_batch(timeout_s=0.05)]
    return got


def test_every_message_carries_its_seq_and_the_run_ends_with_the_count_sent() -> None:
    with Publisher("tcp://127.0.0.1:0") as pub, Subscriber(pub.last_endpoint) as sub:
        raw = _raw_sub(pub.last_endpoint)
        _join(pub, raw)  # probes: seq 0..j-1
        first = pub.sent
        for k in range(100):
            pub.publish(_row(k))
        seqs = [msgpack.unpackb(raw.recv_multipart()[1])["seq"] for _ in range(100)]
        raw.close()
        pub.close()
        got = _ticks(sub)
    assert seqs == list(range(first, first + 100))
    assert sub.gaps.ended and sub.gaps.end is not None and sub.gaps.end["sent"] == first + 100
    assert sub.gaps.end["timestamp"] == pytest.approx(99 * PERIOD_S)
    # the reader counts from the first seq it got; nothing lost after that
    assert got[-1] == first + 99 and got == list(range(got[0], first + 100))
    assert sub.gaps.lost == 0 and sub.gaps.received == len(got)


def test_a_reader_that_stalls_counts_exactly_the_messages_it_lost_from_seq() -> None:
    """A reader that does not read: libzmq's queue for it (SNDHWM 10) fills and the PUB
    drops silently, never blocking; once it reads again, the gaps in seq plus the tail the
    end-of-run message tells are exactly what it did not get."""
    n = 20000
    with Publisher("tcp://127.0.0.1:0", sndhwm=10) as pub:
        sub = Subscriber(pub.last_endpoint, rcvhwm=1)
        deadline = time.monotonic() + 5.0
        while not sub.recv_batch(timeout_s=0.02) and time.monotonic() < deadline:
            pub.publish(_row(0))  # until it has joined
        start = pub.sent
        ok = [pub.publish(_row(k)) for k in range(n)]  # nobody reads meanwhile
        # read until a message sent after the burst arrives (no more of the burst is queued
        # for the reader, whatever pauses its delivery had), then what follows it: the
        # end-of-run message then finds room in the reader's queue
        got: list[int] = []
        deadline = time.monotonic() + 30.0
        while (not got or got[-1] < start + n) and time.monotonic() < deadline:
            pub.publish(_row(0))
            got += [m["seq"] for m in sub.recv_batch(timeout_s=0.02)]
        while batch := sub.recv_batch(timeout_s=0.3):
            got += [m["seq"] for m in batch]
        pub.close()
        got += _ticks(sub)
        sub.close()
    assert all(ok) and pub.drops == 0  # a PUB takes every message: the drops are the reader's
    assert got == sorted(set(got)) and got[-1] >= start + n
    assert sub.gaps.ended
    lost = sub.gaps.lost
    assert lost > n // 2  # most of the burst was dropped for it
    # received + lost covers every seq from its first message to the last one sent
    first_seq = start - (sub.gaps.received - len(got))
    assert sub.gaps.received + lost == pub.sent - first_seq


@pytest.mark.realtime
def test_publish_never_blocks_with_a_stalled_reader_timed_side_by_side() -> None:
    """Per-publish cost with a stalled reader (its queue full: every message dropped for
    it) against no reader, alternately in the same run: the same order, far below the
    period (a blocking send would wait forever)."""
    rows = [_row(k) for k in range(50)]
    with Publisher("tcp://127.0.0.1:0", sndhwm=1) as free, \
            Publisher("tcp://127.0.0.1:0", sndhwm=1) as full:
        sub = _raw_sub(full.last_endpoint, rcvhwm=1)
        _join(full, sub)
        for _ in range(5000):  # fill every buffer on the way
            full.publish(rows[0])
        t_free, t_full = [], []
        for _ in range(20):
            for pub, acc in ((free, t_free), (full, t_full)):
                t0 = time.perf_counter_ns()
                for r in rows:
                    pub.publish(r)
                acc.append((time.perf_counter_ns() - t0) / len(rows))
        sub.close()
    assert np.median(t_full) < 5.0 * np.median(t_free)
    assert max(t_full) < 0.05 * PERIOD_S * 1e9


def test_the_monitor_counts_connections_and_only_a_subscriber_completes_a_handshake() -> None:
    """A raw TCP client sending junk and a ZeroMQ PUSH (the wrong socket type) are
    disconnected by libzmq (the PUSH reconnects and is refused again); the monitor counts
    the connections and their ends; only the real subscriber completes a handshake and is
    served meanwhile."""
    with Publisher("tcp://127.0.0.1:0") as pub:
        port = int(pub.last_endpoint.rsplit(":", 1)[1])
        junk = socket.create_connection(("127.0.0.1", port))
        junk.sendall(b"GET / HTTP/1.1\r\n\r\n" + bytes(64))
        push = zmq.Context.instance().socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(pub.last_endpoint)
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        deadline = time.monotonic() + 5.0
        while pub.counts()["disconnects"] < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        c = pub.counts()
        assert c["connects"] >= 3 and c["disconnects"] >= 2 and c["handshakes"] == 1
        assert pub.publish(_row(4)) and sub.poll(2000)
        assert decode_message(sub.recv_multipart())["tick"] == 4
        junk.close()
        push.close()
        sub.close()


def test_a_connection_flood_is_served_by_libzmq_without_a_call_from_the_loop() -> None:
    """300 connections with garbage greetings while the publishing thread makes no call at
    all: libzmq's I/O thread accepts and refuses every one (the monitor says so), so no
    connection traffic needs the loop's thread; a subscriber joining after it is served."""
    with Publisher("tcp://127.0.0.1:0") as pub:
        port = int(pub.last_endpoint.rsplit(":", 1)[1])
        for _ in range(300):
            with socket.create_connection(("127.0.0.1", port)) as c:
                c.sendall(b"\xff" + bytes(8) + b"\x7f\x03\x00GARBAGE" + bytes(50))
        deadline = time.monotonic() + 10.0
        while pub.counts()["disconnects"] < 300 and time.monotonic() < deadline:
            time.sleep(0.05)
        c = pub.counts()
        assert c["connects"] >= 300 and c["disconnects"] >= 300 and c["handshakes"] == 0
        assert pub.sent == 0  # the loop's side did nothing meanwhile
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)
        sub.close()


def test_the_summary_line_says_what_was_sent_and_what_the_monitor_counted() -> None:
    from aero_rt.streams.publisher import format_counts

    c = {"sent": 500, "events_sent": 3, "unsent": 0, "connects": 2, "disconnects": 1,
         "handshakes": 1, "handshake_failures": 1}
    assert format_counts(c) == (
        "telemetry: 500 messages published (seq 0..499, 3 events); 2 connections, 1 "
        "subscriber handshake, 1 refused, 1 disconnect; a subscriber's losses are counted by "
        "the subscriber, from seq")
    with Publisher("tcp://127.0.0.1:0") as pub:  # a real publisher's counters, no one there
        pub.publish(_row(1))
    assert format_counts(pub.counts()) == (
        "telemetry: 1 messages published (seq 0..0); 0 connections, 0 subscriber handshakes, "
        "0 disconnects; a subscriber's losses are counted by the subscriber, from seq")


def _loop_thread_cpu() -> tuple[int, frozenset[int]]:
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1], frozenset(cpus[:-1])


def _zmq_io_threads() -> list[int]:
    out = []
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(OSError):
            if Path(f"/proc/self/task/{tid}/comm").read_text().startswith("ZMQbg/IO"):
                out.append(int(tid))
    return out


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to pin apart")
def test_io_cpus_put_libzmqs_io_thread_on_other_cpus_under_the_normal_policy() -> None:
    loop_cpu, others = _loop_thread_cpu()
    before = set(_zmq_io_threads())
    with Publisher("tcp://127.0.0.1:0", io_cpus=others) as pub:
        deadline = time.monotonic() + 5.0
        new: list[int] = []
        while not new and time.monotonic() < deadline:  # a thread names itself once started
            new = [t for t in _zmq_io_threads() if t not in before]
            time.sleep(0.01)
        assert len(new) == 1, new
        assert os.sched_getaffinity(new[0]) == set(others) and loop_cpu not in others
        assert os.sched_getscheduler(new[0]) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, new[0]) >= 0  # not raised above normal
        sub = _raw_sub(pub.last_endpoint)
        _join(pub, sub)  # and the stream works
        sub.close()


def test_io_thread_cpus_is_set_only_for_a_real_time_pinned_loop() -> None:
    from aero_rt.streams.publisher import io_thread_cpus

    assert io_thread_cpus(False) is None
    saved = os.sched_getaffinity(0)
    try:
        if len(saved) < 2:
            assert io_thread_cpus(True) is None
            return
        assert io_thread_cpus(True) is None or len(saved) < (os.cpu_count() or 1)  # unpinned
        loop_cpu, _ = _loop_thread_cpu()
        os.sched_setaffinity(0, {loop_cpu})  # `taskset -c N aero-rt run`
        assert io_thread_cpus(True) == frozenset(range(os.cpu_count() or 1)) - {loop_cpu}
    finally:
        os.sched_setaffinity(0, saved)


_HOST = host_address()


@pytest.mark.skipif(_HOST is None, reason="the host has no non-loopback IPv4 address to bind")
def test_curve_off_loopback_serves_the_allowed_key_and_nobody_else(tmp_path: Path) -> None:
    """On the host's own non-loopback address: without keys the publisher refuses to bind;
    with the keys of `aero-rt keys`, a subscriber holding the allowed client key gets every
    tick; one without a key, and one with a key not listed (but the right server key), get
    nothing, and the monitor counts their refused handshakes."""
    import shutil

    from aero_rt.streams.curve import generate_keys

    allowed, other = tmp_path / "lab", tmp_path / "stranger"
    generate_keys(allowed)
    generate_keys(other)
    shutil.copy(allowed / "server.key", other / "server.key")  # knows the server's public key
    with pytest.raises(StreamError, match="refusing to publish off loopback without CURVE keys"):
        Publisher(f"tcp://{_HOST}:0")
    with Publisher(f"tcp://{_HOST}:0", curve_dir=allowed) as pub:
        assert not pub.last_endpoint.startswith("tcp://127.")
        good = Subscriber(pub.last_endpoint, curve_dir=allowed)
        deadline = time.monotonic() + 10.0
        while not good.recv_batch(timeout_s=0.02) and time.monotonic() < deadline:
            pub.publish(_row(0))  # until the allowed one has joined
        plain = Subscriber(pub.last_endpoint)
        wrong = Subscriber(pub.last_endpoint, curve_dir=other)
        deadline = time.monotonic() + 5.0
        while pub.counts()["handshake_failures"] < 1 and time.monotonic() < deadline:
            pub.publish(_row(0))
            time.sleep(0.02)
        first = pub.sent
        for k in range(200):
            pub.publish(_row(k))
        pub.close()
        got = _ticks(good)
        others = [plain.recv_batch(timeout_s=0.2), wrong.recv_batch(timeout_s=0.2)]
        for s in (good, plain, wrong):
            s.close()
    assert got[-200:] == list(range(first, first + 200)) and good.gaps.lost == 0
    assert good.gaps.ended
    assert others == [[], []] and not plain.gaps.ended and not wrong.gaps.ended
    assert pub.handshake_failures >= 1  # the unlisted key, refused by the authenticator


@pytest.mark.realtime
def test_a_subscriber_joins_while_40_half_open_handshakes_are_held() -> None:
    """40 TCP connections that never finish the ZeroMQ handshake (libzmq closes each after
    its 2 s handshake interval, and they may reconnect): a new subscriber joins meanwhile
    and gets the ticks."""
    with Publisher("tcp://127.0.0.1:0") as pub:
        port = int(pub.last_endpoint.rsplit(":", 1)[1])
        held = [socket.create_connection(("127.0.0.1", port)) for _ in range(40)]
        for c in held:
            c.sendall(b"\xff" + bytes(8))  # the first bytes of a greeting, then silence
        try:
            with Subscriber(pub.last_endpoint) as sub:
                got: list[dict] = []
                deadline = time.monotonic() + 1.5  # within the held connections' interval
                while not got and time.monotonic() < deadline:
                    pub.publish(_row(1))
                    got = sub.recv_batch(timeout_s=0.01)
                assert got and got[0]["tick"] == 1
            assert pub.counts()["connects"] >= 41
        finally:
            for c in held:
                c.close()


_NS_READER = """
import json, sys, time
from aero_rt.streams.subscriber import Subscriber
endpoint, keys, wait_s = sys.argv[1], sys.argv[2] or None, float(sys.argv[3])
sub = Subscriber(endpoint, curve_dir=keys)
print("ready", flush=True)
seqs = []
deadline = time.monotonic() + wait_s
while not sub.gaps.ended and time.monotonic() < deadline:
    seqs += [m["seq"] for m in sub.recv_batch(timeout_s=0.05)]
print(json.dumps({"seqs": seqs, "lost": sub.gaps.lost, "ended": sub.gaps.ended}), flush=True)
"""


def _netns_possible() -> bool:
    import shutil

    return os.geteuid() == 0 and shutil.which("ip") is not None


@pytest.fixture
def netns() -> Any:
    """A network namespace joined to this one by a veth pair: 10.211.0.1 here, 10.211.0.2
    there (root only)."""
    import subprocess

    name, here, there = f"aero-rt-{os.getpid()}", f"art{os.getpid() % 100000}a", \
        f"art{os.getpid() % 100000}b"
    cmds = [["ip", "netns", "add", name],
            ["ip", "link", "add", here, "type", "veth", "peer", "name", there],
            ["ip", "link", "set", there, "netns", name],
            ["ip", "addr", "add", "10.211.0.1/30", "dev", here], ["ip", "link", "set", here, "up"],
            ["ip", "netns", "exec", name, "ip", "addr", "add", "10.211.0.2/30", "dev", there],
            ["ip", "netns", "exec", name, "ip", "link", "set", there, "up"],
            ["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"]]
    try:
        for cmd in cmds:
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                pytest.skip(f"cannot set up a network namespace: {' '.join(cmd)}: "
                            f"{done.stderr.strip()}")
        yield name
    finally:
        subprocess.run(["ip", "link", "del", here], capture_output=True)
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


@pytest.mark.skipif(not _netns_possible(), reason="a network namespace needs root and `ip`")
@pytest.mark.realtime
def test_curve_across_a_network_namespace_allowed_key_only(tmp_path: Path, netns: str) -> None:
    """Subscribers in another network namespace, over a veth pair (packets on a network
    device, not the host's own addresses): the allowed key gets every tick; no key and an
    unlisted key (with the right server key) get nothing."""
    import json
    import shutil
    import subprocess
    import sys

    from aero_rt.streams.curve import generate_keys

    allowed, other = tmp_path / "lab", tmp_path / "stranger"
    generate_keys(allowed)
    generate_keys(other)
    shutil.copy(allowed / "server.key", other / "server.key")
    with Publisher("tcp://10.211.0.1:0", curve_dir=allowed) as pub:
        readers = []
        for keys, wait in ((allowed, 10.0), ("", 2.0), (other, 2.0)):
            proc = subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, "-c",
                                     _NS_READER, pub.last_endpoint, str(keys), str(wait)],
                                    stdout=subprocess.PIPE, text=True)
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            readers.append(proc)
        try:
            deadline = time.monotonic() + 10.0
            while pub.counts()["handshakes"] < 1 and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.2)  # its subscription follows the handshake
            for k in range(200):
                pub.publish(_row(k))
                time.sleep(0.001)
            pub.close()
            got = [json.loads(p.communicate(timeout=30)[0]) for p in readers]
        finally:
            for p in readers:
                if p.poll() is None:
                    p.kill()
    good, plain, wrong = got
    assert good["ended"] and good["seqs"] == list(range(200)) and good["lost"] == 0
    assert plain["seqs"] == [] and wrong["seqs"] == []
    assert not plain["ended"] and not wrong["ended"]
    assert pub.handshakes == 1 and pub.handshake_failures >= 1
