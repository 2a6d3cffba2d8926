"""One stalled subscriber for 60 s at 50 Hz, real sockets: the healthy subscriber beside it
gets every tick, and every message the stalled one does not get is counted, by cause,
including those discarded at close.

Before, the stream was an XPUB socket with XPUB_NODROP: once the stalled subscriber's queue
was full, every send was refused for every subscriber (a healthy viewer got nothing after
190 s of a 240 s run), and the messages discarded at close were not counted at all.

The stalled subscriber is a real ZeroMQ SUB in another process, frozen with SIGSTOP (as
Ctrl-Z freezes a viewer): its I/O thread stops reading, so the buffers on its way fill.
They are made small so that this takes seconds, not minutes: its queue at the publisher
holds 10 messages (``sndhwm``), the publisher's kernel send buffer is its default 64 KiB,
and the subscriber's kernel receive buffer is a fixed 4 KiB (left to autotuning, the
kernel kept growing it and absorbed the whole minute, 1 MB). Measured: the first drop at
tick 329 (6.6 s); the original XPUB publisher with the same buffers refused every send from
tick 310 on, for both subscribers. Then the queue stays full for the rest of the minute:
the condition that starved everyone, held for over 30 s at the loop's rate.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq

from aero_rt.record import FIELD_NAMES, RECORD_DTYPE
from aero_rt.telemetry import DEFAULT_TOPIC, Publisher

PERIOD_S = 0.02
TICKS = 3000  # 60 s at 50 Hz


def _row(tick: int) -> np.void:
    buf = np.zeros(1, RECORD_DTYPE)
    for i, name in enumerate(FIELD_NAMES):
        buf[name] = (i + 1) * 1.25 if RECORD_DTYPE[name].kind == "f" else i + 1
    buf["tick"] = tick
    buf["t_s"] = tick * PERIOD_S
    return buf[0]


def _sub(endpoint: str, rcvhwm: int) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, rcvhwm)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SUBSCRIBE, DEFAULT_TOPIC)
    sock.connect(endpoint)
    return sock


_STALLED = """
import json, sys
import msgpack, zmq
s = zmq.Context().socket(zmq.SUB)
s.setsockopt(zmq.RCVHWM, 1)
s.setsockopt(zmq.RCVBUF, 4096)  # a fixed kernel receive buffer: no autotuning
s.setsockopt(zmq.SUBSCRIBE, b"aero.tick")
s.connect(sys.argv[1])
print("ready", flush=True)
sys.stdin.readline()  # frozen (SIGSTOP) meanwhile; a line after SIGCONT: read everything
got = []
while s.poll(1000):
    got.append(msgpack.unpackb(s.recv_multipart()[1])["tick"])
print(json.dumps(got), flush=True)
"""


def _tick(sock: zmq.Socket) -> int:
    return int(msgpack.unpackb(sock.recv_multipart()[1])["tick"])


@pytest.mark.slow
@pytest.mark.realtime
def test_healthy_subscriber_gets_every_tick_while_another_is_stalled_for_60_s() -> None:
    rows = [_row(k) for k in range(TICKS)]
    with Publisher("tcp://127.0.0.1:0", sndhwm=10) as pub:
        stalled = subprocess.Popen([sys.executable, "-c", _STALLED, pub.last_endpoint],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert stalled.stdout is not None and stalled.stdin is not None
            assert stalled.stdout.readline().strip() == "ready"
            healthy = _sub(pub.last_endpoint, rcvhwm=1000)
            deadline = time.monotonic() + 10.0
            while pub.subscribers < 2 and time.monotonic() < deadline:
                pub.flush()
                time.sleep(0.005)
            assert pub.subscribers == 2
            os.kill(stalled.pid, signal.SIGSTOP)
            got: list[int] = []
            first_drop = None
            t0 = time.monotonic()
            for k in range(TICKS):
                pause = t0 + k * PERIOD_S - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                pub.publish(rows[k])
                if first_drop is None and pub.dropped_slow:
                    first_drop = k
                while healthy.poll(0):
                    got.append(_tick(healthy))
            elapsed = time.monotonic() - t0
            while True:  # what the healthy subscriber still has on the way
                pub.flush()
                if not healthy.poll(300):
                    break
                got.append(_tick(healthy))
            each = sorted(d["dropped"] for d in pub.per_subscriber())
            healthy.close()
            before_close = pub.dropped_slow
            pub.close()  # the stalled subscriber's queue is discarded here, and counted
            os.kill(stalled.pid, signal.SIGCONT)
            out, _ = stalled.communicate("go\n", timeout=60)
        finally:
            if stalled.poll() is None:
                os.kill(stalled.pid, signal.SIGCONT)
                stalled.kill()
                stalled.wait()
    received = json.loads(out)
    print(f"first drop at tick {first_drop}; {pub.counts()}; stalled read {len(received)}")

    assert elapsed >= (TICKS - 1) * PERIOD_S  # a real minute at the loop's rate
    assert got == list(range(TICKS))  # every tick, in order, while the other one stalled
    assert first_drop is not None and first_drop < TICKS // 2  # full for more than 30 s
    # every message from the first drop on was dropped, for the stalled subscriber only
    assert before_close == pub.dropped_slow == TICKS - first_drop
    assert each == [0, TICKS - first_drop]  # per subscriber: the healthy one lost none
    assert pub.dropped_at_close == 10 and pub.dropped_gone == 0
    assert pub.drops == pub.dropped_slow + pub.dropped_at_close
    assert pub.no_subscriber == 0
    # what the stalled subscriber read once it woke is exactly what was not counted as
    # dropped: the oldest ticks, up to the ten discarded at close (what the kernel still
    # held was delivered after the close)
    assert received == list(range(first_drop - 10))
    assert 0 < pub.in_kernel_at_close <= len(received)
