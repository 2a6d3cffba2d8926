"""The Rerun bridge (aero_rt.streams.viewer, rerun_sinks, rrd; aero-rt view): real Rerun
recordings read back with Rerun's own reader (rr.chunk.RrdReader), real ZeroMQ sockets, the
real `rerun rrd verify`."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from hosts import free_port, host_address

from aero_rt import cli
from aero_rt.runtime.record import FIELD_NAMES, RECORD_DTYPE
from aero_rt.streams.message import StreamError, encode_payload
from aero_rt.streams.publisher import Publisher
from aero_rt.streams.rerun_sinks import ViewerError, make_recording, rerun_executable
from aero_rt.streams.rrd import read_rrd
from aero_rt.streams.subscriber import Subscriber
from aero_rt.streams.viewer import SCALAR_ENTITIES, Bridge, pump


def _messages(ticks: list[int], t0: float = 0.0) -> list[dict[str, Any]]:
    """Stream payloads with values that differ per field and per tick; ``seq`` is the tick
    (a publisher that sent every tick: a tick missing from ``ticks`` is lost on the way)."""
    buf = np.zeros(len(ticks), RECORD_DTYPE)
    k = np.asarray(ticks, dtype=float)
    for j, name in enumerate(FIELD_NAMES):
        buf[name] = np.sin(0.1 * k + j) * (j + 1)
    buf["tick"] = ticks
    buf["t_s"] = t0 + 0.02 * k
    buf["i_s"] = 1 + (np.asarray(ticks) // 50) % 2
    buf["missed"] = np.asarray(ticks) % 3
    buf["drops"] = np.asarray(ticks) // 10
    return [encode_payload(row, {"rt_policy": "fifo"}, seq=int(row["tick"])) for row in buf]


class _CountingRecording:
    """Wraps a RecordingStream to count send_columns calls (everything else passes)."""

    def __init__(self, rec: Any) -> None:
        self._rec = rec
        self.send_columns_calls = 0
        self.log_calls = 0

    def send_columns(self, *a: Any, **k: Any) -> None:
        self.send_columns_calls += 1
        self._rec.send_columns(*a, **k)

    def log(self, *a: Any, **k: Any) -> None:
        self.log_calls += 1
        self._rec.log(*a, **k)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)


@pytest.mark.realtime
def test_bridge_batches_and_the_rrd_holds_every_tick_with_equal_values(tmp_path: Path) -> None:
    path = tmp_path / "x.rrd"
    msgs = _messages(list(range(300)))
    rec = _CountingRecording(make_recording(save=path))
    bridge = Bridge(rec, voltage_limit=24.0, capacity=64)
    styles = rec.log_calls
    for m in msgs:
        bridge.add(m)
    bridge.close()
    # batches, not one call per scalar: ceil(300 / 64) = 5 batches, one call per entity each
    # + period, limits x2, lost, i_s, state, clipped lateness
    n_entities = len(SCALAR_ENTITIES) + 1 + 6
    assert bridge.stats.batches == 5
    assert rec.send_columns_calls == 5 * n_entities
    # nothing logged row by row: only the lateness histogram, at the first batch (once a
    # second) and its final counts at close
    assert rec.log_calls == styles + 2

    back = read_rrd(path)
    for entity, field, factor, _name, _c in SCALAR_ENTITIES:
        series = back[entity]
        assert sorted(series) == list(range(300)), entity
        for m in msgs:
            want = m[field] * factor
            assert series[m["tick"]] == pytest.approx(want, rel=1e-15, abs=0.0), entity
    assert back["pitch/theta"][10] == pytest.approx(math.degrees(msgs[10]["theta"]), rel=1e-15)
    assert all(back["controller/i_s"][m["tick"]] == f"I_s = {m['i_s']}" for m in msgs)
    assert set(back["controller/state"].values()) == {"ok"}
    assert set(back["voltage/limit_pos"].values()) == {24.0}
    assert set(back["voltage/limit_neg"].values()) == {-24.0}
    reader = rr.chunk.RrdReader(str(path))
    assert reader.blueprints(), "the default blueprint is stored with the recording"
    verify = subprocess.run([rerun_executable(), "rrd", "verify", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr


def test_lost_ticks_trips_and_a_loop_restart_are_shown(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    first = _messages([0, 1, 2, 5, 6])  # 3, 4 lost on the way
    tripped = dict(first[-1], tripped=True, trip_reason="pitch beyond the soft limit", seq=7)
    second = _messages([0, 1, 2], t0=0.0)  # the loop restarted: ticks from 0 again
    bridge = Bridge(make_recording(save=path), capacity=4)
    for m in [*first, tripped, *second]:
        bridge.add(m)
    bridge.close()
    assert (bridge.stats.lost, bridge.stats.restarts, bridge.stats.received) == (2, 1, 9)
    back = read_rrd(path)
    assert back["counters/lost"][6] == 2.0
    assert back["controller/state"][6] == "tripped: pitch beyond the soft limit"
    # the time axis continues after a restart instead of overwriting the first run
    times = []
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        if chunk.entity_path == "/pitch/theta":
            batch = chunk.to_record_batch()
            if "time" in batch.schema.names:
                times += [ns * 1e-9 for ns in batch.column("time").cast(pa.int64()).to_pylist()]
    # first run at 0..0.12 s (tick 6 twice: the trip message), the second from 0.14 s on
    assert sorted(times) == pytest.approx([0.0, 0.02, 0.04, 0.10, 0.12, 0.12, 0.14, 0.16, 0.18],
                                          abs=1e-9)


def test_memory_is_bounded_by_the_column_capacity() -> None:
    rec = _CountingRecording(rr.RecordingStream("aero-rt-test"))
    rec.set_sinks(rr.FileSink(os.devnull))
    bridge = Bridge(rec, capacity=32)
    arrays = [id(a) for a in bridge._cols.values()]
    for m in _messages(list(range(1000))):
        bridge.add(m)
        assert bridge._n < 32
    assert [id(a) for a in bridge._cols.values()] == arrays
    assert all(a.shape == (32,) for a in bridge._cols.values())
    bridge.close()


def _publish_ticks(endpoint: str, ticks: range, started: threading.Event | None = None,
                   reader: bool = False) -> None:
    """Publish ``ticks`` on ``endpoint``, one per 2 ms; ``reader``: first wait (up to 5 s)
    for a subscriber's connection, so that only its subscription's slow join loses ticks."""
    deadline = time.monotonic() + 5.0
    while True:  # ZeroMQ frees a listening port asynchronously after a close
        try:
            pub = Publisher(endpoint)
            break
        except StreamError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    if started is not None:
        started.set()
    joined_by = time.monotonic() + 5.0
    while reader and not pub.connected and time.monotonic() < joined_by:
        time.sleep(0.01)
    buf = np.zeros(1, RECORD_DTYPE)
    for k in ticks:
        buf["tick"], buf["t_s"] = k, 0.02 * k
        pub.publish(buf[0])
        time.sleep(0.002)
    pub.close()


@pytest.mark.realtime
def test_bridge_started_before_the_loop_and_a_loop_restart_both_recover(tmp_path: Path) -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    path = tmp_path / "restart.rrd"
    sub = Subscriber(endpoint)  # no publisher yet

    def two_runs() -> None:
        time.sleep(0.3)
        _publish_ticks(endpoint, range(200), reader=True)
        time.sleep(0.3)
        _publish_ticks(endpoint, range(200), reader=True)

    th = threading.Thread(target=two_runs)
    th.start()
    bridge = Bridge(make_recording(save=path))
    stats = pump(sub, bridge, idle_exit_s=1.5, duration_s=20.0, follow=True)
    th.join()
    sub.close()
    bridge.close()
    assert stats.restarts == 1
    assert stats.runs_ended == 2  # --follow: on past the first run's end-of-run message
    assert stats.received >= 380  # only a slow-joiner tick or two at each start may be lost
    assert len(read_rrd(path)["pitch/theta"]) >= 190


@pytest.mark.realtime
def test_a_restarted_bridge_picks_up_a_running_loop(tmp_path: Path) -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    started = threading.Event()
    th = threading.Thread(target=_publish_ticks, args=(endpoint, range(1500), started))
    th.start()
    started.wait(5.0)
    got = []
    for i in range(2):
        with Subscriber(endpoint) as sub:
            bridge = Bridge(make_recording(save=tmp_path / f"v{i}.rrd"))
            got.append(pump(sub, bridge, duration_s=0.5).received)
            bridge.close()
    th.join()
    assert min(got) > 50, got


def test_serve_binds_the_grpc_server_to_loopback_only() -> None:
    port = free_port()
    rec = make_recording(serve_port=port)
    try:
        listening = Path("/proc/net/tcp").read_text().splitlines()[1:]
        local = {ln.split()[1] for ln in listening if ln.split()[3] == "0A"}  # LISTEN
        assert f"0100007F:{port:04X}" in local  # 127.0.0.1
        assert f"00000000:{port:04X}" not in local  # not 0.0.0.0
    finally:
        rec.disconnect()


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["view", "--no-spawn"], "no sink: no display"),
        (["view", "--save", "/nonexistent-dir/x.rrd", "--no-spawn"],
         "argument --save: '/nonexistent-dir/x.rrd' cannot be written (no directory "
         "/nonexistent-dir)"),
        (["view", "--save", "x.rrd", "--idle-exit", "0"],
         "argument --idle-exit: expected a number of seconds > 0"),
    ],
)
def test_view_cli_refuses_with_one_line(argv: list[str], match: str, capsys, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1


def test_make_recording_without_sinks_is_refused() -> None:
    with pytest.raises(ViewerError, match="no sink"):
        make_recording()


def test_a_busy_serve_port_is_one_clear_line() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ViewerError, match=rf"--serve {port}: 127.0.0.1:{port} is taken"):
            make_recording(serve_port=port)


@pytest.mark.realtime
def test_view_cli_saves_a_run_and_exits_at_its_end_follow_waits_for_sigterm(
        tmp_path: Path) -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    procs = []
    for name, extra in (("once", []), ("follow", ["--follow"])):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "aero_rt", "view", "--pub", endpoint, "--save",
             str(tmp_path / f"{name}.rrd"), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    once, follow = procs
    try:
        for proc in procs:
            assert proc.stdout is not None
            first = proc.stdout.readline()  # printed once subscribed: the bridge is listening
            assert first.startswith("view: subscribed to"), first
        time.sleep(0.2)
        _publish_ticks(endpoint, range(300))  # ends with the end-of-run message
        out, err = once.communicate(timeout=30)  # exits by itself
        time.sleep(1.0)
        assert follow.poll() is None, "--follow waits for the next run"
        follow.terminate()
        out_f, err_f = follow.communicate(timeout=30)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    assert once.returncode == 0, err
    assert follow.returncode == 0, err_f
    assert "lost 0 (from seq)" in out and "the run ended" in out, out
    assert "stopped before the run's end" not in out_f and "lost 0 (from seq)" in out_f, out_f
    ticks = sorted(read_rrd(tmp_path / "once.rrd")["pitch/theta"])
    assert len(ticks) >= 290 and ticks == list(range(ticks[0], 300))
    # --save alone batches every 2 s: the ~0.7 s of data is one or two chunks per entity
    chunks = [c for c in rr.chunk.RrdReader(str(tmp_path / "once.rrd")).stream()
              if c.entity_path == "/pitch/theta" and not c.is_static]
    assert 1 <= len(chunks) <= 2


def _pids_with(text: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmdline:
                pids.append(int(proc.name))
    return pids


_HEADLESS = shutil.which("xvfb-run") is not None and any(
    Path("/usr/share/vulkan/icd.d").glob("lvp_icd*.json"))


@pytest.mark.slow
@pytest.mark.skipif(not _HEADLESS, reason="needs a headless display and renderer: Debian "
                    "packages xvfb and mesa-vulkan-drivers")
@pytest.mark.realtime
def test_with_a_display_view_spawns_a_viewer_that_connects_on_loopback(tmp_path: Path) -> None:
    """A display (Xvfb here) makes `aero-rt view` open the native viewer as a client of
    its gRPC server; both listen on 127.0.0.1 only, and the bridge still writes --save."""
    endpoint, port = f"tcp://127.0.0.1:{free_port()}", free_port()
    marker = f"127.0.0.1:{port}/proxy"
    proc = subprocess.Popen(
        ["xvfb-run", "-a", sys.executable, "-m", "aero_rt", "view", "--pub", endpoint,
         "--serve", str(port), "--save", str(tmp_path / "s.rrd"), "--duration", "8"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    viewers: list[int] = []
    try:
        deadline = time.monotonic() + 20.0
        connected = False
        while time.monotonic() < deadline and not connected:
            time.sleep(0.5)
            viewers = _pids_with(marker)
            table = Path("/proc/net/tcp").read_text().splitlines()[1:]
            connected = any(ln.split()[2] == f"0100007F:{port:04X}" and ln.split()[3] == "01"
                            for ln in table)  # ESTABLISHED, to 127.0.0.1:port
        assert viewers, "no viewer process was started"
        assert connected, "the viewer did not connect to the bridge's gRPC server"
        listening = [ln.split()[1] for ln in Path("/proc/net/tcp").read_text().splitlines()[1:]
                     if ln.split()[3] == "0A"]
        assert f"00000000:{port:04X}" not in listening
        # every socket the viewer itself listens on is bound to 127.0.0.1
        inodes = set()
        for pid in viewers:
            with contextlib.suppress(OSError):
                for fd in Path(f"/proc/{pid}/fd").iterdir():
                    target = os.readlink(fd)
                    if target.startswith("socket:["):
                        inodes.add(target[8:-1])
        own = []
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            for ln in Path(table).read_text().splitlines()[1:]:
                cols = ln.split()
                if cols[3] == "0A" and cols[9] in inodes:
                    own.append(cols[1])
        assert own, "the viewer listens on nothing"
        assert all(a.startswith("0100007F:") for a in own), own
        _publish_ticks(endpoint, range(100))
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert "viewer window" in out
        assert len(read_rrd(tmp_path / "s.rrd")["pitch/theta"]) > 50
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in viewers or _pids_with(marker):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)


def _histograms(path: Path) -> list[list[float]]:
    out = []
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        if chunk.entity_path == "/histogram/late_us":
            for cell in chunk.to_record_batch().column("BarChart:values").to_pylist():
                out.append(list(cell[0]["buffer"]))
    return out


def test_one_lateness_spike_is_a_marker_and_the_histogram_counts_every_tick(
        tmp_path: Path) -> None:
    """The stream's period (10 ms here) sets where the Timing view clips the lateness
    (1000 us); the one tick later than it is clipped and marked, and the histogram holds
    every tick."""
    from aero_rt.streams.viewer import HIST_EDGES_US, timing_range_us

    path = tmp_path / "spike.rrd"
    msgs = _messages(list(range(200)))
    for m in msgs:
        m["late_us"], m["period_s"] = 40.0 + m["tick"] % 7, 0.01
    msgs[120]["late_us"] = 11_000.0
    bridge = Bridge(make_recording(save=path), capacity=64)  # configured: 20 ms
    for m in msgs:
        bridge.add(m)
    bridge.close()
    assert bridge.period_s == 0.01 and timing_range_us(0.01) == 1000.0
    back = read_rrd(path)
    assert back["timing/late_spike_us"] == {120: 1000.0}  # the spike only, at the clip
    assert back["timing/late_us"][120] == 11_000.0  # the real value is kept
    clipped = back["timing/late_clipped_us"]  # what the Timing view plots
    assert clipped[120] == 1000.0 and max(clipped.values()) == 1000.0
    assert all(clipped[m["tick"]] == m["late_us"] for m in msgs if m["tick"] != 120)
    hist = _histograms(path)
    assert hist and sum(hist[-1]) == 200  # the final histogram: every tick
    spike_bin = int(np.searchsorted(HIST_EDGES_US, 11_000.0, side="right")) - 1
    assert hist[-1][spike_bin] == 1
    assert all(sum(a) <= sum(b) for a, b in itertools.pairwise(hist))  # cumulative


@pytest.mark.slow
@pytest.mark.realtime
def test_a_viewer_window_that_fails_is_reported_in_one_line_and_view_exits_1(
        tmp_path: Path) -> None:
    """No display: the real `rerun` viewer exits 1 (winit finds no display). Its error
    used to vanish into /dev/null; now `aero-rt view` prints it with the exit code, keeps
    writing --save, and exits 1."""
    endpoint, port = f"tcp://127.0.0.1:{free_port()}", free_port()
    path = tmp_path / "f.rrd"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "view", "--pub", endpoint, "--spawn", "--serve",
         str(port), "--save", str(path), "--duration", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith("view: subscribed to")
        time.sleep(0.3)
        _publish_ticks(endpoint, range(100))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    lines = [ln for ln in err.splitlines() if ln.startswith("view: the viewer window")]
    assert len(lines) == 1, err
    assert "exited with code 1: Error:" in lines[0] and "DISPLAY" in lines[0]
    assert f"still writing to file {path}" in lines[0]
    assert len(read_rrd(path)["pitch/theta"]) >= 90  # the other sinks carried on


@pytest.mark.skipif(host_address() is None,
                    reason="the host has no non-loopback IPv4 address to bind")
@pytest.mark.realtime
def test_view_reads_a_curve_stream_off_loopback_with_its_client_key(tmp_path: Path) -> None:
    """`aero-rt view --pub tcp://HOST:PORT --curve DIR`, the publisher on the host's own
    non-loopback address with the keys of `aero-rt keys`: every tick in the .rrd, lost 0;
    a key directory that does not hold the keys is one line, exit 2, and no file."""
    from aero_rt.streams.curve import generate_keys

    keys = tmp_path / "keys"
    generate_keys(keys)
    host = host_address()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    bad = subprocess.run([sys.executable, "-m", "aero_rt", "view", "--pub",
                          f"tcp://{host}:9", "--curve", str(tmp_path), "--save",
                          str(tmp_path / "no.rrd")], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
    assert "client.key_secret: cannot be loaded" in bad.stderr
    assert not (tmp_path / "no.rrd").exists()
    with Publisher(f"tcp://{host}:0", curve_dir=keys) as pub:
        path = tmp_path / "curve.rrd"
        proc = subprocess.Popen(
            [sys.executable, "-m", "aero_rt", "view", "--pub", pub.last_endpoint, "--curve",
             str(keys), "--save", str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env=env)
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().startswith("view: subscribed to")
            buf = np.zeros(1, RECORD_DTYPE)
            deadline = time.monotonic() + 10.0
            while pub.counts()["handshakes"] < 1 and time.monotonic() < deadline:
                time.sleep(0.02)  # its CURVE handshake done: nothing sent before is lost
            time.sleep(0.1)  # and its subscription has arrived
            for k in range(300):
                buf["tick"], buf["t_s"] = k, 0.02 * k
                pub.publish(buf[0])
                time.sleep(0.001)
            pub.close()
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    assert "lost 0 (from seq)" in out and "the run ended" in out, out
    assert sorted(read_rrd(path)["pitch/theta"]) == list(range(300))
