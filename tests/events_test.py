"""Every disturbance kind and every accepted control request, in all three places: the event
log beside the record (and the record's own columns), the stream's ``aero.event`` topic,
and the Rerun recording written by ``aero-rt view``, read back with Rerun's own reader.

One real lockstep run of `aero-rt run` as a subprocess, real ZeroMQ sockets (the control
requests from a REQ socket, the stream read by `aero-rt view` and by a raw SUB socket).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from hosts import free_port

from aero_rt.runtime.events import (
    EVENT_KINDS,
    EventLog,
    describe_event,
    events_path,
    read_events,
)
from aero_rt.runtime.faults import STOP_COMMAND, STOP_SIGNAL
from aero_rt.runtime.recorder import read_record
from aero_rt.streams.rrd import read_rrd_text

#: (request, event kind, the text the viewer's TextLog shows for it)
REQUESTS: tuple[tuple[dict[str, Any], str, str], ...] = (
    ({"cmd": "disturb", "kind": "pitch_torque", "amplitude": 0.4, "duration_s": 0.2},
     "pitch_torque", "pitch_torque +0.4 N m for 0.2 s (control)"),
    ({"cmd": "disturb", "kind": "pitch_kick", "amplitude": 2.0},
     "pitch_kick", "pitch_kick +2 rad/s (control)"),
    ({"cmd": "disturb", "kind": "yaw_torque", "amplitude": -0.5, "duration_s": 0.3},
     "yaw_torque", "yaw_torque -0.5 N m for 0.3 s (control)"),
    ({"cmd": "reference", "mode": "set", "theta_deg": 5.0, "psi_deg": None},
     "reference_set", "reference_set pitch +5 deg (control)"),
    ({"cmd": "reference", "mode": "step", "theta_deg": None, "psi_deg": 20.0},
     "reference_step", "reference_step yaw +20 deg (control)"),
    ({"cmd": "pause"}, "pause", "pause (control)"),
    ({"cmd": "resume"}, "resume", "resume (control)"),
    ({"cmd": "bank", "path": "LQRI_BANK"}, "bank", "bank (control)"),  # the path: the test's
    ({"cmd": "stop"}, "stop", "stop (control)"),
)
SCHEDULED_AT_S = 100.0  # device time of the scheduled yaw push (--disturb)


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "aero_rt", *argv]


def _request(sock: zmq.Socket[Any], cmd: dict[str, Any]) -> dict[str, Any]:
    sock.send(msgpack.packb(cmd))
    assert sock.poll(10_000), f"no reply to {cmd}"
    reply: dict[str, Any] = msgpack.unpackb(sock.recv())
    return reply


@pytest.mark.slow
@pytest.mark.realtime
def test_every_event_kind_is_in_the_record_the_stream_and_the_rerun_recording(
    tmp_path: Path,
) -> None:
    assert {k for _, k, _ in REQUESTS} | {"yaw_torque"} == set(EVENT_KINDS)  # every kind
    from aero_rt.controllers.bankfile import save_bank
    from aero_rt.controllers.design import design_bank

    from aero_rt.model.config import load_config

    lqri = save_bank(tmp_path / "lqri.json", design_bank(load_config(None), method="lqri"))
    pub, control = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    csv, rrd = tmp_path / "run.csv", tmp_path / "run.rrd"
    flat = tmp_path / "flat.csv"
    flat.write_text("t_s,theta_deg,psi_deg\n0,0,0\n100000,0,0\n", encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RECONNECT_IVL, 10)
    sub.setsockopt(zmq.SUBSCRIBE, b"aero.event")
    sub.connect(pub)
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(control)
    view = subprocess.Popen(
        _cli("view", "--pub", pub, "--save", str(rrd), "--no-spawn", "--idle-exit", "2"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    run: subprocess.Popen[str] | None = None
    replies = []
    try:
        assert view.stdout is not None
        assert view.stdout.readline().startswith("view: subscribed to")
        run = subprocess.Popen(
            _cli("run", "--lockstep", "--duration", "600", "--record", str(csv), "--pub", pub,
                 "--control", control, "--profile", str(flat), "--quiet",
                 "--disturb", f"{SCHEDULED_AT_S:g},yaw_torque,0.3,0.2"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        # flying, and past the scheduled push (the subscribers have joined long before)
        deadline = time.monotonic() + 30.0
        while True:
            st = _request(req, {"cmd": "status"})
            if st["t_s"] > SCHEDULED_AT_S + 1.0:
                break
            assert time.monotonic() < deadline, "the run did not get going"
            time.sleep(0.01)
        for cmd, _kind, _text in REQUESTS:
            if cmd.get("path") == "LQRI_BANK":
                cmd = {**cmd, "path": str(lqri)}
            replies.append(_request(req, cmd))
        assert all(r["ok"] for r in replies), replies
        run_out, run_err = run.communicate(timeout=120)
        assert run.returncode == 0, run_out + run_err
        assert "stopped (orderly ramp-down): stop command" in run_out
        view_out, view_err = view.communicate(timeout=60)
        assert view.returncode == 0, view_err
        streamed = []
        while sub.poll(500):
            topic, body = sub.recv_multipart()
            assert topic == b"aero.event"
            streamed.append(msgpack.unpackb(body))
    finally:
        for proc in (view, run):
            if proc is not None and proc.poll() is None:
                proc.kill()
        sub.close()
        req.close()

    # -- the event log beside the record: the scheduled push, then every request in order
    events = read_events(events_path(csv))
    assert [(e["kind"], e["source"]) for e in events] == (
        [("yaw_torque", "schedule")] + [(k, "control") for _, k, _ in REQUESTS])
    ticks = [e["tick"] for e in events]
    assert ticks == sorted(ticks)
    assert events[0]["t_s"] == pytest.approx(SCHEDULED_AT_S, abs=0.02)
    for ev, reply in zip(events[1:4], replies[:3], strict=True):  # the disturbances' replies
        assert ev["t_s"] == pytest.approx(reply["t_s"], abs=1e-9)  # the CSV: %.10g
    assert events[4]["theta_deg"] == 5.0 and math.isnan(events[4]["psi_deg"])
    assert events[5]["psi_deg"] == 20.0 and math.isnan(events[5]["theta_deg"])

    # -- the record's columns show what the device felt, on the tick after the event (the
    # tick's read came before the injection)
    rec = read_record(csv)
    row = {int(t): i for i, t in enumerate(rec["tick"])}
    sched, pitch, kick, yaw = events[0], events[1], events[2], events[3]
    assert rec["d_yaw"][row[sched["tick"]]] == 0.0
    assert rec["d_yaw"][row[sched["tick"] + 1]] == pytest.approx(0.3, rel=1e-6)
    assert rec["d_pitch"][row[pitch["tick"] + 1]] == pytest.approx(0.4, rel=1e-6)
    assert rec["kick"][row[kick["tick"] + 1]] == pytest.approx(2.0)
    assert np.count_nonzero(rec["kick"]) == 1
    assert rec["d_yaw"][row[yaw["tick"] + 1]] == pytest.approx(-0.5, rel=1e-6)
    assert rec["theta_ref"][row[events[4]["tick"] + 1]] == pytest.approx(math.radians(5.0))
    assert rec["fault"][row[events[-1]["tick"] + 1]] & STOP_COMMAND

    # -- the stream carried the same events, on their own topic
    assert [(m["tick"], m["kind"], m["source"]) for m in streamed] == [
        (e["tick"], e["kind"], e["source"]) for e in events]
    assert all(m["event"] == m["kind"] and m["timestamp"] == m["t_s"] for m in streamed)
    assert all(isinstance(m["t_mono"], float) for m in streamed)

    # -- and the viewer logged each one as a TextLog at its tick
    logged = read_rrd_text(rrd, "events")
    want = [(events[0]["tick"], "yaw_torque +0.3 N m for 0.2 s (schedule)")] + [
        (e["tick"], text) for e, (_, _, text) in zip(events[1:], REQUESTS, strict=True)]
    # the viewer's own entry at the end-of-run message, at the last tick it got
    want.append((int(rec["tick"][-1]), f"run ended: {len(rec)} ticks sent, 0 lost on the way"))
    assert logged == want
    assert f"{len(events)} events" in view_out
    assert f"({len(rec)} rows; {len(events)} events in run.events.csv)" in run_out
    print(f"\nevents at t = {events[0]['t_s']:.2f} .. {events[-1]['t_s']:.2f} s (device time)")


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM", "SIGHUP", "SIGABRT"])
def test_a_stop_by_signal_is_an_event_at_the_tick_its_ramp_down_begins(
        name: str, tmp_path: Path) -> None:
    """Ctrl-C, systemd's SIGTERM, a hung-up terminal, a SIGABRT sent by another process:
    each stop is a ``stop`` event of source ``signal``, like ``aero-rt inject stop``'s."""
    csv = tmp_path / "run.csv"
    run = subprocess.Popen(
        _cli("run", "--lockstep", "--duration", "3000", "--no-telemetry", "--quiet",
             "--record", str(csv), "--disturb", "none"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while not (csv.exists() and csv.stat().st_size > 40_000):  # flying: 200 rows
            assert run.poll() is None and time.monotonic() < deadline, "no rows recorded"
            time.sleep(0.005)
        run.send_signal(getattr(signal, name))
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, out[-2000:] + err[-600:]
    assert "run: stopped (orderly ramp-down): " + name in out
    events = read_events(events_path(csv))
    assert [(e["kind"], e["source"]) for e in events] == [("stop", "signal")]
    assert describe_event(events[0]) == "stop (signal)"
    rec = read_record(csv)
    first = int(np.flatnonzero(rec["fault"] & STOP_SIGNAL)[0])
    assert events[0]["tick"] == rec["tick"][first]
    assert events[0]["t_s"] == pytest.approx(rec["t_s"][first], abs=1e-9)
    assert f"({len(rec)} rows; 1 event in {events_path(csv).name})" in out


def test_the_event_log_is_preallocated_and_counts_what_does_not_fit() -> None:
    log = EventLog(capacity=2)
    buf = log.rows
    log.note(1, 0.02, "pause")
    log.note(2, 0.04, "resume")
    log.note(3, 0.06, "stop")
    assert log.rows is buf and log.n == 2 and log.overflow == 1
    assert [EVENT_KINDS[k] for k in log.view()["kind"]] == ["pause", "resume"]
    log.note_request(4, 0.08, {"cmd": "status"})  # changes nothing: not an event
    assert log.overflow == 1
