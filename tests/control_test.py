"""The control socket (aero_rt.streams.control), its CLI client (aero-rt inject) and aero-rt keys.

Real ZeroMQ sockets on loopback throughout; CURVE with keys made by the real command.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from aero_rt import cli
from aero_rt.commands import inject
from aero_rt.runtime.errors import AeroRtError
from aero_rt.streams.control import (
    COMMANDS,
    MAX_KICK_RAD_S,
    MAX_REQUEST_BYTES,
    ControlServer,
    RequestError,
    parse_request,
    send_request,
    validate_request,
)
from aero_rt.streams.curve import HANDSHAKE_IVL_MS, ControlError, generate_keys, is_loopback


class Handler:
    """A stand-in for the loop's handle_command: records every call (its only state)."""

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []

    def __call__(self, cmd: dict[str, Any]) -> dict[str, Any]:
        self.calls.append(cmd)
        return {"ok": True, "cmd": cmd["cmd"]}


def _dealer(endpoint: str, **curve: bytes) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    # a send has nowhere to go once a refused handshake dropped the connection (until it
    # reconnects): it raises zmq.Again after 2 s instead of blocking the test
    sock.setsockopt(zmq.SNDTIMEO, 2000)
    for key, value in curve.items():
        setattr(sock, key, value)
    sock.connect(endpoint)
    return sock


def _exchange(server: ControlServer, client: zmq.Socket, frames: list[bytes],
              timeout_s: float = 2.0) -> dict[str, Any] | None:
    """Send one request, serve it with poll() (the loop's call), return the reply; None
    when none came within ``timeout_s``, or the request could not be sent (no connection)."""
    try:
        client.send_multipart(frames)
    except zmq.Again:
        return None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        server.poll()
        if client.poll(1):
            reply = client.recv_multipart()
            return msgpack.unpackb(reply[-1], raw=False)
    return None


@pytest.fixture
def served() -> Iterator[tuple[ControlServer, zmq.Socket, Handler]]:
    handler = Handler()
    server = ControlServer("tcp://127.0.0.1:0", handler)
    client = _dealer(server.last_endpoint)
    yield server, client, handler
    client.close()
    server.close()


# --------------------------------------------------------------------------- validation

VALID = [
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": 0.4, "duration_s": 0.2},
     {"cmd": "disturb", "kind": "pitch_torque", "amplitude": 0.4, "duration_s": 0.2}),
    ({"cmd": "disturb", "kind": "yaw_torque", "amplitude": -1, "duration_s": 1},
     {"cmd": "disturb", "kind": "yaw_torque", "amplitude": -1.0, "duration_s": 1.0}),
    ({"cmd": "disturb", "kind": "pitch_kick", "amplitude": 0.5},
     {"cmd": "disturb", "kind": "pitch_kick", "amplitude": 0.5, "duration_s": 0.0}),
    ({"cmd": "reference", "mode": "set", "theta_deg": 10},
     {"cmd": "reference", "mode": "set", "theta_deg": 10.0, "psi_deg": None}),
    ({"cmd": "reference", "mode": "step", "psi_deg": -30.5, "theta_deg": None},
     {"cmd": "reference", "mode": "step", "theta_deg": None, "psi_deg": -30.5}),
    ({"cmd": "pause"}, {"cmd": "pause"}),
    ({"cmd": "resume"}, {"cmd": "resume"}),
    ({"cmd": "status"}, {"cmd": "status"}),
    ({"cmd": "stop"}, {"cmd": "stop"}),
]


@pytest.mark.parametrize(("request_", "normalised"), VALID)
def test_valid_requests_are_normalised(request_: dict, normalised: dict) -> None:
    assert validate_request(request_) == normalised


BAD = [
    ([1, 2], "expected a map"),
    ({}, "'cmd' expected a string"),
    ({1: "x", "cmd": "stop"}, "string keys"),
    ({"cmd": "launch"}, "unknown command 'launch'; expected one of disturb"),
    ({"cmd": "stop", "now": True}, "stop: unknown key 'now'"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": 0.4}, "missing key 'duration_s'"),
    ({"cmd": "disturb", "amplitude": 0.4, "duration_s": 0.2}, "missing key 'kind'"),
    ({"cmd": "disturb", "kind": "roll", "amplitude": 1, "duration_s": 1}, "'kind' expected one of"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": "1", "duration_s": 1},
     "'amplitude' expected a number, got '1'"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": True, "duration_s": 1},
     "'amplitude' expected a number, got True"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": math.nan, "duration_s": 1},
     "expected a finite number"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": 5.5, "duration_s": 1},
     r"expected a number in \[-5, 5\]"),
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": 1, "duration_s": 0},
     r"'duration_s' expected a number in \(0, 5\]"),
    ({"cmd": "disturb", "kind": "yaw_torque", "amplitude": 1, "duration_s": 6},
     r"'duration_s' expected a number in \(0, 5\]"),
    ({"cmd": "disturb", "kind": "pitch_kick", "amplitude": 60}, r"in \[-50, 50\]"),
    ({"cmd": "disturb", "kind": "pitch_kick", "amplitude": 1, "duration_s": 0.3},
     "expected 0 or absent for a pitch_kick"),
    ({"cmd": "reference", "mode": "set"}, "got neither"),
    ({"cmd": "reference", "mode": "jump", "theta_deg": 1}, "'mode' expected set or step"),
    ({"cmd": "reference", "theta_deg": 1}, "missing key 'mode'"),
    ({"cmd": "reference", "mode": "set", "theta_deg": 91}, r"in \[-90, 90\]"),
    ({"cmd": "reference", "mode": "set", "psi_deg": math.inf}, "finite"),
]


@pytest.mark.parametrize(("request_", "match"), BAD)
def test_bad_requests_are_refused_with_one_line_naming_the_key(request_: Any, match: str) -> None:
    with pytest.raises(RequestError, match=match) as info:
        validate_request(request_)
    assert "\n" not in str(info.value)


def test_payload_size_and_encoding_are_checked_before_decoding() -> None:
    big = msgpack.packb({"cmd": "status", "pad": "x" * MAX_REQUEST_BYTES})
    with pytest.raises(RequestError, match=rf"{len(big)} bytes, expected at most 1024"):
        parse_request(big)
    with pytest.raises(RequestError, match="not valid msgpack"):
        parse_request(b"\xc1")
    with pytest.raises(RequestError, match="not valid msgpack"):
        parse_request(msgpack.packb({"cmd": "stop"}) + b"\x00")  # trailing data
    assert parse_request(msgpack.packb({"cmd": "stop"})) == {"cmd": "stop"}


# --------------------------------------------------------------------------- the server


def test_a_valid_request_reaches_the_handler_once_and_its_reply_comes_back(served) -> None:
    server, client, handler = served
    reply = _exchange(server, client, [msgpack.packb(VALID[0][0])])
    assert reply == {"ok": True, "cmd": "disturb"}
    assert handler.calls == [VALID[0][1]]
    assert server.served == 1 and server.rejected == 0


def test_an_invalid_request_gets_an_error_reply_and_never_reaches_the_handler(served) -> None:
    server, client, handler = served
    reply = _exchange(server, client, [msgpack.packb({"cmd": "launch"})])
    assert reply is not None and reply["ok"] is False and "unknown command" in reply["error"]
    assert handler.calls == [] and server.rejected == 1


def test_req_clients_with_the_empty_delimiter_are_served_too(served) -> None:
    server, client, handler = served
    reply = _exchange(server, client, [b"", msgpack.packb({"cmd": "status"})])
    assert reply == {"ok": True, "cmd": "status"} and handler.calls == [{"cmd": "status"}]


def test_multi_frame_and_oversized_requests_get_error_replies(served) -> None:
    server, client, handler = served
    reply = _exchange(server, client, [b"a", b"b"])
    assert reply is not None and "expected 1 payload frame, got 2" in reply["error"]
    reply = _exchange(server, client, [msgpack.packb({"cmd": "stop", "x": "y" * 5000})])
    assert reply is not None and "expected at most 1024" in reply["error"]
    assert handler.calls == []


def test_a_frame_beyond_the_memory_guard_drops_that_client_only() -> None:
    handler = Handler()
    with ControlServer("tcp://127.0.0.1:0", handler) as server:
        rogue = _dealer(server.last_endpoint)
        assert _exchange(server, rogue, [b"\x00" * 200_000], timeout_s=0.5) is None
        rogue.close()
        good = _dealer(server.last_endpoint)
        assert _exchange(server, good, [msgpack.packb({"cmd": "status"})]) == {
            "ok": True, "cmd": "status"}
        good.close()
    assert handler.calls == [{"cmd": "status"}]


def test_poll_serves_at_most_max_per_poll_and_the_rest_on_later_polls() -> None:
    handler = Handler()
    with ControlServer("tcp://127.0.0.1:0", handler, max_per_poll=3) as server:
        client = _dealer(server.last_endpoint)
        for _ in range(10):
            client.send(msgpack.packb({"cmd": "status"}))
        deadline = time.monotonic() + 2.0
        counts = []
        while sum(counts) < 10 and time.monotonic() < deadline:
            n = server.poll()
            if n:
                counts.append(n)
            time.sleep(0.01)  # one "tick"
        replies = 0
        while replies < 10 and client.poll(5000):  # then any eleventh one
            client.recv()
            replies += 1
        extra = client.poll(200)
        client.close()
    assert sum(counts) == 10 and max(counts) == 3 and replies == 10 and not extra
    assert server.poll() == 0


@pytest.mark.realtime
def test_serve_every_s_looks_at_the_socket_only_when_due() -> None:
    """A lockstep run's cadence: polls between two services return 0 at once, the request
    waits (not lost) and the first poll after the interval serves it."""
    handler = Handler()
    # a 1 s interval: a host stall of up to half a second cannot reach the due time early
    with ControlServer("tcp://127.0.0.1:0", handler, serve_every_s=1.0) as server:
        client = _dealer(server.last_endpoint)
        assert server.poll() == 0  # the first poll is due: nothing there yet
        t0 = time.monotonic()
        client.send(msgpack.packb({"cmd": "status"}))
        time.sleep(0.05)  # the request has arrived, but the next service is not due
        polls = 0
        while time.monotonic() - t0 < 0.5:
            polls += 1
            assert server.poll() == 0
        assert handler.calls == [] and polls > 10
        while time.monotonic() - t0 < 1.05:
            time.sleep(0.01)
        assert server.poll() == 1 and handler.calls == [{"cmd": "status"}]
        assert client.poll(1000) and msgpack.unpackb(client.recv())["ok"] is True
        client.close()
    with pytest.raises(ControlError, match=r"serve_every_s: expected 0 to 1 s, got -1"):
        ControlServer("tcp://127.0.0.1:0", handler, serve_every_s=-1)


@pytest.mark.realtime
def test_idle_poll_returns_zero_without_waiting() -> None:
    with ControlServer("tcp://127.0.0.1:0", Handler()) as server:
        t0 = time.perf_counter()
        assert all(server.poll() == 0 for _ in range(1000))
        # structure, not a speed figure: a poll that waited even 1 ms (the shortest zmq
        # timeout) for a request would make 1000 idle polls take >= 1 s, and a blocking
        # receive would never return; 1000 non-blocking polls take ~5-40 ms here, loaded
        assert time.perf_counter() - t0 < 0.5


def test_a_failing_handler_becomes_an_error_reply_and_the_server_keeps_serving() -> None:
    def bad(cmd: dict) -> dict:
        if cmd["cmd"] == "stop":
            raise RuntimeError("boom\nsecond line")
        if cmd["cmd"] == "pause":
            return "not a reply"  # type: ignore[return-value]
        return {"ok": True}

    with ControlServer("tcp://127.0.0.1:0", bad) as server:
        client = _dealer(server.last_endpoint)
        r1 = _exchange(server, client, [msgpack.packb({"cmd": "stop"})])
        r2 = _exchange(server, client, [msgpack.packb({"cmd": "pause"})])
        r3 = _exchange(server, client, [msgpack.packb({"cmd": "status"})])
        client.close()
    assert r1 == {"ok": False, "error": "stop: RuntimeError: boom second line"}
    assert r2 is not None and r2["ok"] is False and "no ok/error reply" in r2["error"]
    assert r3 == {"ok": True}
    assert server.handler_errors == 2


@contextlib.contextmanager
def _served(server: ControlServer) -> Iterator[None]:
    """Poll ``server`` from a thread every 5 ms (as the loop would) while the block runs."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            server.poll()
            time.sleep(0.005)

    th = threading.Thread(target=loop)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()


def test_send_request_round_trip_and_timeout_message() -> None:
    handler = Handler()
    with ControlServer("tcp://127.0.0.1:0", handler) as server:
        with _served(server):
            assert send_request(server.last_endpoint, {"cmd": "status"}) == {
                "ok": True, "cmd": "status"}
        with pytest.raises(ControlError, match=r"no reply from the control socket at .* within "
                                               r"0\.2 s; is `aero-rt run` running"):
            send_request(server.last_endpoint, {"cmd": "status"}, timeout_s=0.2)


# --------------------------------------------------------------------------- loopback, CURVE


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp://127.0.0.1:9873", True), ("tcp://127.0.0.2:1", True), ("tcp://localhost:1", True),
        ("tcp://[::1]:9873", True), ("tcp://lo:9873", True), ("ipc:///run/aero.sock", True),
        ("inproc://x", True), ("tcp://0.0.0.0:9873", False), ("tcp://*:9873", False),
        ("tcp://192.168.1.4:9873", False), ("tcp://eth0:9873", False), ("tcp://[::]:1", False),
        ("udp://127.0.0.1:1", False), ("garbage", False),
    ],
)
def test_is_loopback(endpoint: str, local: bool) -> None:
    assert is_loopback(endpoint) is local


@pytest.mark.parametrize("endpoint", ["tcp://0.0.0.0:0", "tcp://*:0"])
def test_binding_off_loopback_without_keys_is_refused_saying_why(endpoint: str) -> None:
    with pytest.raises(ControlError, match=r"refusing to bind off loopback without "
                                           r"authentication .*`aero-rt keys DIR`"):
        ControlServer(endpoint, Handler())


@pytest.mark.realtime
def test_curve_off_loopback_serves_key_holders_only(tmp_path: Path) -> None:
    good = generate_keys(tmp_path / "keys")
    other = generate_keys(tmp_path / "other")
    handler = Handler()
    with ControlServer("tcp://0.0.0.0:0", handler, curve_dir=tmp_path / "keys") as server:
        port = server.last_endpoint.rsplit(":", 1)[1]
        endpoint = f"tcp://127.0.0.1:{port}"

        def client_for(keys: dict[str, Path] | None) -> zmq.Socket:
            if keys is None:
                return _dealer(endpoint)
            pub, sec = zmq.auth.load_certificate(keys["client_secret"])
            srv, _ = zmq.auth.load_certificate(good["server_public"])
            return _dealer(endpoint, curve_publickey=pub, curve_secretkey=sec,
                           curve_serverkey=srv)

        for keys, expect in ((good, {"ok": True, "cmd": "status"}), (None, None), (other, None)):
            client = client_for(keys)
            assert _exchange(server, client, [msgpack.packb({"cmd": "status"})],
                             timeout_s=0.5) == expect
            client.close()
    assert handler.calls == [{"cmd": "status"}]


def test_curve_dir_without_keys_is_one_clear_line(tmp_path: Path) -> None:
    with pytest.raises(ControlError, match=r"cannot be loaded .*made by `aero-rt keys DIR`"):
        ControlServer("tcp://0.0.0.0:0", Handler(), curve_dir=tmp_path)


def test_keys_command_writes_a_key_set_and_refuses_to_overwrite(tmp_path: Path, capsys) -> None:
    d = tmp_path / "k"
    assert cli.main(["keys", str(d)]) == 0
    names = sorted(p.name for p in d.iterdir())
    assert names == ["authorized_clients", "client.key", "client.key_secret", "server.key",
                     "server.key_secret"]
    assert (d / "server.key_secret").stat().st_mode & 0o077 == 0
    assert (d / "authorized_clients" / "client.key").read_bytes() == (d / "client.key").read_bytes()
    assert "curve_dir" in capsys.readouterr().out
    assert cli.main(["keys", str(d)]) == 2
    assert "already holds keys" in capsys.readouterr().err


# --------------------------------------------------------------------------- aero-rt inject


def _inject_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    inject.add_arguments(p)
    return p.parse_args(list(argv))


@pytest.mark.parametrize(
    ("argv", "request_"),
    [
        (["pitch", "--torque", "0.4", "--width", "0.2"],
         {"cmd": "disturb", "kind": "pitch_torque", "amplitude": 0.4, "duration_s": 0.2}),
        (["pitch", "--kick", "0.5"], {"cmd": "disturb", "kind": "pitch_kick", "amplitude": 0.5}),
        (["yaw", "--torque", "-0.1", "--width", "1"],
         {"cmd": "disturb", "kind": "yaw_torque", "amplitude": -0.1, "duration_s": 1.0}),
        (["ref", "--theta-deg", "10"], {"cmd": "reference", "mode": "set", "theta_deg": 10.0}),
        (["ref", "--psi-deg", "5", "--step"], {"cmd": "reference", "mode": "step", "psi_deg": 5.0}),
        (["pause"], {"cmd": "pause"}), (["resume"], {"cmd": "resume"}),
        (["status"], {"cmd": "status"}), (["stop"], {"cmd": "stop"}),
    ],
)
def test_inject_builds_the_protocol_request(argv: list[str], request_: dict) -> None:
    built = inject.build_request(_inject_args(*argv))
    assert built == request_
    validate_request(built)  # and the server would accept it


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["pitch", "--torque", "0.4"], "expected --width"),
        (["pitch"], "expected --torque NM"),
        (["yaw", "--kick", "1"], "only `inject pitch` takes a kick"),
        (["pitch", "--kick", "1", "--torque", "1"], "--torque: not used"),
        (["ref"], "expected --theta-deg"),
        (["stop", "--theta-deg", "3"], "--theta-deg: not used by `inject stop`"),
    ],
)
def test_inject_refuses_bad_combinations(argv: list[str], match: str) -> None:
    with pytest.raises(AeroRtError, match=match):
        inject.build_request(_inject_args(*argv))


def test_inject_cli_prints_the_reply_and_exit_codes(capsys) -> None:
    replies = iter([{"ok": True, "t_s": 3.14159, "kind": "pitch_torque"},
                    {"ok": False, "error": "disturb: driver cannot inject"}])

    def handler(cmd: dict) -> dict:
        return next(replies)

    with ControlServer("tcp://127.0.0.1:0", handler) as server:
        ep = server.last_endpoint
        with _served(server):
            assert cli.main(["inject", "pitch", "--torque", "0.4", "--width", "0.2",
                             "--control", ep]) == 0
            assert capsys.readouterr().out.strip() == "ok t_s=3.142 kind=pitch_torque"
            assert cli.main(["inject", "pitch", "--kick", "0.5", "--control", ep]) == 1
            assert capsys.readouterr().err.strip() == "refused: disturb: driver cannot inject"
        assert cli.main(["inject", "status", "--control", ep, "--timeout", "0.2"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("aero-rt inject: error: no reply from the control socket")
        assert err.count("\n") == 1


# --------------------------------------------------------------------------- fuzzing


@functools.lru_cache(maxsize=1)
def _fuzz_rig() -> tuple[ControlServer, zmq.Socket, Handler]:
    """One server and client for all fuzz examples (sockets are costly to make)."""
    handler = Handler()
    server = ControlServer("tcp://127.0.0.1:0", handler)
    return server, _dealer(server.last_endpoint), handler


def _independently_valid_looking(payload: bytes) -> bool:
    """Oracle for skipping the (astronomically rare) random payload that might be a real
    command: anything decoding to a map whose 'cmd' names a command is set aside."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return False
    return isinstance(obj, dict) and obj.get("cmd") in COMMANDS


def _assert_refused(frames: list[bytes]) -> None:
    server, client, handler = _fuzz_rig()
    before = (len(handler.calls), server.served)
    reply = _exchange(server, client, frames)
    assert reply is not None, "no reply"
    assert reply["ok"] is False and isinstance(reply["error"], str)
    assert reply["error"] and "\n" not in reply["error"]
    assert (len(handler.calls), server.served) == before  # no state change


_FUZZ = settings(max_examples=1500, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20)
            | st.binary(max_size=20))
_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


@_FUZZ
@given(st.binary(max_size=1500))
def test_fuzz_random_bytes_get_an_error_reply_and_change_nothing(payload: bytes) -> None:
    assume(not _independently_valid_looking(payload))
    _assert_refused([payload])


@_FUZZ
@given(_values)
def test_fuzz_random_msgpack_values_get_an_error_reply_and_change_nothing(value: Any) -> None:
    payload = msgpack.packb(value, use_bin_type=True)
    assume(not _independently_valid_looking(payload))
    _assert_refused([payload])


def _mutations() -> st.SearchStrategy[dict[str, Any]]:
    """Requests one mutation away from valid, each invalid by construction."""
    base = st.sampled_from([v[0] for v in VALID])
    not_number = st.none() | st.booleans() | st.text(max_size=5) | st.lists(st.integers(-9, 9),
                                                                             max_size=2)
    out_of_range = (st.floats(min_value=MAX_KICK_RAD_S + 1e-4, max_value=1e300)
                    | st.sampled_from([math.nan, math.inf, -math.inf]))
    unknown_key = st.text(min_size=1, max_size=10).filter(
        lambda k: k not in {"cmd", "kind", "amplitude", "duration_s", "mode", "theta_deg",
                            "psi_deg"})

    def extra_key(req: dict, key: str, value: Any) -> dict:
        return {**req, key: value}

    def drop_required(req: dict, data: Any) -> dict:
        required = {"disturb": ["cmd", "kind", "amplitude"], "reference": ["cmd", "mode"]}
        key = data.draw(st.sampled_from(required.get(req["cmd"], ["cmd"])))
        return {k: v for k, v in req.items() if k != key}

    def bad_value(req: dict, data: Any) -> dict:
        if req["cmd"] == "disturb":
            key = data.draw(st.sampled_from(["amplitude", "kind"]))
            value = data.draw(not_number | out_of_range) if key == "amplitude" else \
                data.draw(st.text(max_size=12).filter(
                    lambda k: k not in ("pitch_torque", "pitch_kick", "yaw_torque")))
            return {**req, key: value}
        if req["cmd"] == "reference":
            key = data.draw(st.sampled_from(["mode", "theta_deg"]))
            value = data.draw(st.text(max_size=5).filter(lambda m: m not in ("set", "step"))) \
                if key == "mode" else data.draw(not_number.filter(lambda v: v is not None)
                                                | st.floats(min_value=90.001, max_value=1e300))
            return {**req, key: value}
        return {**req, "cmd": data.draw(st.text(max_size=8).filter(lambda c: c not in COMMANDS))}

    return st.one_of(
        st.builds(extra_key, base, unknown_key, _scalars),
        st.builds(drop_required, base, st.data()),
        st.builds(bad_value, base, st.data()),
    )


@_FUZZ
@given(_mutations())
def test_fuzz_near_valid_requests_get_an_error_reply_and_change_nothing(req: dict) -> None:
    _assert_refused([msgpack.packb(req, use_bin_type=True)])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), min_size=2, max_size=6))
def test_fuzz_multi_frame_requests_get_an_error_reply_and_change_nothing(
    frames: list[bytes],
) -> None:
    assume(frames[0] != b"" or len(frames) > 2)  # [b"", payload] is a valid REQ envelope
    _assert_refused(frames)


def test_a_junk_file_in_authorized_clients_is_skipped_with_a_warning_and_good_keys_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    good = generate_keys(tmp_path / "keys")
    auth = good["authorized"]
    (auth / "junk.key").write_bytes(bytes(range(256)))
    (auth / "truncated.key").write_text(
        (auth / "client.key").read_text(encoding="utf-8")[:60], encoding="utf-8")
    (auth / "notes.txt").write_text("not a key file: ignored", encoding="utf-8")
    handler = Handler()
    with caplog.at_level("WARNING", logger="aero_rt.streams.curve"), \
            ControlServer("tcp://0.0.0.0:0", handler, curve_dir=tmp_path / "keys") as server:
        assert sorted(p.name for p, _why in server.skipped_keys) == ["junk.key", "truncated.key"]
        port = server.last_endpoint.rsplit(":", 1)[1]
        pub, sec = zmq.auth.load_certificate(good["client_secret"])
        srv, _ = zmq.auth.load_certificate(good["server_public"])
        client = _dealer(f"tcp://127.0.0.1:{port}", curve_publickey=pub, curve_secretkey=sec,
                         curve_serverkey=srv)
        assert _exchange(server, client, [msgpack.packb({"cmd": "status"})],
                         timeout_s=2.0) == {"ok": True, "cmd": "status"}
        client.close()
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 2
    assert any(str(auth / "junk.key") in w for w in warned)
    assert any(str(auth / "truncated.key") in w for w in warned)


def test_authorized_clients_with_no_good_key_is_one_clear_line(tmp_path: Path) -> None:
    keys = generate_keys(tmp_path / "keys")
    (keys["authorized"] / "client.key").write_bytes(b"\x00junk")
    with pytest.raises(ControlError, match=r"no valid client public key .*1 skipped, e\.g\. "
                                           r"client\.key") as info:
        ControlServer("tcp://0.0.0.0:0", Handler(), curve_dir=tmp_path / "keys")
    assert "\n" not in str(info.value)


@pytest.mark.realtime
def test_a_reply_to_a_client_that_left_is_counted_not_lost_silently() -> None:
    """ROUTER_MANDATORY: the reply to a client that disconnected between its request and
    the loop's poll raises EHOSTUNREACH instead of vanishing, and is counted."""
    handler = Handler()
    with ControlServer("tcp://127.0.0.1:0", handler) as server:
        client = _dealer(server.last_endpoint)
        assert _exchange(server, client, [msgpack.packb({"cmd": "status"})]) == {
            "ok": True, "cmd": "status"}
        client.send(msgpack.packb({"cmd": "status"}))
        sock = server._sock
        assert sock is not None
        assert sock.poll(2000, zmq.POLLIN)  # the request is queued in the server
        client.close()
        time.sleep(0.2)  # the disconnect reaches the server's I/O thread
        assert server.poll() == 1
        assert handler.calls == [{"cmd": "status"}] * 2
        assert server.reply_drops == 1
        assert server.reply_drops_by_cause == {"client gone": 1, "queue full": 0}


_IDLE_SERVER = """
import resource, sys, time
resource.setrlimit(resource.RLIMIT_NOFILE, (int(sys.argv[1]), int(sys.argv[2])))
from aero_rt.streams.control import ControlServer
srv = ControlServer("tcp://127.0.0.1:0", lambda c: {"ok": True, "cmd": c["cmd"]})
print(srv.last_endpoint, srv.open_file_limit, flush=True)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:  # the loop's call, at 50 Hz
    srv.poll()
    time.sleep(0.02)
srv.close()
"""


@pytest.mark.slow
@pytest.mark.parametrize(("soft", "hard", "limit_after", "wait_s"), [
    # the soft limit is raised to the hard one: served at once
    (256, 4096, 4096, 2.0),
    # no room to raise it: idle connections are closed after the handshake interval
    (256, 256, 256, 2.0 * HANDSHAKE_IVL_MS / 1000.0),
])
@pytest.mark.realtime
def test_idle_connections_past_the_open_file_limit_do_not_block_status(
    soft: int, hard: int, limit_after: int, wait_s: float
) -> None:
    """300 real idle TCP connections (connected, never a byte sent) against a server whose
    soft open-file limit is 256, held while a status request is sent. Before, ZeroMQ could
    not accept anything more (EMFILE) and the request got no reply for as long as they
    were held (30 s at least: ZeroMQ's default handshake interval)."""
    server = subprocess.Popen(
        [sys.executable, "-c", _IDLE_SERVER, str(soft), str(hard), "20"],
        stdout=subprocess.PIPE, text=True)
    idle: list[socket.socket] = []
    try:
        assert server.stdout is not None
        endpoint, limit = server.stdout.readline().split()
        assert int(limit) == limit_after
        port = int(endpoint.rsplit(":", 1)[1])
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(300)]
        t0 = time.monotonic()
        reply = send_request(endpoint, {"cmd": "status"}, timeout_s=wait_s)
        assert reply == {"ok": True, "cmd": "status"}
        assert time.monotonic() - t0 <= wait_s
        # the idle connections are still open on this side: they were held throughout
        assert all(s.fileno() >= 0 for s in idle)
    finally:
        for s in idle:
            s.close()
        server.kill()
        server.wait()
