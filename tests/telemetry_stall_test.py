"""A subscriber process frozen with SIGSTOP beside a healthy one, a real `aero-rt run` at
1 kHz publishing: the healthy subscriber gets every tick of the record, the loop's timing
stays within the fair bounds, and the frozen one, once resumed with SIGCONT, reports its
gap from the sequence numbers.

The frozen subscriber's whole process stops (its ZeroMQ I/O thread too, as Ctrl-Z freezes
a viewer), so the buffers on its way fill: the publisher's queue for it (``sndhwm``, 1000
by default: one second at 1 kHz), the publisher's 64 KiB kernel send buffer and its own
kernel receive buffer, fixed at 4 KiB (left to autotuning, the kernel grows it to
megabytes and absorbs seconds of the stream). Frozen for 5 s, it loses some 4 s of ticks
and keeps the oldest; the run's end-of-run message tells it the tail.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hosts import free_port
from timing_bounds import SHARED_MACHINE_CONFIG, assert_fair_timing

from aero_rt.runtime.recorder import read_record

T = 0.001  # 1 kHz
DURATION = 7.0
FREEZE_S = 5.0

_READER = """
import json, sys, time
from aero_rt.streams.subscriber import Subscriber
sub = Subscriber(sys.argv[1], rcvbuf_bytes=int(sys.argv[2]))
print("ready", flush=True)
ticks = []
deadline = time.monotonic() + 120.0
while not sub.gaps.ended and time.monotonic() < deadline:
    ticks += [m["tick"] for m in sub.recv_batch(timeout_s=0.1)]
g = sub.gaps
print(json.dumps({"ticks": ticks, "received": g.received, "lost": g.lost, "ended": g.ended,
                  "sent": g.end["sent"] if g.end else None}), flush=True)
"""


def _reader(endpoint: str, rcvbuf: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", _READER, endpoint, str(rcvbuf)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.slow
@pytest.mark.realtime
def test_a_frozen_subscriber_reports_its_gap_and_the_healthy_one_gets_every_tick(
    tmp_path: Path,
) -> None:
    pub = f"tcp://127.0.0.1:{free_port()}"
    control = f"tcp://127.0.0.1:{free_port()}"
    csv = tmp_path / "stall.csv"
    healthy, frozen = _reader(pub, 0), _reader(pub, 4096)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    run = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--rate-hz", "1000", "--duration",
         str(DURATION), "--record", str(csv), "--pub", pub, "--control", control,
         "--disturb", "none", "--quiet", "--config", SHARED_MACHINE_CONFIG],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert run.stdout is not None
        for line in run.stdout:  # the loop is about to fly once it prints its sockets
            if line.startswith("run: telemetry tcp://"):
                break
        time.sleep(0.5)
        os.kill(frozen.pid, signal.SIGSTOP)
        time.sleep(FREEZE_S)
        os.kill(frozen.pid, signal.SIGCONT)
        out, err = run.communicate(timeout=60)
        h = json.loads(healthy.communicate(timeout=60)[0])
        f = json.loads(frozen.communicate(timeout=60)[0])
    finally:
        for proc in (run, healthy, frozen):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.kill()
    assert run.returncode == 0, out + err
    rec = read_record(csv)
    ticks = [int(t) for t in rec["tick"]]
    print(f"\nrecord {len(rec)} rows; healthy got {h['received']}, lost {h['lost']}; frozen "
          f"got {f['received']}, lost {f['lost']} (from seq), ended {f['ended']}; missed "
          f"periods {int(rec['missed'].sum())}, late_us max {rec['late_us'].max():.0f}")
    assert_fair_timing(rec, T)  # the loop's timing: the bounds of tests/timing_test.py
    # the healthy one: every tick of the record, in order, nothing lost
    assert h["ended"] and h["lost"] == 0 and h["ticks"] == ticks
    # the frozen one: resumed, it read on to the end and counted exactly what it missed
    assert f["ended"] and f["sent"] == len(rec)
    assert f["lost"] > 0.4 * FREEZE_S / T  # seconds of ticks dropped for it alone
    assert f["received"] + f["lost"] == len(rec)  # it joined at the first tick, as healthy
    assert f["ticks"] == sorted(set(f["ticks"])) and set(f["ticks"]) < set(ticks)
