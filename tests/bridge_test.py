"""The aero-rt bridge framing: CRC, message layout, stream decoding and resynchronisation."""

from __future__ import annotations

import math
import random
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from aero_rt.drivers.bridge import (
    HELLO,
    MAX_FRAME,
    MAX_PAYLOAD,
    TRANSFER,
    TRANSFER_REPLY,
    FrameDecoder,
    Message,
    crc16_ccitt_false,
    encode_hello_reply,
    encode_message,
    encode_transfer_reply,
    parse_hello_reply,
    parse_transfer_reply,
)
from aero_rt.drivers.errors import ProtocolError
from hypothesis import given
from hypothesis import strategies as st


def crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit, straight from its definition (independent of the code)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


messages = st.builds(Message, st.integers(0, 255), st.integers(0, 255),
                     st.binary(max_size=MAX_PAYLOAD))


def test_crc_catalogue_check_value() -> None:
    # CRC-16/CCITT-FALSE check value from the CRC catalogue: "123456789" -> 0x29B1
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc_bitwise(b"123456789") == 0x29B1


@given(st.binary(max_size=200))
def test_crc_matches_bitwise_definition(data: bytes) -> None:
    assert crc16_ccitt_false(data) == crc_bitwise(data)


def test_message_layout_by_hand() -> None:
    body = bytes((0x02, 0x07, 0x00))  # HELLO, seq 7, no payload
    crc = crc_bitwise(body)
    assert encode_message(HELLO, 7) == b"\xa5\x5a" + body + bytes((crc >> 8, crc & 0xFF))
    msg = encode_message(TRANSFER, 255, bytes(51))
    assert len(msg) == 58 and msg[4] == 51
    reply = encode_message(TRANSFER_REPLY, 1, encode_transfer_reply(3, 0xDEADBEEF, bytes(51)))
    assert len(reply) == 63 <= MAX_FRAME  # fits one 64-byte HID report
    assert reply[5:10] == bytes.fromhex("03deadbeef")  # rejected, t_us high byte first


@pytest.mark.parametrize("args, match", [
    ((256, 0, b""), "message type 256"),
    ((1, -1, b""), "sequence number -1"),
    ((1, 0, bytes(MAX_PAYLOAD + 1)), "expected at most 57"),
])
def test_encode_refuses_bad_fields(args: tuple[int, int, bytes], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        encode_message(*args)


@given(st.lists(messages, max_size=20), st.randoms(use_true_random=False))
def test_stream_round_trip_any_chunking(msgs: list[Message], rnd: random.Random) -> None:
    stream = b"".join(encode_message(*m) for m in msgs)
    dec = FrameDecoder()
    out: list[Message] = []
    i = 0
    while i < len(stream):
        n = rnd.randint(1, 70)
        out += dec.feed(stream[i:i + n])
        i += n
    assert out == msgs
    assert (dec.crc_errors, dec.length_errors, dec.garbage_bytes, dec.pending) == (0, 0, 0, 0)


@given(st.lists(st.tuples(st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b"")),
                          messages), max_size=12))
def test_resync_after_garbage_without_markers(parts: list[tuple[bytes, Message]]) -> None:
    stream = b"".join(junk + encode_message(*m) for junk, m in parts)
    dec = FrameDecoder()
    assert dec.feed(stream) == [m for _, m in parts]
    assert dec.garbage_bytes == sum(len(j) for j, _ in parts)


def test_resync_after_garbage_with_markers_and_corruption() -> None:
    rnd = random.Random(7)
    good = [Message(TRANSFER_REPLY, k, bytes(rnd.randrange(256) for _ in range(56)))
            for k in range(200)]
    stream = bytearray()
    expected = []
    corrupted = 0
    for m in good:
        r = rnd.random()
        if r < 0.2:  # junk full of half and whole markers
            stream += bytes(rnd.choice((0xA5, 0x5A, rnd.randrange(256)))
                            for _ in range(rnd.randint(1, 20)))
        frame = bytearray(encode_message(*m))
        if 0.2 <= r < 0.35:  # one flipped bit anywhere after the marker
            frame[rnd.randrange(2, len(frame))] ^= 1 << rnd.randrange(8)
            corrupted += 1
        else:
            expected.append(m)
        stream += frame
    dec = FrameDecoder()
    out = []
    for i in range(0, len(stream), 13):
        out += dec.feed(bytes(stream[i:i + 13]))
    assert out == expected
    assert dec.crc_errors + dec.length_errors >= corrupted > 0


def test_truncated_message_then_good_ones() -> None:
    a = encode_message(TRANSFER_REPLY, 1, bytes(56))
    b = encode_message(TRANSFER_REPLY, 2, bytes(range(56)))
    dec = FrameDecoder()
    assert dec.feed(a[:30] + b + b) == [Message(TRANSFER_REPLY, 2, bytes(range(56)))] * 2
    assert dec.crc_errors == 1


def test_oversized_length_counted_and_skipped() -> None:
    dec = FrameDecoder()
    good = encode_message(HELLO, 9)
    assert dec.feed(b"\xa5\x5a\x01\x00\xff" + good) == [Message(HELLO, 9, b"")]
    assert dec.length_errors == 1


def test_split_marker_across_chunks() -> None:
    msg = encode_message(HELLO, 3)
    dec = FrameDecoder()
    assert dec.feed(b"\x00" + msg[:1]) == []
    assert dec.feed(msg[1:]) == [Message(HELLO, 3, b"")]
    assert dec.garbage_bytes == 1


def test_payload_helpers() -> None:
    r = parse_transfer_reply(encode_transfer_reply(300, (1 << 32) + 5, bytes(range(51))))
    assert r.rejected == 300 % 256 and r.t_us == 5 and r.miso == bytes(range(51))
    with pytest.raises(ProtocolError, match="55 bytes: expected 56"):
        parse_transfer_reply(bytes(55))
    h = parse_hello_reply(encode_hello_reply("lab bridge"))
    assert (h.version, h.frame_len, h.name) == (1, 51, "lab bridge")
    with pytest.raises(ProtocolError, match="expected at least 2"):
        parse_hello_reply(b"\x01")


# --------------------------------------------------------------------------- the firmware sketch
#
# The reference bridge sketch, compiled for this PC against deploy/firmware/host (Arduino
# calls on Linux: Serial is a pty, SPI a fake AERO that logs every frame) and driven by the
# real qflex2-serial driver. This checks the sketch's framing, CRC, resync and watchdog
# logic; it does not check the sketch on a board (SPI timing, AVR, USB serial).

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / "deploy" / "firmware"


@pytest.fixture(scope="module")
def bridge_host(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cxx = shutil.which("g++")
    if cxx is None:
        pytest.skip("g++ not installed: cannot build the bridge sketch for the host")
    exe = tmp_path_factory.mktemp("fw") / "aero_bridge_host"
    host = FIRMWARE / "host"
    subprocess.run(
        [cxx, "-std=c++17", "-Wall", "-Wextra", "-Werror", "-O1", f"-I{host}",
         "-include", str(host / "arduino_host.h"),
         "-x", "c++", str(FIRMWARE / "aero_bridge" / "aero_bridge.ino"),
         "-x", "none", str(host / "host_main.cpp"), "-o", str(exe)],
        check=True, capture_output=True, timeout=120,
    )
    return exe


def _spi_log(path: Path) -> list[tuple[int, int, bytes]]:
    rows = []
    for line in path.read_text().splitlines():
        mode, clock, frame = line.split()
        rows.append((int(mode), int(clock), bytes.fromhex(frame)))
    return rows


@pytest.mark.realtime
def test_firmware_sketch_speaks_the_protocol(bridge_host: Path, tmp_path: Path) -> None:
    from aero_rt.drivers.qflex2 import Qflex2Driver
    from aero_rt.drivers.registry import open_driver

    log = tmp_path / "spi.log"
    proc = subprocess.Popen([str(bridge_host), str(log)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        drv = open_driver(f"qflex2-serial://{path}")
        assert isinstance(drv, Qflex2Driver)
        with drv:
            assert drv.bridge_name == "aero-rt bridge (Arduino, untested)"
            m = drv.read()  # the fake AERO counts one pitch count per frame after the preset
            assert abs(m.theta - math.radians(-60.0)) < 4 * 2 * math.pi / 2048
            drv.activate()
            drv.read()
            drv.write(12.0, -6.0)
            drv.transport.write(b"\xff\xa5\x5a\xa5" + encode_message(TRANSFER, 0, bytes(51))[:-1]
                                + b"\x00")  # garbage, then a request with a broken CRC
            drv.read()
            assert drv.errors["bridge_rejected"] >= 1
            assert drv.bad_replies == 0  # the sketch's replies all parse
        time.sleep(0.25)  # silence: the sketch's watchdog must send its safe frame
    finally:
        proc.kill()
        proc.wait()
    frames = _spi_log(log)
    assert all(mode == 2 and clock == 1_000_000 and len(f) == 51 for mode, clock, f in frames)
    core = [f[15:] for _, _, f in frames]
    assert any(c[3:7] == bytes.fromhex("81f4ff06") for c in core)  # 12 V / -6 V, enabled
    i_last_host = max(i for i, f in enumerate(frames) if f[2][3:5] == b"\x03\xe7")  # LED red
    assert core[i_last_host][2] & 0x0F and core[i_last_host][3:7] == bytes(4)  # disabled, 0
    watchdog = frames[i_last_host + 1:]
    assert watchdog, "no watchdog frame after the host went quiet"
    for _, _, f in watchdog:
        assert f[7:9] == b"\x03\xe7" and f[3:7] == bytes(4)  # LED blue only
        assert f[17] & 0x0F and f[18:22] == bytes(4)  # motor words written as 0, enable clear
