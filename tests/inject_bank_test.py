"""``aero-rt inject bank FILE``: another bank taken over by a flying loop at one tick.

The flights are the real loop on the lockstep sim (seed 0) with the paper's DNRC bank
(cached); the ``bank`` request is served by the loop's own request handler after a chosen
tick (a scripted control server in place of the ZeroMQ socket, so the switching tick is
exact). The LQR-I bank is designed once for the module (``design_bank(cfg,
method="lqri")``). One real-socket test flies ``aero-rt run`` in real time for a few
seconds and sends ``aero-rt inject bank`` to it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hosts import free_port

from aero_rt.runtime.events import events_path, read_events
from aero_rt.runtime.operator import PREPARE_STACK_BYTES, BankSwap
from aero_rt.runtime.recorder import read_record
from aero_rt.runtime.timing import late_cause_masks

SWAP_TICK = 300  # served after the 300th tick (6 s, the hover after the paper's 5 s step)
DURATION_S = 12.0  # the paper's profile: scheduled switches near 5.3 s and 10.1 s


class ScriptedControl:
    """A control server that serves one request after the ``at``-th tick and keeps the
    reply (a bank request's future resolves at its switching tick)."""

    def __init__(self, handler: Callable[[dict[str, Any]], Any], at: int,
                 cmd: dict[str, Any]) -> None:
        self.handler, self.at, self.cmd = handler, at, cmd
        self.polls = 0
        self.replies: list[Any] = []

    def poll(self) -> None:
        self.polls += 1
        if self.polls == self.at:
            self.replies.append(self.handler(self.cmd))

    def reply(self) -> dict[str, Any]:
        (r,) = self.replies
        return r.result(timeout=0) if isinstance(r, Future) else r

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def cfg() -> Any:
    from aero_rt.model.config import load_config

    return load_config(None)


@pytest.fixture(scope="module")
def lqri_data(cfg: Any) -> dict[str, Any]:
    from aero_rt.controllers.design import design_bank

    return dict(design_bank(cfg, method="lqri"))


@pytest.fixture(scope="module")
def lqri_file(tmp_path_factory: pytest.TempPathFactory, lqri_data: dict[str, Any]) -> Path:
    from aero_rt.controllers.bankfile import save_bank

    return save_bank(tmp_path_factory.mktemp("banks") / "lqri.json", lqri_data)


def _fly(cfg: Any, tmp: Path, cmd: dict[str, Any] | None,
         duration_s: float = DURATION_S) -> tuple[Any, ScriptedControl | None, Path]:
    from aero_rt.controllers.bank import SwitchedBank
    from aero_rt.controllers.bankcache import ensure_bank
    from aero_rt.drivers.registry import open_driver

    from aero_rt.runtime.loop import build_loop, driver_context
    from aero_rt.runtime.profiles import make_profile
    from aero_rt.runtime.recorder import CsvRecorder

    bank = SwitchedBank.from_file(ensure_bank(cfg), cfg.bank, cfg.period_s)
    driver = open_driver("sim://?realtime=0", driver_context(cfg, seed=0))
    servers: list[ScriptedControl] = []

    def control(handler: Callable[[dict[str, Any]], Any]) -> ScriptedControl:
        servers.append(ScriptedControl(handler, SWAP_TICK, cmd or {"cmd": "status"}))
        return servers[0]

    path = tmp / "flight.csv"
    with CsvRecorder(path, fsync_every_s=0.0) as rec, driver:
        loop = build_loop(cfg, driver, bank, make_profile("paper"), duration_s=duration_s,
                          recorder=rec, control=control, bank_name="dnrc.json")
        rec.open()
        result = loop.run()
    return result, servers[0] if cmd is not None else None, path


def _steps(rec: np.ndarray) -> np.ndarray:
    """|v[k] - v[k-1]| per tick (row k), both motors; row 0 is 0."""
    v = np.stack([rec["v_pitch"], rec["v_yaw"]], axis=1)
    return np.vstack([np.zeros((1, 2)), np.abs(np.diff(v, axis=0))])


def _largest_around(steps: np.ndarray, rows: np.ndarray) -> float:
    """The largest step at a switching row and the next one (the transfer's horizon)."""
    return float(max(steps[r:r + 2].max() for r in rows))


@pytest.fixture(scope="module")
def swapped(cfg: Any, lqri_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    return _fly(cfg, tmp_path_factory.mktemp("swap"), {"cmd": "bank", "path": str(lqri_file)})


def test_lqri_injected_into_a_dnrc_flight_switches_at_one_tick_without_a_bump(
    swapped: Any, capsys: pytest.CaptureFixture[str],
) -> None:
    """The LQR-I takes over after tick 300: the reply names the tick, the event log holds
    a ``bank`` event there, the result says which bank flew when, and the largest voltage
    step at the switch (its tick and the next) is no larger than the largest step at the
    DNRC's scheduled switches of the same run (before the swap)."""
    result, server, path = swapped
    assert result.clean, result.reason
    reply = server.reply()
    assert reply["ok"] and reply["kind"] == "lqri", reply
    tick = reply["tick"]
    assert tick == SWAP_TICK  # served after row 299: taken over at the next tick's control
    assert [(b["kind"], b["tick"]) for b in result.banks] == [("dnrc", 0), ("lqri", tick)]
    assert result.banks[1]["bank"].endswith("lqri.json")
    events = read_events(events_path(path))
    assert [(e["kind"], e["tick"]) for e in events] == [("bank", tick)]
    rec = result.records
    row = int(np.nonzero(rec["tick"] == tick)[0][0])
    steps = _steps(rec)
    sched = np.nonzero(np.diff(rec["i_s"][:row]))[0] + 1  # the DNRC's switches, rows
    assert len(sched) >= 1, "the flight has no scheduled switch before the swap"
    at_swap = _largest_around(steps, np.array([row]))
    at_sched = _largest_around(steps, sched)
    with capsys.disabled():
        print(f"\ninject bank: largest step at the swap {at_swap:.3f} V, at the "
              f"{len(sched)} scheduled switch(es) {at_sched:.3f} V")
    assert at_swap <= at_sched


def test_the_transfer_is_what_keeps_the_swap_smooth(
    cfg: Any, lqri_file: Path, swapped: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The same swap with the new bank's transfer switched off (its states as a reset
    leaves them) steps the voltage ten times more: the bump the transfer removes."""
    load = BankSwap.load

    def no_transfer(self: BankSwap, p: str) -> Any:
        bank = load(self, p)
        bank.bumpless = False
        return bank

    monkeypatch.setattr(BankSwap, "load", no_transfer)
    plain, server, _ = _fly(cfg, tmp_path, {"cmd": "bank", "path": str(lqri_file)})
    assert server is not None and server.reply()["ok"]
    rows = []
    for res in (swapped[0], plain):
        rec = res.records
        rows.append((_steps(rec), int(np.nonzero(rec["tick"] == SWAP_TICK)[0][0])))
    smooth = _largest_around(rows[0][0], np.array([rows[0][1]]))
    bumped = _largest_around(rows[1][0], np.array([rows[1][1]]))
    with capsys.disabled():
        print(f"\ninject bank: step at the swap {smooth:.3f} V with the transfer, "
              f"{bumped:.3f} V without")
    assert 10.0 * smooth < bumped


def _refused_flight(cfg: Any, tmp: Path, bank_file: Path) -> tuple[Any, dict[str, Any]]:
    result, server, path = _fly(cfg, tmp, {"cmd": "bank", "path": str(bank_file)},
                                duration_s=8.0)
    assert server is not None
    assert read_events(events_path(path)) == []
    return result, server.reply()


@pytest.fixture(scope="module")
def unharmed(cfg: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The same 8 s flight with no bank request."""
    return _fly(cfg, tmp_path_factory.mktemp("plain"), None, duration_s=8.0)[0]


@pytest.mark.parametrize(("change", "reason"), [
    ({"period_s": 0.01}, "designed for period 0.01 s, the loop runs at 0.02 s"),
    ({"config.bank.voltage_limit": 12.0}, "designed for a voltage limit of 12.0 V, the loop "
                                          "flies 24 V"),
    ({"kind": "mpc"}, "kind is 'mpc', expected one of"),
])
def test_an_incompatible_bank_is_refused_and_the_flight_flies_on(
    cfg: Any, lqri_data: dict[str, Any], unharmed: Any, tmp_path: Path,
    change: dict[str, Any], reason: str,
) -> None:
    """A bank of another period, another voltage limit or an unknown kind is refused with
    a one-line reason; the flight is the flight without the request, tick for tick (the
    DNRC flies on, no trip, no event)."""
    from aero_rt.controllers.bankfile import save_bank

    data = json.loads(json.dumps(lqri_data))
    for key, value in change.items():
        *parents, leaf = key.split(".")
        d = data
        for k in parents:
            d = d[k]
        d[leaf] = value
    bad = save_bank(tmp_path / "bad.json", data)
    result, reply = _refused_flight(cfg, tmp_path, bad)
    assert reply["ok"] is False and reason in reply["error"], reply
    assert "\n" not in reply["error"]
    assert result.clean, result.reason
    assert [b["kind"] for b in result.banks] == ["dnrc"]
    a, b = result.records, unharmed.records
    assert len(a) == len(b)
    for col in ("v_pitch", "v_yaw", "theta", "psi", "i_s"):
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)


def test_the_bank_request_is_checked_by_the_control_protocol() -> None:
    """``bank`` carries one absolute path; anything else is refused before the loop."""
    from aero_rt.streams.control import RequestError, validate_request

    assert validate_request({"cmd": "bank", "path": "/x/lqri.json"}) == {
        "cmd": "bank", "path": "/x/lqri.json"}
    for bad, text in (({"cmd": "bank"}, "missing key 'path'"),
                      ({"cmd": "bank", "path": "lqri.json"}, "expected an absolute file path"),
                      ({"cmd": "bank", "path": 3}, "expected an absolute file path"),
                      ({"cmd": "bank", "path": "/a", "x": 1}, "unknown key")):
        with pytest.raises(RequestError, match=text):
            validate_request(bad)


CLI = [sys.executable, "-m", "aero_rt"]
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def _said(out: str, err: str) -> str:
    """A run's output for a failure message: its lines but the key and the bank list (a
    trip's reason is among the first lines, ahead of the long ones)."""
    lines = (out + err).splitlines()
    return "\n".join(ln[:300] for ln in lines if not ln.startswith(("key:", "banks:")))


def _real_time_run(csv: Path) -> tuple[str, subprocess.Popen[str]]:
    """``aero-rt run`` in real time (60 s, stopped by the test), its control endpoint, once
    the loop answers ``status``; on a loaded host the CLI starts slower than a short run
    lives."""
    from aero_rt.streams.control import ControlError, send_request

    control = f"tcp://127.0.0.1:{free_port()}"
    pub = f"tcp://127.0.0.1:{free_port()}"
    run = subprocess.Popen([*CLI, "run", "--duration", "60", "--control", control, "--pub", pub,
                            "--disturb", "none", "--quiet", "--seed", "0", "--record", str(csv)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    deadline = time.monotonic() + 30.0
    while True:
        try:
            send_request(control, {"cmd": "status"}, timeout_s=0.5)
            return control, run
        except ControlError:
            if time.monotonic() > deadline or run.poll() is not None:
                run.kill()
                out, err = run.communicate()
                pytest.fail(f"the run never flew: {_said(out, err)}")
            time.sleep(0.2)


@pytest.mark.realtime
def test_aero_rt_inject_bank_switches_a_real_time_run(lqri_file: Path, tmp_path: Path) -> None:
    """``aero-rt run`` in real time and ``aero-rt inject bank lqri.json`` through the
    control socket: the reply names the tick, the run ends cleanly (the operator's stop,
    once the bank flies) and its summary says
    which bank flew from when; a bank of another period is refused with exit code 1. The
    loop thread does not fault in the preparation thread's stack (its rows up to the switch
    stay below 1024 page faults; a default 8 MiB stack under ``mlockall`` is 2048)."""
    from aero_rt.controllers.bankfile import save_bank

    other = json.loads(lqri_file.read_text(encoding="utf-8"))
    other["period_s"] = 0.01
    bad = save_bank(tmp_path / "fast.json", other)
    csv = tmp_path / "run.csv"
    control, run = _real_time_run(csv)
    try:
        refused = subprocess.run([*CLI, "inject", "bank", str(bad), "--control", control],
                                 capture_output=True, text=True, env=ENV)
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert "designed for period 0.01 s" in refused.stderr
        ok = subprocess.run([*CLI, "inject", "bank", str(lqri_file), "--control", control,
                             "--json"], capture_output=True, text=True, env=ENV)
        if ok.returncode != 0:  # what the run says of it: its status, then its output
            st = subprocess.run([*CLI, "inject", "status", "--control", control, "--json",
                                 "--timeout", "2"], capture_output=True, text=True, env=ENV)
            run.send_signal(signal.SIGINT)
            out, err = run.communicate(timeout=30)
            pytest.fail(f"inject bank: {ok.stderr.strip()}\nstatus: {st.stdout}{st.stderr}"
                        f"\nrun: {_said(out, err)}")
        reply = json.loads(ok.stdout)
        assert reply["kind"] == "lqri" and reply["tick"] > 0
        time.sleep(0.5)  # the new bank flies a while
        stop = subprocess.run([*CLI, "inject", "stop", "--control", control],
                              capture_output=True, text=True, env=ENV)
        assert stop.returncode == 0, stop.stdout + stop.stderr
        out, err = run.communicate(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 0, out + err
    line = next(ln for ln in out.splitlines() if ln.startswith("banks: "))
    assert f"lqri {lqri_file} from" in line and f"(tick {reply['tick']})" in line
    rec = read_record(csv)
    row = int(np.nonzero(rec["tick"] == reply["tick"])[0][0])
    faults = rec["minflt"][max(row - 50, 0):row + 1]
    # the preparation thread's stack is PREPARE_STACK_BYTES (256 pages); the default one
    # was 2048 faults in one row
    assert PREPARE_STACK_BYTES // 4096 < 1024 and int(faults.max()) < 1024, faults
    print(f"\ninject bank (real time): prepared in {reply['prepare_ms']:.1f} ms, "
          f"switched at tick {reply['tick']}")


@pytest.mark.realtime
def test_banks_prepared_beside_cpu_hogs_leave_the_loop_on_time(cfg: Any, tmp_path: Path) -> None:
    """Two CPU hogs beside a real-time run, and the paper's bank swapped in and out back to
    back for 6 s (a copy of it, and it): every request is answered, and the loop misses no
    more than 1 % of its deadlines and is not tripped, and no late wake-up waited with
    another Python thread alive: the preparation, which holds the GIL through its LAPACK
    calls, does their work on its own thread, not in a worker pool under the normal
    scheduler that the hogs keep off the CPUs. A trip is accepted only when every late
    wake-up was the host's (steal time, a stopped CPU)."""
    import shutil

    from aero_rt.controllers.bankcache import ensure_bank

    from aero_rt.streams.control import ControlError, send_request

    banks = [str(ensure_bank(cfg)), str(shutil.copy(ensure_bank(cfg), tmp_path / "dnrc.json"))]
    csv = tmp_path / "run.csv"
    control, run = _real_time_run(csv)
    hogs = [subprocess.Popen(["sh", "-c", "while :; do :; done"]) for _ in range(2)]
    replies: list[dict[str, Any]] = []
    lost = ""
    try:
        end = time.monotonic() + 6.0
        while time.monotonic() < end and not lost:
            try:
                replies.append(send_request(control, {"cmd": "bank",
                                                      "path": banks[len(replies) % 2]},
                                            timeout_s=5.0))
            except ControlError as exc:
                lost = str(exc)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        if run.poll() is None:
            with contextlib.suppress(Exception):
                send_request(control, {"cmd": "stop"}, timeout_s=5.0)
        try:
            out, err = run.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            run.kill()
            out, err = run.communicate()
    assert all(r["ok"] for r in replies), [r for r in replies if not r["ok"]][:1]
    rec = read_record(csv)
    causes = late_cause_masks(rec, 0.02)
    # no late wake-up spent waiting with another Python thread alive: the preparation never
    # held the loop off the GIL
    assert not causes["gil"].any(), (np.flatnonzero(causes["gil"]), _said(out, err))
    host = causes["steal"] | causes["stopped"]  # the hypervisor or a stopped CPU, not us
    if run.returncode != 0 or lost:  # a trip is the host's only: every late row its stall
        assert (causes["late"] <= host).all() and "deadlines missed" in out, (
            f"{lost}\n{_said(out, err)}")
    else:
        assert len(replies) >= 20 and int(rec["missed"].sum()) <= len(rec) // 100, (
            len(replies), int(rec["missed"].sum()), len(rec))
    print(f"\n{len(replies)} banks swapped beside two CPU hogs: {int(rec['missed'].sum())} "
          f"deadlines missed in {len(rec)} ticks")


@pytest.mark.parametrize(("argv", "text"), [
    (["inject", "bank"], "inject bank: expected FILE"),
    (["inject", "bank", "no-such-bank.json"], "inject bank no-such-bank.json: not found"),
    (["inject", "status", "lqri.json"], "lqri.json: unexpected argument"),
    (["inject", "bank", "x.json", "--torque", "1"], "--torque: not used by `inject bank`"),
])
def test_inject_bank_usage_errors_are_one_line_and_exit_2(
    argv: list[str], text: str, capsys: pytest.CaptureFixture[str],
) -> None:
    from aero_rt.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert text in err and len(err.splitlines()) == 1, err


def test_a_deferred_reply_is_sent_once_done_and_requests_behind_it_are_served() -> None:
    """The control server keeps a handler's future (a bank being prepared) and sends its
    reply on the first poll after it is done; a status request sent meanwhile is answered
    at once."""
    import threading

    from aero_rt.streams.control import ControlServer, send_request

    pending: Future[dict[str, Any]] = Future()

    def handler(cmd: dict[str, Any]) -> Any:
        return pending if cmd["cmd"] == "bank" else {"ok": True, "tick": 7}

    endpoint = f"tcp://127.0.0.1:{free_port()}"
    replies: dict[str, dict[str, Any]] = {}
    with ControlServer(endpoint, handler) as server:
        def ask(name: str, req: dict[str, Any]) -> None:
            replies[name] = send_request(endpoint, req, 10.0)

        bank = threading.Thread(target=ask, args=("bank", {"cmd": "bank", "path": "/b.json"}))
        bank.start()
        status = threading.Thread(target=ask, args=("status", {"cmd": "status"}))
        status.start()
        deadline = time.monotonic() + 10.0
        while status.is_alive() and time.monotonic() < deadline:
            server.poll()
            time.sleep(0.005)
        assert replies.get("status") == {"ok": True, "tick": 7}
        assert "bank" not in replies and bank.is_alive()
        pending.set_result({"ok": True, "tick": 9})
        while bank.is_alive() and time.monotonic() < deadline:
            server.poll()
            time.sleep(0.005)
        status.join()
        bank.join()
    assert replies["bank"] == {"ok": True, "tick": 9}
    assert server.served == 2 and server.handler_errors == 0


def test_the_preparation_thread_runs_one_real_time_priority_below_the_loop() -> None:
    """A thread the loop's SCHED_FIFO thread starts (it inherits the loop's priority) drops
    one priority below it; under the normal scheduler nothing changes."""
    import threading

    from aero_rt.runtime.operator import below_the_loop

    seen: dict[str, tuple[int, int]] = {}

    def prepare(name: str) -> None:
        below_the_loop()
        seen[name] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)

    def loop() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        except OSError:
            seen["refused"] = (0, 0)
            return
        t = threading.Thread(target=prepare, args=("fifo",))
        t.start()
        t.join()

    t = threading.Thread(target=loop)
    t.start()
    t.join()
    if "refused" in seen:
        pytest.skip("SCHED_FIFO needs root or an rtprio limit here")
    assert seen["fifo"] == (os.SCHED_FIFO, 79)
    prepare("normal")  # this thread: the normal scheduler
    assert seen["normal"] == (os.SCHED_OTHER, 0)
