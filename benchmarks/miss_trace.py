"""What ran on the loop's CPU during its late wake-ups, from the kernel's trace (ftrace).

One bench child (``aero-rt bench --child fifo``: the real loop on the simulated AERO, the
sockets bound, SCHED_FIFO) flies pinned to one CPU, optionally with ``cyclictest`` on the
other and a CPU hog per CPU, while ftrace records on the loop's CPU: the scheduler's
switches and wake-ups, interrupts and softirqs, the local timer and the other interrupt
vectors, hrtimer expiries, work items and idle entries (trace clock ``mono``, the loop's
clock). For each late wake-up of the child's record (``aero_rt.runtime.timing.late_causes``)
it prints, over the span from the loop's previous wake-up to this one: how far behind
its deadline it woke, the causes its counters met, the time on its CPU of each interrupt
handler, softirq, interrupt vector, work item and other task, the loop's own run time,
the largest span with no event at all (a virtual CPU that did not run logs nothing) and
when the loop's sleep timer expired against when it was due. ``--show`` also prints the
trace lines of the span. The figures are reported, never asserted. Needs root, tracefs
and two CPUs; the tracing state is restored at the end.

Run: ``python -m benchmarks.miss_trace [--rate-hz 1000] [--duration 20] [--spin 0]
[--load idle|hog] [--cyclictest] [--variant loop] [--show N] [--keep FILE]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Event", "main", "parse_trace", "span_summary"]

TRACEFS = "/sys/kernel/tracing"

#: The events recorded (those the kernel lacks are left out).
EVENTS = ("sched:sched_switch", "sched:sched_wakeup", "sched:sched_migrate_task",
          "irq:irq_handler_entry", "irq:irq_handler_exit", "irq:softirq_entry",
          "irq:softirq_exit", "irq_vectors:local_timer_entry", "irq_vectors:local_timer_exit",
          "irq_vectors:reschedule_entry", "irq_vectors:reschedule_exit",
          "irq_vectors:call_function_entry", "irq_vectors:call_function_exit",
          "irq_vectors:call_function_single_entry", "irq_vectors:call_function_single_exit",
          "irq_vectors:irq_work_entry", "irq_vectors:irq_work_exit",
          "timer:hrtimer_start", "timer:hrtimer_expire_entry", "timer:hrtimer_expire_exit",
          "timer:timer_expire_entry", "timer:timer_expire_exit",
          "workqueue:workqueue_execute_start", "workqueue:workqueue_execute_end",
          "power:cpu_idle")

LINE = re.compile(r"^\s*(?P<comm>.*?)-(?P<pid>\d+)\s+\[(?P<cpu>\d+)\]\s+(?P<flags>\S+)\s+"
                  r"(?P<ts>\d+\.\d+):\s+(?P<event>\w+):\s?(?P<rest>.*)$")
FIELD = re.compile(r"(\w+)=(\S+)")


@dataclass
class Event:
    """One trace line: its time (monotonic ns, to the trace's microsecond), the task it
    ran in, the event's name and its ``key=value`` fields."""

    t_ns: int
    pid: int
    comm: str
    name: str
    fields: dict[str, str] = field(default_factory=dict)
    line: str = ""


def parse_trace(lines: Iterable[str]) -> list[Event]:
    """The events of ftrace's text output (comment lines skipped)."""
    out = []
    for ln in lines:
        m = LINE.match(ln)
        if not m:
            continue
        sec, _, frac = m["ts"].partition(".")
        t = int(sec) * 1_000_000_000 + int(frac.ljust(9, "0")[:9])
        out.append(Event(t, int(m["pid"]), m["comm"].strip(), m["event"],
                         dict(FIELD.findall(m["rest"])), ln.rstrip()))
    return out


#: Entry and exit events of what interrupts a task, and the field that names the entry.
_PAIRS = {"irq_handler_entry": ("irq_handler_exit", "name"),
          "softirq_entry": ("softirq_exit", "vec"),
          "local_timer_entry": ("local_timer_exit", ""),
          "reschedule_entry": ("reschedule_exit", ""),
          "call_function_entry": ("call_function_exit", ""),
          "call_function_single_entry": ("call_function_single_exit", ""),
          "irq_work_entry": ("irq_work_exit", ""),
          "hrtimer_expire_entry": ("hrtimer_expire_exit", "function"),
          "timer_expire_entry": ("timer_expire_exit", "function"),
          "workqueue_execute_start": ("workqueue_execute_end", "function")}


def span_summary(events: list[Event], lo: int, hi: int, loop_pid: int) -> dict[str, Any]:
    """What the trace shows from ``lo`` to ``hi`` (ns) on one CPU (``events`` in time
    order): us per interrupt handler, softirq, vector, timer and work item; us per task
    running (``loop`` for ``loop_pid``, ``idle``); the largest span with no event, us, and
    where it began; the loop's timer expiries ``(due, fired)``, ns."""
    inside = [e for e in events if lo <= e.t_ns <= hi]
    spent: collections.Counter[str] = collections.Counter()
    open_: dict[str, tuple[int, str]] = {}
    run: collections.Counter[str] = collections.Counter()
    cur, since = None, lo
    before = [e for e in events if e.t_ns < lo and e.name == "sched_switch"]
    if before:
        f = before[-1].fields
        cur = "loop" if f.get("next_pid") == str(loop_pid) else f.get("next_comm", "?")
    gap, gap_at, last = 0, lo, lo
    woken, held = -1, ("no switch to it traced", -1)
    timers: list[tuple[int, int]] = []
    starts: dict[str, int] = {}
    for e in inside:
        if e.t_ns - last > gap:
            gap, gap_at = e.t_ns - last, last
        last = e.t_ns
        if e.name in _PAIRS:
            exit_name, key = _PAIRS[e.name]
            label = f"{e.name.removesuffix('_entry').removesuffix('_start')}"
            if key:
                label += f" {e.fields.get(key, '?')}"
            open_[exit_name] = (e.t_ns, label)
            if e.name == "hrtimer_expire_entry" and e.fields.get("function") == "hrtimer_wakeup":
                due = starts.get(e.fields.get("hrtimer", ""), -1)
                timers.append((due, e.t_ns))
        elif e.name in open_:
            t0, label = open_.pop(e.name)
            spent[label] += e.t_ns - t0
        elif e.name == "hrtimer_start" and e.fields.get("function") == "hrtimer_wakeup":
            starts[e.fields.get("hrtimer", "")] = int(e.fields.get("expires", "0"))
        elif e.name == "sched_wakeup" and e.fields.get("pid") == str(loop_pid):
            woken = e.t_ns
        elif e.name == "sched_switch":
            if woken >= 0 and e.fields.get("next_pid") == str(loop_pid):
                held = (f"{e.fields.get('prev_comm')}-{e.fields.get('prev_pid')} "
                        f"{e.fields.get('prev_state')}", e.t_ns - woken)
            if cur is not None:
                run[cur] += e.t_ns - since
            f = e.fields
            cur = "loop" if f.get("next_pid") == str(loop_pid) else (
                "idle" if f.get("next_pid") == "0" else f.get("next_comm", "?"))
            since = e.t_ns
    if hi - last > gap:
        gap, gap_at = hi - last, last
    if cur is not None:
        run[cur] += hi - since
    return {"spent_us": {k: v / 1e3 for k, v in spent.most_common()},
            "run_us": {k: v / 1e3 for k, v in run.most_common()},
            "gap_us": gap / 1e3, "gap_at_ns": gap_at, "timers": timers, "events": inside,
            "wake_to_run_us": held[1] / 1e3, "held_by": held[0]}


def wake_delays(events: list[Event], loop_pid: int) -> list[tuple[int, int, str]]:
    """Each wake-up of ``loop_pid``: ``(woken, ns until it ran, the task it took the CPU
    from with that task's state)``."""
    out: list[tuple[int, int, str]] = []
    woken, me = -1, str(loop_pid)
    for e in events:
        if e.name == "sched_wakeup" and e.fields.get("pid") == me:
            woken = e.t_ns
        elif e.name == "sched_switch" and e.fields.get("next_pid") == me and woken >= 0:
            f = e.fields
            out.append((woken, e.t_ns - woken,
                        f"{f.get('prev_comm')} {f.get('prev_state')}"))
            woken = -1
    return out


def late_timers(events: list[Event], late_ns: int = 300_000) -> list[tuple[int, int, str]]:
    """Each hrtimer that fired at least ``late_ns`` after its expiry: ``(expiry, ns late,
    the task the interrupt came in)``; a timer due while its CPU did not run fires late."""
    due: dict[str, int] = {}
    out: list[tuple[int, int, str]] = []
    for e in events:
        f = e.fields
        if e.name == "hrtimer_start":
            due[f.get("hrtimer", "")] = int(f.get("softexpires", f.get("expires", "0")))
        elif e.name == "hrtimer_expire_entry" and f.get("hrtimer", "") in due:
            t, now = due.pop(f.get("hrtimer", "")), int(f.get("now", "0"))
            if now - t >= late_ns and (not out or out[-1][0] + out[-1][1] != now):
                out.append((t, now - t, f"{e.comm}-{e.pid}"))
    return out


def _write(name: str, value: str) -> None:
    with open(os.path.join(TRACEFS, name), "w") as f:
        f.write(value)


def _read(name: str) -> str:
    with open(os.path.join(TRACEFS, name)) as f:
        return f.read()


class Tracing:
    """ftrace on CPU ``cpu`` for the events of :data:`EVENTS` (a context manager: the
    clock, buffer size, CPU mask and events are restored on exit)."""

    def __init__(self, cpu: int, buffer_kb: int = 262144, also: int = -1) -> None:
        self.cpu, self.buffer_kb = cpu, buffer_kb
        self.also = 1 << also if also >= 0 else 0  # another CPU's trace, for read()
        self.saved: dict[str, str] = {}

    def __enter__(self) -> Tracing:
        if not os.path.isdir(os.path.join(TRACEFS, "events")):
            subprocess.run(["mount", "-t", "tracefs", "nodev", TRACEFS], check=True)
        clock = _read("trace_clock")
        self.saved = {"trace_clock": re.search(r"\[(\w+)\]", clock).group(1),  # type: ignore[union-attr]
                      "buffer_size_kb": _read("buffer_size_kb").split()[0],
                      "tracing_cpumask": _read("tracing_cpumask").strip()}
        try:
            self._setup()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _setup(self) -> None:
        _write("tracing_on", "0")
        _write("trace", "")
        _write("trace_clock", "mono")
        _write("buffer_size_kb", str(self.buffer_kb))
        _write("tracing_cpumask", f"{(1 << self.cpu) | self.also:x}")
        have = set(_read("available_events").split())
        _write("set_event", "")
        for ev in EVENTS:
            if ev in have:
                _write("events/" + ev.replace(":", "/") + "/enable", "1")
        _write("tracing_on", "1")

    def stop(self) -> list[str]:
        _write("tracing_on", "0")
        return self.read(self.cpu)

    @staticmethod
    def read(cpu: int) -> list[str]:
        """CPU ``cpu``'s trace lines."""
        with open(os.path.join(TRACEFS, f"per_cpu/cpu{cpu}/trace")) as f:
            return f.readlines()

    def __exit__(self, *exc: object) -> None:
        _write("tracing_on", "0")
        _write("set_event", "")
        _write("trace", "")
        for k, v in self.saved.items():
            _write(k, v)
        _write("tracing_on", "1")


def _fly(args: argparse.Namespace, loop_cpu: int, ct_cpu: int) -> tuple[dict[str, Any], int]:
    """The bench child's row and its pid, cyclictest beside it when asked."""
    from aero_rt.analysis import bench

    cmd = [sys.executable, "-m", "aero_rt", "bench", "--child", "fifo", "--duration",
           f"{args.duration:g}", "--child-spin", str(args.spin), "--child-cpu", str(loop_cpu),
           "--child-variant", args.variant, "--rate-hz", f"{args.rate_hz:g}"]
    ct: list[dict[str, Any]] = []
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as child:
        assert child.stderr is not None
        th = None
        for line in child.stderr:
            if line.strip() == bench._STARTING:
                if args.cyclictest:
                    th = threading.Thread(target=lambda: ct.append(bench.cyclictest(
                        "fifo", args.duration, round(1e6 / args.rate_hz), 80, ct_cpu)))
                    th.start()
                break
        out, err = child.communicate(timeout=args.duration + 120)
        if th is not None:
            th.join()
    if child.returncode:
        raise SystemExit(f"miss trace: the child failed: {err.strip()[-300:]}")
    row: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    if ct:
        row["cyclictest"] = {k: ct[0][k] for k in ("late_p99_us", "late_max_us", "misses")}
    return row, child.pid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.miss_trace")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--spin", type=int, default=0, help="the loop's spin, us (default 0)")
    ap.add_argument("--load", choices=("idle", "hog"), default="idle")
    ap.add_argument("--cyclictest", action="store_true", help="cyclictest on the other CPU")
    ap.add_argument("--variant", default="loop", help="the bench child's loop (default loop)")
    ap.add_argument("--cpu", type=int, default=1, help="the loop's CPU (default 1)")
    ap.add_argument("--show", type=int, default=0, metavar="N",
                    help="print the trace lines of the first N late wake-ups")
    ap.add_argument("--keep", metavar="FILE", help="write the loop CPU's trace to FILE, "
                    "the child's row to FILE.row.json (and with --cyclictest the other CPU's "
                    "trace to FILE.other)")
    args = ap.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    if os.geteuid() != 0 or len(cpus) < 2 or not os.path.isdir(TRACEFS):
        print("miss trace: not measured here (needs root, tracefs and two CPUs)")
        return 0
    from aero_rt.analysis import bench

    other = next(c for c in cpus if c != args.cpu)
    hogs = bench.start_hogs(len(cpus), args.duration + 30) if args.load == "hog" else []
    try:
        also = other if args.cyclictest and args.keep else -1
        with Tracing(args.cpu, also=also) as tr:
            row, pid = _fly(args, args.cpu, other)
            lines = tr.stop()
            if also >= 0:
                with open(args.keep + ".other", "w") as f:
                    f.writelines(tr.read(also))
    finally:
        bench.stop_hogs(hogs)
    if args.keep:
        with open(args.keep, "w") as f:
            f.writelines(lines)
        with open(args.keep + ".row.json", "w") as f:
            json.dump({**row, "pid": pid}, f)
    events = parse_trace(lines)
    T = round(1e9 / args.rate_hz)
    t0 = int(row["t0_ns"])
    print(f"miss trace: {args.rate_hz:g} Hz, spin {args.spin} us, {args.load}, "
          f"{args.duration:g} s on CPU {args.cpu}: {len(events)} events; loop p99 "
          f"{row['late_p99_us']:.0f} us, max {row['late_max_us']:.0f} us, misses "
          f"{row['misses']}, late wake-ups {row['slow_late']}"
          + (f"; cyclictest {row['cyclictest']}" if "cyclictest" in row else ""))
    if events and events[0].t_ns > t0:
        print(f"  (the trace begins {(events[0].t_ns - t0) / 1e9:.3f} s into the loop: "
              "the buffer filled)")
    delays = wake_delays(events, pid)
    slow = [d for d in delays if d[1] >= 50_000]
    who = collections.Counter(d[2] for d in slow)
    print(f"  the loop's wake-ups in the trace: {len(delays)}, {len(slow)} of them 50 us or "
          f"more from its wake-up to its run (the CPU then held by: "
          + (", ".join(f"{k} {n}" for k, n in who.most_common(8)) or "-") + ")")
    lt = late_timers(events)
    print(f"  timers that fired 300 us or more after their expiry: {len(lt)}"
          + "".join(f"; {(t - t0) / 1e9:.3f} s +{d / 1e3:.0f} us ({who})"
                    for t, d, who in lt[:12]))
    for n, w in enumerate(row["late_rows"]):
        behind = round(w["behind_us"] * 1e3)  # from the deadline before any skip
        deadline = t0 + round(w["t_s"] * 1e9) - (behind // T) * T
        wake = deadline + behind
        s = span_summary(events, deadline - T, wake, pid)
        fired = [(f - d) / 1e3 for d, f in s["timers"] if d > 0]
        print(f"- t {w['t_s']:.4f} s: behind {w['behind_us']:.0f} us, {'+'.join(w['causes'])} "
              f"(cpu {w['cpu_us']:.0f}, lost {w['lost_us']:.0f}, runq {w['runq_us']:.0f} us); "
              f"trace: run {_fmt(s['run_us'])}; in it {_fmt(s['spent_us'])}; "
              f"woken to run {s['wake_to_run_us']:.0f} us (the CPU's task then "
              f"{s['held_by']}); no event for {s['gap_us']:.0f} us from "
              f"{(s['gap_at_ns'] - deadline) / 1e3:+.0f} us; sleep timer fired "
              + (", ".join(f"{x:+.0f}" for x in fired) or "-") + " us after due")
        if n < args.show:
            for e in s["events"]:
                print(f"    {(e.t_ns - deadline) / 1e3:+8.0f} {e.line.strip()[:150]}")
    return 0


def _fmt(d: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.0f}" for k, v in list(d.items())[:6] if v >= 1) or "-"


if __name__ == "__main__":
    sys.exit(main())
