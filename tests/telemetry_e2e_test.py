"""End to end: `aero-rt run` on the simulated AERO as a subprocess, with `aero-rt view`,
`aero-rt inject`, a sleeping reader and a request flood attached through real sockets.

Slow: the two real-time runs take 10 s each (marked ``realtime`` and ``slow``); the
lockstep run takes about a second.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from hosts import free_port
from timing_bounds import SHARED_MACHINE_CONFIG, assert_fair_timing, assert_grid_exact

from aero_rt.runtime.recorder import read_record
from aero_rt.streams.rerun_sinks import rerun_executable
from aero_rt.streams.rrd import read_rrd
from aero_rt.streams.viewer import SCALAR_ENTITIES

T = 0.02  # the loop period, s
DURATION = 10.0
PUSH_NM = 1.0  # the injected pitch push, N m for 0.2 s: about 2.5 deg, 30 encoder counts
RAMP_TICKS = 25  # [safety] rampdown_s 0.5 s of the default config, recorded after the run


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "aero_rt", *argv]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return env


@pytest.fixture
def endpoints() -> tuple[str, str]:
    return f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"


@pytest.fixture
def flat_profile(tmp_path: Path) -> Path:
    """Pitch and yaw references held at 0 deg: a disturbance stands out against it."""
    p = tmp_path / "flat.csv"
    p.write_text("t_s,theta_deg,psi_deg\n0,0,0\n1000,0,0\n", encoding="utf-8")
    return p


def _status(control: str) -> dict[str, Any] | None:
    out = subprocess.run(_cli("inject", "status", "--control", control, "--json",
                              "--timeout", "0.5"), capture_output=True, text=True, env=_env())
    return json.loads(out.stdout) if out.returncode == 0 else None


def _wait_flying(control: str, t_s: float, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = _status(control)
        if st is not None and st["t_s"] >= t_s:
            return st
        time.sleep(0.2)
    pytest.fail(f"the loop did not reach t = {t_s} s")


@pytest.mark.realtime
@pytest.mark.slow
def test_run_with_view_and_inject_rrd_matches_the_record_and_the_pitch_recovers(
    tmp_path: Path, endpoints: tuple[str, str], flat_profile: Path,
) -> None:
    pub, control = endpoints
    rrd, csv, twin_csv = tmp_path / "x.rrd", tmp_path / "run.csv", tmp_path / "twin.csv"
    view = subprocess.Popen(
        _cli("view", "--pub", pub, "--save", str(rrd), "--no-spawn", "--idle-exit", "2"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    run: subprocess.Popen[str] | None = None
    try:
        assert view.stdout is not None
        assert view.stdout.readline().startswith("view: subscribed to")  # viewer first
        run = subprocess.Popen(
            _cli("run", "--duration", str(DURATION), "--record", str(csv), "--pub", pub,
                 "--control", control, "--profile", str(flat_profile), "--disturb", "none",
                 "--seed", "0", "--quiet", "--config", SHARED_MACHINE_CONFIG),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        _wait_flying(control, 5.0)
        injected = subprocess.run(
            _cli("inject", "pitch", "--torque", str(PUSH_NM), "--width", "0.2", "--control",
                 control, "--json"), capture_output=True, text=True, env=_env(), timeout=10)
        assert injected.returncode == 0, injected.stderr
        reply = json.loads(injected.stdout)
        assert reply["ok"] is True and reply["kind"] == "pitch_torque"
        run_out, run_err = run.communicate(timeout=60)
        assert run.returncode == 0, run_out + run_err
        view_out, view_err = view.communicate(timeout=60)
        assert view.returncode == 0, view_err
    finally:
        for proc in (view, run):
            if proc is not None and proc.poll() is None:
                proc.kill()
    rec = read_record(csv)
    n = round(DURATION / T)  # the run's deadlines; the ramp-down's rows follow them
    assert_grid_exact(rec)
    assert np.count_nonzero(rec["tick"] >= n) == RAMP_TICKS + 1
    assert rec["v_pitch"][-1] == 0.0 and rec["v_yaw"][-1] == 0.0

    # -- the recording: every tick the stream delivered is there with the record's values
    back = read_rrd(rrd)
    ticks = sorted(back["pitch/theta"])
    share = 100.0 * len(ticks) / len(rec)
    print(f"\nstream -> rrd: {len(ticks)} of {len(rec)} ticks ({share:.2f} %)")
    assert len(ticks) >= 0.99 * len(rec), (len(ticks), len(rec))
    by_tick = {int(t): i for i, t in enumerate(rec["tick"])}
    rows = rec[[by_tick[t] for t in ticks]]
    for entity, field, factor, _n, _c in SCALAR_ENTITIES:
        got = np.array([back[entity][t] for t in ticks])
        # the CSV keeps 10 significant digits (%.10g): equal to that precision
        np.testing.assert_allclose(got, rows[field] * factor, rtol=1e-9, atol=1e-12,
                                   err_msg=entity)
    assert [back["controller/i_s"][t] for t in ticks] == [f"I_s = {i}" for i in rows["i_s"]]
    received = int(re.search(r"view: (\d+) messages", view_out).group(1))  # type: ignore[union-attr]
    assert received == len(ticks)  # every message the bridge took is in the file
    verify = subprocess.run([rerun_executable(), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr

    # -- the disturbance is in the record at the time the loop acknowledged it
    on = np.flatnonzero(rec["d_pitch"] != 0.0)
    assert on.size > 0
    t_on = rec["t_s"][on]
    assert reply["t_s"] <= t_on[0] <= reply["t_s"] + 3 * T
    assert 0.2 - 2 * T <= t_on[-1] - t_on[0] <= 0.2 + 2 * T  # 0.2 s pulse
    assert rec["d_pitch"][on].max() == pytest.approx(PUSH_NM, rel=1e-6)

    # -- and the pitch recovers: back onto an undisturbed twin (lockstep, same sim)
    twin = subprocess.run(
        _cli("run", "--lockstep", "--duration", str(DURATION), "--record", str(twin_csv),
             "--profile", str(flat_profile), "--disturb", "none", "--seed", "0",
             "--no-telemetry", "--quiet"), capture_output=True, text=True, env=_env())
    assert twin.returncode == 0, twin.stderr
    tw = read_record(twin_csv)
    assert list(tw["tick"][: n]) == list(range(n))  # lockstep: row k is tick k
    # compare tick by tick (a loaded machine may skip a deadline in the real-time run: the
    # simulated AERO still moves on real time, so tick k is t = k T in both)
    # The push is measured from the real-time run's deviation just before it: what late
    # wake-ups did to the run before the push (a steady few counts, decaying with the loop)
    # is not the push's.
    flying = rec[rec["tick"] < n]
    dev = np.degrees(flying["theta"] - tw["theta"][flying["tick"]])
    t = flying["tick"] * T
    t0 = t_on[0]
    before, during = dev[(t >= t0 - 1.0) & (t < t0)], dev[(t >= t0) & (t < t0 + 1.0)]
    level = before[-1]  # the deviation at the last tick before the push
    wander, moved = np.abs(before - level).max(), np.abs(during - level).max()
    after = np.abs(dev[t >= t0 + 3.0])
    print(f"pitch vs undisturbed twin (deg): {level:.3f} before the push (wandering "
          f"{wander:.3f} in its last second), moved {moved:.3f} by it, at most {after.max():.3f} "
          f"from 3 s after; pulse at {t0:.2f} s, acknowledged at {reply['t_s']:.2f} s")
    timing = next((ln for ln in run_out.splitlines() if ln.startswith("timing")), run_out[-300:])
    assert moved > 0.5, timing  # the push moved the pitch visibly (deg)
    assert moved > 5 * wander, timing
    assert after.size > 0 and after.max() < 0.25 * moved, timing  # back onto the twin


def _tick_subscriber(endpoint: str, **options: int) -> zmq.Socket[Any]:
    """A SUB socket on the tick topic with a one-message queue (RCVHWM 1) and no linger;
    ``options`` are further socket options by name (``RCVBUF=4096``), set before connect."""
    sock: zmq.Socket[Any] = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 1)
    sock.setsockopt(zmq.LINGER, 0)
    for name, value in options.items():
        sock.setsockopt(getattr(zmq, name), value)
    sock.setsockopt(zmq.SUBSCRIBE, b"aero.tick")
    sock.connect(endpoint)
    return sock


class _SleepingReader(threading.Thread):
    """A subscriber that takes one message per second (the queue ahead of it fills)."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.sock = _tick_subscriber(endpoint)
        self.stop = threading.Event()
        self.got = 0

    def run(self) -> None:
        while not self.stop.wait(1.0):
            if self.sock.poll(0):
                self.sock.recv_multipart()
                self.got += 1
        self.sock.close()


class _Flood(threading.Thread):
    """Control requests as fast as the socket takes them: status, garbage, unknown."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDTIMEO, 100)
        self.sock.connect(endpoint)
        self.stop = threading.Event()
        self.sent = 0
        self.ok = 0
        self.errors = 0
        self.payloads = [msgpack.packb({"cmd": "status"}), b"\xc1",
                         msgpack.packb({"cmd": "launch"}), b"x" * 2000]

    def run(self) -> None:
        while not self.stop.is_set():
            if self.sent - self.ok - self.errors < 64:
                try:
                    self.sock.send(self.payloads[self.sent % 4])
                    self.sent += 1
                except zmq.Again:
                    pass
            while self.sock.poll(0):
                reply = msgpack.unpackb(self.sock.recv())
                if reply["ok"]:
                    self.ok += 1
                else:
                    self.errors += 1
            if self.sent - self.ok - self.errors >= 64:
                self.sock.poll(5)
        self.sock.close()


@pytest.mark.realtime
@pytest.mark.slow
def test_sleeping_reader_and_request_flood_leave_the_loop_timing_within_bounds(
    tmp_path: Path, endpoints: tuple[str, str], flat_profile: Path,
) -> None:
    pub, control = endpoints
    csv = tmp_path / "run.csv"
    reader, flood = _SleepingReader(pub), _Flood(control)
    run = subprocess.Popen(
        _cli("run", "--duration", str(DURATION), "--record", str(csv), "--pub", pub,
             "--control", control, "--profile", str(flat_profile), "--disturb", "none",
             "--quiet", "--config", SHARED_MACHINE_CONFIG),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        reader.start()
        _wait_flying(control, 0.5)
        flood.start()
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        flood.stop.set()
        reader.stop.set()
        flood.join(5)
        reader.join(5)
    assert run.returncode == 0, out + err
    rec = read_record(csv)
    assert_fair_timing(rec, T)  # the bounds of tests/timing_test.py
    # the flood was served at the bounded rate (8 per tick at most), and every request got
    # its answer: status ok, each malformed one an error
    print(f"\nflood: {flood.sent} sent, {flood.ok} ok, {flood.errors} error replies; sleeping "
          f"reader got {reader.got}; late_us median {np.median(rec['late_us']):.1f}, "
          f"max {rec['late_us'].max():.1f}; drops {rec['drops'][-1]}")
    assert flood.ok + flood.errors > 1000
    assert flood.ok + flood.errors <= 8 * len(rec) + 64
    assert flood.errors >= 2 * flood.ok  # 3 of every 4 requests are malformed
    assert reader.got >= 5
    assert np.all(np.diff(rec["drops"]) >= 0)
    assert "run: telemetry:" in out


def test_a_stalled_subscriber_sees_its_losses_from_seq_in_a_lockstep_run(
    tmp_path: Path, endpoints: tuple[str, str],
) -> None:
    """Lockstep (as fast as the sim goes): 30000 ticks (about 9 MB) in a few seconds
    overflow a subscriber that never reads, whatever the kernel buffers on loopback; the
    publisher hands every message to libzmq (the record's drops stay 0) and the subscriber
    finds exactly what it lost from the gaps in seq and the count the summary prints."""
    pub, control = endpoints
    cfg = tmp_path / "hwm.toml"
    cfg.write_text("[telemetry]\nsndhwm = 10\n", encoding="utf-8")
    csv = tmp_path / "lockstep.csv"
    # a small kernel receive buffer (no autotuning): otherwise loopback TCP can buffer
    # megabytes, the whole run fits in flight and nothing is ever dropped
    sock = _tick_subscriber(pub, RCVBUF=4096, RECONNECT_IVL=10, RECONNECT_IVL_MAX=0)
    try:
        run = subprocess.run(
            _cli("run", "--lockstep", "--duration", "600", "--record", str(csv), "--pub", pub,
                 "--control", control, "--config", str(cfg), "--disturb", "none", "--quiet"),
            capture_output=True, text=True, env=_env(), timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr
        got = []
        while sock.poll(300):
            got.append(msgpack.unpackb(sock.recv_multipart()[1])["seq"])
    finally:
        sock.close()
    rec = read_record(csv)
    assert np.all(rec["drops"] == 0)  # nothing the publisher could not hand over
    line = next(ln for ln in run.stdout.splitlines() if ln.startswith("run: telemetry:"))
    found = re.search(r"(\d+) messages published \(seq 0\.\.(\d+)", line)
    assert found is not None, line
    published, last = int(found.group(1)), int(found.group(2))
    assert last == published - 1 and published == len(rec)
    assert got and got == sorted(set(got))  # in order, none twice
    gaps = sum(b - a - 1 for a, b in itertools.pairwise(got)) + (last - got[-1])
    assert gaps > published // 2  # most of the run was lost for it, and it can tell
    assert len(got) + gaps == published - got[0]  # every seq from its first: got or a gap
    print(f"\nlockstep: {published} published, the stalled reader joined at seq {got[0]}, "
          f"got {len(got)}, lost {gaps} (from seq)")


@pytest.mark.realtime
def test_view_beside_a_1khz_real_time_run_records_every_tick_and_exits_at_its_end(
    tmp_path: Path, endpoints: tuple[str, str],
) -> None:
    """`aero-rt view --save` started first, a 2 s run at 1000 Hz (real time, not lockstep):
    the view ends by itself at the run's end-of-run message, says it lost nothing, and the
    .rrd read back with Rerun's reader holds every tick of the record."""
    pub, control = endpoints
    rrd, csv = tmp_path / "k.rrd", tmp_path / "k.csv"
    view = subprocess.Popen(_cli("view", "--pub", pub, "--save", str(rrd), "--no-spawn"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env())
    try:
        assert view.stdout is not None
        assert view.stdout.readline().startswith("view: subscribed to")
        run = subprocess.run(
            _cli("run", "--rate-hz", "1000", "--duration", "2", "--record", str(csv), "--pub",
                 pub, "--control", control, "--disturb", "none", "--quiet", "--config",
                 SHARED_MACHINE_CONFIG), capture_output=True, text=True, env=_env(), timeout=60)
        assert run.returncode == 0, run.stdout + run.stderr
        view_out, view_err = view.communicate(timeout=30)  # no --idle-exit: it ends itself
    finally:
        if view.poll() is None:
            view.kill()
    assert view.returncode == 0, view_err
    assert "lost 0 (from seq)" in view_out and "the run ended" in view_out, view_out
    rec = read_record(csv)
    back = read_rrd(rrd)
    assert len(rec) >= 2000
    for entity in ("pitch/theta", "voltage/v_pitch", "timing/late_us", "controller/i_s"):
        assert sorted(back[entity]) == sorted(int(t) for t in rec["tick"]), entity


@pytest.mark.realtime
@pytest.mark.slow
def test_inject_reference_step_then_stop_ramps_down_and_exits_cleanly(
    tmp_path: Path, endpoints: tuple[str, str], flat_profile: Path,
) -> None:
    pub, control = endpoints
    csv = tmp_path / "stop.csv"
    run = subprocess.Popen(
        _cli("run", "--duration", "30", "--record", str(csv), "--pub", pub, "--control",
             control, "--profile", str(flat_profile), "--disturb", "none", "--quiet",
             "--config", SHARED_MACHINE_CONFIG),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        _wait_flying(control, 1.0)

        def inject(*argv: str) -> dict[str, Any]:
            done = subprocess.run(_cli("inject", *argv, "--control", control, "--json"),
                                  capture_output=True, text=True, env=_env(), timeout=10)
            assert done.returncode == 0, done.stderr
            return json.loads(done.stdout)

        ref = inject("ref", "--theta-deg", "10")
        assert ref["ok"] and ref["theta_ref_deg"] == pytest.approx(10.0)
        bad = subprocess.run(_cli("inject", "ref", "--theta-deg", "80", "--control", control),
                             capture_output=True, text=True, env=_env(), timeout=10)
        assert bad.returncode == 1 and "soft limit" in bad.stderr  # refused, nothing changed
        time.sleep(0.3)
        status = inject("status")
        assert status["theta_ref_deg"] == pytest.approx(10.0)
        stop = inject("stop")
        assert stop == {"ok": True, "stopping": True}
        out, err = run.communicate(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, out + err
    rec = read_record(csv)
    assert len(rec) < 10 / T  # stopped long before the 30 s
    t_ref = rec["t_s"][np.flatnonzero(np.isclose(np.degrees(rec["theta_ref"]), 10.0))]
    assert t_ref.size > 0 and t_ref[0] <= status["t_s"]
    assert rec["v_pitch"][-1] == 0.0 and rec["v_yaw"][-1] == 0.0  # safe state at the end
    tail = np.abs(rec["v_pitch"][-RAMP_TICKS:])
    envelope = 24.0 * np.arange(RAMP_TICKS - 1, -1, -1) / (RAMP_TICKS - 1)
    assert np.all(tail <= envelope + 1e-9)  # the controller faded out to 0 V...
    assert tail[0] > 1.0  # ...from where it was: ramped down, not cut


@pytest.mark.realtime
@pytest.mark.slow
def test_disturb_on_a_hardware_backend_is_refused_with_a_clear_reply(
    tmp_path: Path, endpoints: tuple[str, str],
) -> None:
    """The hardware code path (qflex2-serial:// over a pseudo-terminal to `aero-rt
    emulate`, the project's emulated AERO): a disturbance request is refused, saying
    why, and changes nothing; status is still served, and a stop ends the run."""
    pub, control = endpoints
    emu = subprocess.Popen(_cli("emulate", "--duration", "30"), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=_env())
    run: subprocess.Popen[str] | None = None
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        assert " on /dev/" in line, line
        tty = line.split(" on ", 1)[1].split()[0]
        csv = tmp_path / "hw.csv"
        run = subprocess.Popen(
            _cli("run", "--driver", f"qflex2-serial://{tty}?max_bad=50", "--config",
                 SHARED_MACHINE_CONFIG, "--duration", "30", "--record",
                 str(csv), "--pub", pub, "--control", control, "--disturb", "none", "--quiet"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        _wait_flying(control, 1.0)
        refused = subprocess.run(
            _cli("inject", "pitch", "--torque", "0.4", "--width", "0.2", "--control",
                 control), capture_output=True, text=True, env=_env(), timeout=10)
        assert refused.returncode == 1
        assert refused.stderr.startswith("refused: disturb: driver ")
        assert "cannot inject disturbances" in refused.stderr
        assert refused.stderr.count("\n") == 1
        assert _status(control) is not None
        stop = subprocess.run(_cli("inject", "stop", "--control", control), capture_output=True,
                              text=True, env=_env(), timeout=10)
        assert stop.returncode == 0, stop.stderr
        out, err = run.communicate(timeout=30)
        assert run.returncode == 0, out + err
    finally:
        for proc in (run, emu):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(10)
    rec = read_record(csv)
    assert np.all(rec["d_pitch"] == 0.0)
