"""Cost of the telemetry calls the loop makes every tick, median and p99 in microseconds.

Side by side, in the same process: ``Publisher.publish`` with no subscriber, with a
reading subscriber, and with a stalled one (every send refused and counted), the msgpack
encoding alone, and ``ControlServer.poll`` idle and with a full queue of requests. Each
call is timed singly in a tight loop, and once more after a 20 ms sleep (the loop's real
situation: the virtual CPU has gone idle between ticks).

Run: ``python -m benchmarks.telemetry``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import msgpack
import numpy as np
import zmq

__all__ = ["main", "measure"]


def _time(fn: Callable[[], object], n: int, sleep_s: float = 0.0) -> tuple[float, float]:
    ns = np.empty(n)
    for i in range(n):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.perf_counter_ns()
        fn()
        ns[i] = time.perf_counter_ns() - t0
    us = ns * 1e-3
    return float(np.median(us)), float(np.percentile(us, 99))


def _subscriber(ctx: zmq.Context, endpoint: str, rcvhwm: int) -> zmq.Socket:  # type: ignore[type-arg]
    """A SUB socket on every topic with a receive queue of ``rcvhwm`` (0: unbounded)."""
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVHWM, rcvhwm)
    sub.connect(endpoint)
    return sub


def measure(n: int = 20_000, n_sleep: int = 200) -> dict[str, tuple[float, float]]:
    """Median and p99 (us) of each call; see the module docstring."""
    from aero_rt.control import ControlServer
    from aero_rt.record import RECORD_DTYPE
    from aero_rt.telemetry import Publisher, encode_payload

    row = np.zeros(1, RECORD_DTYPE)[0]
    extra = {"rt_policy": "fifo", "tripped": False, "trip_reason": ""}
    packer = msgpack.Packer(use_bin_type=True)
    out: dict[str, tuple[float, float]] = {}
    out["encode + msgpack pack"] = _time(lambda: packer.pack(encode_payload(row, extra)), n)

    ctx = zmq.Context.instance()
    with Publisher("tcp://127.0.0.1:0") as pub:
        out["publish, no subscriber"] = _time(lambda: pub.publish(row, extra), n)
        out["publish, no subscriber, after 20 ms sleep"] = _time(
            lambda: pub.publish(row, extra), n_sleep, 0.02)

    with Publisher("tcp://127.0.0.1:0", sndhwm=100_000) as pub:
        sub = _subscriber(ctx, pub.last_endpoint, rcvhwm=0)
        time.sleep(0.3)

        # the subscriber's queue is unbounded (RCVHWM 0) and read afterwards: all delivered
        out["publish, connected subscriber"] = _time(lambda: pub.publish(row, extra), n)
        while sub.poll(100):
            sub.recv_multipart()
        sub.close(linger=0)

    with Publisher("tcp://127.0.0.1:0", sndhwm=1) as pub:
        sub = _subscriber(ctx, pub.last_endpoint, rcvhwm=1)
        time.sleep(0.3)
        refused, deadline = 0, time.monotonic() + 10.0
        while refused < 1000 and time.monotonic() < deadline:
            refused = 0 if pub.publish(row, extra) else refused + 1
        out["publish, stalled subscriber (dropped)"] = _time(lambda: pub.publish(row, extra), n)
        sub.close(linger=0)

    with ControlServer("tcp://127.0.0.1:0", lambda c: {"ok": True}, max_per_poll=8) as srv:
        out["control poll, idle"] = _time(srv.poll, n)
        out["control poll, idle, after 20 ms sleep"] = _time(srv.poll, n_sleep, 0.02)
        client = ctx.socket(zmq.DEALER)
        client.setsockopt(zmq.LINGER, 0)
        client.connect(srv.last_endpoint)
        status = msgpack.packb({"cmd": "status"})
        for _ in range(2000):
            client.send(status)
        time.sleep(0.3)
        out["control poll, 8 queued requests served"] = _time(srv.poll, 200)
        client.close()
    return out


def main() -> None:
    """Print the figures."""
    for name, (median, p99) in measure().items():
        print(f"{name:45s} median {median:8.2f} us   p99 {p99:8.2f} us")


if __name__ == "__main__":
    main()
