"""Bridge wire costs: frame codec time and one transaction's round trip over a pty.

Runs ``aero-rt emulate`` in a subprocess (its own interpreter, as in a real run), opens
``qflex2-serial://`` on its pseudo-terminal and times ``read()`` (one transaction) side by
side with ``read()`` of the in-process ``sim://``. Figures are of this machine, now; compare
them with each other, not with a fixed number.

    python -m benchmarks.bridge_roundtrip
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
import timeit

__all__ = ["main"]


def _percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def _codec() -> None:
    from aero_rt.drivers.bridge import TRANSFER, FrameDecoder, encode_message
    from aero_rt.drivers.qflex2_frame import Command, decode_sensors, encode_command, encode_sensors

    cmd = Command(12.0, -6.0, True, (0.0, 1.0, 0.0))
    miso = encode_sensors(decode_sensors(bytes(51)))
    n = 20000
    t_enc = timeit.timeit(lambda: encode_message(TRANSFER, 1, encode_command(cmd)), number=n)
    msg = encode_message(0x81, 1, bytes(5) + miso)
    dec = FrameDecoder()
    t_dec = timeit.timeit(lambda: decode_sensors(dec.feed(msg)[0].payload[5:]), number=n)
    print(f"codec: encode command + frame {1e6 * t_enc / n:.1f} us, "
          f"unframe + decode sensors {1e6 * t_dec / n:.1f} us (mean of {n})")


def _time_reads(drv: object, n: int) -> list[float]:
    out = []
    read = drv.read  # type: ignore[attr-defined]
    for _ in range(n):
        t0 = time.perf_counter()
        read()
        out.append(1e6 * (time.perf_counter() - t0))
    return out


def main() -> None:
    from aero_rt.drivers.registry import open_driver

    _codec()
    proc = subprocess.Popen([sys.executable, "-m", "aero_rt", "emulate"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        path = line.split(" on ", 1)[1].split()[0]
        n = 2000
        with open_driver(f"qflex2-serial://{path}") as q, open_driver("sim://") as s:
            _time_reads(q, 50)
            _time_reads(s, 50)
            tq = _time_reads(q, n)
            ts = _time_reads(s, n)
            errors = q.failed_transactions  # type: ignore[attr-defined]
        for name, xs in (("qflex2-serial over the emulator's pty", tq), ("sim:// in process", ts)):
            print(f"read(), {name}: median {statistics.median(xs):.0f} us, "
                  f"p99 {_percentile(xs, 0.99):.0f} us, max {max(xs):.0f} us ({n} reads)")
        print(f"ratio of medians: {statistics.median(tq) / statistics.median(ts):.1f}x; "
              f"failed transactions: {errors}")
    finally:
        proc.send_signal(2)
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
