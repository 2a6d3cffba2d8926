"""``aero-rt run`` end to end: the real CLI process, the real sim device, the real bank,
real ZeroMQ sockets and real signals.

Lockstep runs (``--lockstep``) take well under a second of wall time per simulated
10 s; the real-time ones (telemetry/control, SIGINT) take 2-4 s each.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hosts import free_port
from timing_bounds import SHARED_MACHINE_CONFIG

from aero_rt.cli import build_parser
from aero_rt.commands.run import build_run
from aero_rt.runtime.faults import FAULT_PITCH_RATE, STOP_SIGNAL
from aero_rt.runtime.record import FIELD_NAMES
from aero_rt.runtime.recorder import read_record

TIMING = ("late_us", "compute_us", "write_us", "period_us")


@pytest.fixture(scope="module")
def env(bank_cache: Path) -> dict[str, str]:
    """The bank is designed once into the session's private cache."""
    e = dict(os.environ)
    e["XDG_CACHE_HOME"] = str(bank_cache)
    return e


def aero(env: dict[str, str], *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aero_rt", *args], capture_output=True, text=True, env=env,
        timeout=timeout,
    )


def test_defaults_are_the_paper_run() -> None:
    args = build_parser().parse_args(["run"])
    plan = build_run(args)
    assert plan["url"] == "sim://"
    assert plan["duration_s"] == 30.0
    assert plan["rt"] == "auto"
    (d,) = plan["disturbances"]
    assert (d.kind, d.t_s) == ("pitch_torque", 17.0)
    th = [plan["profile"].at(t)[0] for t in (1.0, 6.0, 11.0)]
    assert th == pytest.approx([math.radians(-25), math.radians(25), math.radians(-25)])


def test_lockstep_run_writes_a_complete_record(env: dict[str, str], tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    out = aero(env, "run", "--lockstep", "--no-telemetry", "--duration", "8", "--record",
               str(path), "--disturb", "6,pitch_torque,-1.5,0.3", "--seed", "3")
    assert out.returncode == 0, out.stderr
    assert "ended cleanly (completed 8 s)" in out.stdout
    assert "timing (lockstep)" in out.stdout
    header = path.read_text().splitlines()[0]
    assert tuple(header.split(",")) == FIELD_NAMES
    rec = read_record(path)
    assert len(rec) == 400 + 25 + 1  # 8 s at 50 Hz, then the 0.5 s ramp-down to 0 V
    assert np.array_equal(rec["tick"], np.arange(len(rec)))
    assert np.all(np.abs(rec["v_pitch"]) <= 24.0) and np.all(np.abs(rec["v_yaw"]) <= 24.0)
    assert rec["v_pitch"][-1] == 0.0 and rec["v_yaw"][-1] == 0.0
    # the disturbance shows in d_pitch from 6.0 s for 0.3 s, nowhere else
    on = rec["d_pitch"] != 0.0
    assert on.any()
    assert rec["t_s"][on].min() == pytest.approx(6.02, abs=0.021)
    assert rec["t_s"][on].max() == pytest.approx(6.30, abs=0.021)
    assert np.allclose(rec["d_pitch"][on & (rec["t_s"] > 6.05) & (rec["t_s"] < 6.28)], -1.5)
    # both controllers flew: the profile crosses theta = 0
    assert set(np.unique(rec["i_s"])) == {1, 2}


def test_lockstep_runs_are_reproducible(env: dict[str, str], tmp_path: Path) -> None:
    recs = []
    for name in ("a.csv", "b.csv"):
        out = aero(env, "run", "--lockstep", "--no-telemetry", "--duration", "4", "--record",
                   str(tmp_path / name), "--seed", "7")
        assert out.returncode == 0, out.stderr
        recs.append(read_record(tmp_path / name))
    a, b = recs
    for name in FIELD_NAMES:
        if name not in TIMING:
            assert np.array_equal(a[name], b[name]), name


def test_trip_leaves_zero_volts_and_every_row(env: dict[str, str], tmp_path: Path) -> None:
    # an upward pitch kick of 50 rad/s (2865 deg/s) would throw the AERO onto its +60 deg
    # end stop, past the +58 deg soft limit; the pitch-rate rule trips on the kick's tick
    path = tmp_path / "trip.csv"
    out = aero(env, "run", "--lockstep", "--no-telemetry", "--duration", "10", "--record",
               str(path), "--disturb", "3,pitch_kick,50,0")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "TRIPPED: pitch rate" in out.stdout
    rec = read_record(path)
    assert 150 < len(rec) < 200  # up to the trip, a little after 3 s
    assert np.array_equal(rec["tick"], np.arange(len(rec)))
    last = rec[-1]
    assert last["fault"] & FAULT_PITCH_RATE
    assert last["v_pitch"] == 0.0 and last["v_yaw"] == 0.0


@pytest.mark.parametrize(
    "args,message",
    [
        (["--disturb", "3,pitch_torque,1"], "--disturb '3,pitch_torque,1': expected time,kind"),
        (["--disturb", "3,push,1,1"], "disturbance kind 'push': expected one of"),
        (["--disturb", "none", "--disturb", "3,pitch_kick,1,0"], "--disturb none: expected on"),
        (["--profile", "zigzag"], "--profile 'zigzag': expected paper, steps, sine or a FILE.csv"),
        (["--duration", "-1"],
         "argument --duration: expected a number of seconds > 0 and <= 86400, got '-1'"),
        (["--lockstep", "--driver", "qflex2-serial:///dev/null"], "--lockstep: expected the sim"),
        (["--driver", "warp://"], "unknown scheme 'warp'"),
        (["--bank", "/nonexistent/bank.json"], "--bank /nonexistent/bank.json: not found"),
        (["--config", "/nonexistent/c.toml"], "config file /nonexistent/c.toml: not found"),
        (["--hysteresis-deg", "45"], "--hysteresis-deg 45.0: expected 0 to 30 deg"),
        (["--driver", "sim://?realtime=2"], "option realtime: expected 1 or 0"),
        (["--record", "/nonexistent/dir/r.csv"],
         "argument --record: '/nonexistent/dir/r.csv' cannot be written"),
    ],
)
def test_bad_input_is_one_line_exit_2(env: dict[str, str], args: list[str], message: str) -> None:
    out = aero(env, "run", "--no-telemetry", "--duration", "0.5", *args)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("aero-rt run: error: ")
    assert message in lines[0]


def test_bad_profile_csv_is_refused(env: dict[str, str], tmp_path: Path) -> None:
    bad = tmp_path / "p.csv"
    bad.write_text("t,theta\n0,1\n")
    out = aero(env, "run", "--lockstep", "--no-telemetry", "--profile", str(bad))
    assert out.returncode == 2
    assert "expected the header t_s,theta_deg,psi_deg" in out.stderr
    steep = tmp_path / "s.csv"
    steep.write_text("t_s,theta_deg,psi_deg\n0,0,0\n2,70,0\n")
    out = aero(env, "run", "--lockstep", "--no-telemetry", "--profile", str(steep))
    assert out.returncode == 2 and "reaches 70.0 deg; expected within +-56 deg" in out.stderr


def test_csv_profile_is_followed(env: dict[str, str], tmp_path: Path) -> None:
    prof = tmp_path / "p.csv"
    prof.write_text("t_s,theta_deg,psi_deg\n0,-20,0\n2,-20,0\n4,10,30\n")
    path = tmp_path / "r.csv"
    out = aero(env, "run", "--lockstep", "--no-telemetry", "--duration", "5", "--profile",
               str(prof), "--disturb", "none", "--record", str(path))
    assert out.returncode == 0, out.stderr
    rec = read_record(path)
    j = int(np.argmin(np.abs(rec["t_s"] - 3.0)))
    assert math.degrees(rec["theta_ref"][j]) == pytest.approx(-5.0, abs=0.2)  # interpolated
    assert math.degrees(rec["psi_ref"][j]) == pytest.approx(15.0, abs=0.2)
    assert not np.any(rec["d_pitch"])


@pytest.mark.realtime
def test_realtime_run_streams_and_obeys_control(env: dict[str, str], tmp_path: Path) -> None:
    from aero_rt.streams.control import send_request
    from aero_rt.streams.subscriber import Subscriber

    pub = f"tcp://127.0.0.1:{free_port()}"
    ctl = f"tcp://127.0.0.1:{free_port()}"
    path = tmp_path / "rt.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--duration", "20", "--pub", pub, "--control",
         ctl, "--record", str(path), "--disturb", "none", "--config", SHARED_MACHINE_CONFIG],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        with Subscriber(pub) as sub:
            msgs = sub.recv_until(25, timeout_s=15.0)
            assert len(msgs) == 25
            assert all(m["rt_policy"] in ("fifo", "nice", "normal") for m in msgs)
            ticks = [m["tick"] for m in msgs]
            assert ticks == sorted(ticks)
            st = send_request(ctl, {"cmd": "status"}, timeout_s=5.0)
            assert st["ok"] is True and st["tick"] >= ticks[0]
            rep = send_request(ctl, {"cmd": "disturb", "kind": "pitch_torque", "amplitude": -0.5,
                                     "duration_s": 0.2}, timeout_s=5.0)
            assert rep["ok"] is True
            rep = send_request(ctl, {"cmd": "reference", "mode": "set", "theta_deg": 10.0,
                                     "psi_deg": None}, timeout_s=5.0)
            assert rep["ok"] is True and rep["theta_ref_deg"] == pytest.approx(10.0)
            time.sleep(0.3)
            rep = send_request(ctl, {"cmd": "stop"}, timeout_s=5.0)
            assert rep == {"ok": True, "stopping": True}
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out + err
    assert "stopped (orderly ramp-down): stop command" in out
    rec = read_record(path)
    assert len(rec) < 20 * 50  # stopped early
    assert np.any(rec["d_pitch"] == -0.5)
    assert math.degrees(rec["theta_ref"][-1]) == pytest.approx(10.0)
    assert rec["v_pitch"][-1] == 0.0


@pytest.mark.realtime
def test_sigint_ramps_down_and_exits_0_as_an_operator_stop(env: dict[str, str],
                                                           tmp_path: Path) -> None:
    path = tmp_path / "sig.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "run", "--duration", "20", "--no-telemetry",
         "--config", SHARED_MACHINE_CONFIG,
         "--record", str(path), "--disturb", "none"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait until the loop has flushed its first rows
            if path.exists() and len(path.read_text().splitlines()) > 60:
                break
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out + err
    assert "run: stopped (orderly ramp-down): SIGINT received" in out
    rec = read_record(path)
    v = rec["v_pitch"]
    assert v[-1] == 0.0 and rec["v_yaw"][-1] == 0.0
    # the last 26 ticks are the linear ramp from the last applied voltage to 0, and the
    # record says why: the ramp's rows carry the operator-stop bit, the rows before none
    ramp = v[-26:]  # the controller faded out: within a linearly shrinking envelope to 0 V
    assert np.all(np.abs(ramp) <= 24.0 * np.arange(25, -1, -1) / 25 + 1e-9)
    assert ramp[-1] == 0.0 and abs(ramp[0]) > 1.0
    assert np.all(rec["fault"][-26:] == STOP_SIGNAL)
    assert np.all(rec["fault"][:-26] == 0)


# Every stop signal (default action: end the process) ends the run like SIGINT. Lockstep
# runs of 3000 s (2.5 s of wall time per 600 s alone; far longer all at once) are each
# signalled as soon as their record has rows: the loop is running, whatever the speed.
STOP_SIGNALS_TESTED = ("SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM",
                       "SIGRTMIN+2")


def _size(path: Path) -> int:
    """The file's size, 0 while it is not there: the start-up check that the record can be
    written creates the path and removes it again before the run opens it."""
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return 0


def test_every_stop_signal_ends_like_sigint(env: dict[str, str], tmp_path: Path) -> None:
    procs = {}
    for name in STOP_SIGNALS_TESTED:
        path = tmp_path / f"{name}.csv"
        procs[name] = (path, subprocess.Popen(
            [sys.executable, "-m", "aero_rt", "run", "--lockstep", "--duration", "3000",
             "--no-telemetry", "--record", str(path), "--disturb", "none"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        ))
    results = {}
    try:
        waiting = dict(procs)
        deadline = time.monotonic() + 60
        while waiting and time.monotonic() < deadline:  # signal each once it has rows
            for name, (path, proc) in list(waiting.items()):
                if proc.poll() is None and _size(path) <= 40_000:
                    continue  # (200 rows are about 30 kB)
                proc.send_signal(signal.SIGRTMIN + 2 if name == "SIGRTMIN+2"
                                 else getattr(signal, name))
                del waiting[name]
            time.sleep(0.005)
        for name, (_, proc) in procs.items():
            results[name] = proc.communicate(timeout=60)
    finally:
        for _, proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for name, (path, proc) in procs.items():
        out, err = results[name]
        assert proc.returncode == 0, (name, out[-2000:], err[-600:])
        assert f"run: stopped (orderly ramp-down): {name} received" in out, (name, out)
        rec = read_record(path)
        assert 200 < len(rec) < 150000, name  # stopped mid-run, every row kept
        assert f"({len(rec)} rows; 1 event in {name}.events.csv)" in out, name  # the stop
        assert rec["v_pitch"][-1] == 0.0 and rec["v_yaw"][-1] == 0.0, name
        assert np.all(rec["fault"][-26:] == STOP_SIGNAL), name
        ramp = rec["v_pitch"][-26:]  # the controller faded out within a shrinking envelope
        assert np.all(np.abs(ramp) <= 24.0 * np.arange(25, -1, -1) / 25 + 1e-9), name


def test_deploy_example_config_is_valid() -> None:
    from aero_rt.model.config import load_config

    cfg = load_config(Path(__file__).resolve().parent.parent / "deploy" / "example.toml")
    assert cfg.loop.rt == "fifo" and cfg.bank.voltage_limit == 24.0  # the bridge's AERO
    assert cfg.period_s == 0.02  # its [loop] period_s, the run's one period


def test_shared_machine_config_is_the_default_but_for_two_limits() -> None:
    """The end-to-end runs' config (tests/shared_machine.toml) changes only the overrun and
    stale-timestamp limits, so those runs fly exactly the default controller."""
    import dataclasses

    from aero_rt.model.config import load_config

    default, shared = load_config(), load_config(SHARED_MACHINE_CONFIG)
    assert shared.loop.max_miss_s == 0.5 and shared.safety.stale_s == 0.5
    assert dataclasses.replace(shared.loop, max_miss_s=0.1) == default.loop
    assert dataclasses.replace(shared.safety, stale_s=0.1) == default.safety
    for section in ("plant", "design", "sim", "bank", "telemetry"):
        assert getattr(shared, section) == getattr(default, section), section


def test_busy_telemetry_port_is_a_one_line_error(env: dict[str, str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = aero(env, "run", "--lockstep", "--duration", "1", "--pub",
                   f"tcp://127.0.0.1:{port}", "--control", f"tcp://127.0.0.1:{free_port()}")
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot bind" in lines[0]


def _readme_commands() -> list[list[str]]:
    """The ``aero-rt`` command lines of README.md's code blocks, as argv after the program
    (trailing comments and ``&`` dropped)."""
    import shlex

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    out, fenced = [], False
    for line in readme.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        code = fenced or line.startswith("    ")
        if not (code and line.strip().startswith(("aero-rt ", ".venv/bin/aero-rt "))):
            continue
        words = shlex.split(line.strip(), comments=True)
        if words and words[-1] == "&":
            words = words[:-1]
        if words and words[0] in ("aero-rt", ".venv/bin/aero-rt"):
            out.append(words[1:])
    return out


#: appended to a README command so that it ends within seconds (argparse: the last wins)
_SHORT = {
    "run": ["--lockstep", "--no-telemetry", "--duration", "1"],
    "report": ["--duration", "1"],
    "campaign": ["--samples", "1", "--duration", "1", "--workers", "1", "--quiet"],
    "bench": ["--duration", "0.2", "--policies", "none", "--loads", "idle", "--no-cyclictest",
              "--quiet"],
    "emulate": ["--duration", "0.3"],
}


def test_the_readmes_commands_write_only_under_runs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Every ``aero-rt`` line of the README, run in an empty directory (shortened where it
    would fly for minutes), leaves its files under ``runs/`` and nothing anywhere else."""
    from aero_rt.cli import main

    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    commands = _readme_commands()
    assert len(commands) >= 20
    codes = {}
    for argv in commands:
        extra = list(_SHORT.get(argv[0], []))
        if argv[0] == "view":
            extra = ["--no-spawn", "--duration", "0.5", "--pub", f"tcp://127.0.0.1:{free_port()}"]
        elif argv[0] == "inject":
            extra = ["--timeout", "0.2", "--control", f"tcp://127.0.0.1:{free_port()}"]
        elif argv[0] == "identify" and "--fly" in argv:
            extra = ["--duration", "8", "--quiet"]
        if argv[0] == "emulate":  # a process of its own: it keeps the policy and lock it takes
            codes[" ".join(argv)] = subprocess.run(
                [sys.executable, "-m", "aero_rt", *argv, *extra], capture_output=True,
                timeout=60).returncode
        else:
            codes[" ".join(argv)] = main([*argv, *extra])
        capsys.readouterr()
    outside = sorted(str(p.relative_to(work)) for p in work.rglob("*")
                     if p.is_file() and p.relative_to(work).parts[0] != "runs")
    assert outside == []
    written = {str(p.relative_to(work)) for p in work.rglob("*") if p.is_file()}
    for name in ("runs/run.csv", "runs/run.png", "runs/flight.png", "runs/flight.rrd",
                 "runs/lqri.json", "runs/run.mat", "runs/ident.csv", "runs/plant.toml",
                 "runs/campaign/campaign.json"):
        assert name in written, (name, codes)
    # each ran to its end; inject has no loop to answer it, the hardware has no device here
    assert {cmd: rc for cmd, rc in codes.items() if rc != 0} == {
        cmd: 2 for cmd in codes if cmd.startswith("inject ") or "--driver" in cmd}
