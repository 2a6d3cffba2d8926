"""benchmarks.miss_trace's reading of ftrace's text output, on fixed trace lines."""

from __future__ import annotations

from benchmarks.miss_trace import late_timers, parse_trace, span_summary, wake_delays


def _line(task: str, flags: str, ts: str, event: str, rest: str) -> str:
    return f"{task:>16s}     [001] {flags} {ts}: {event}: {rest}"


_SW = "sched_switch"
_HS, _HE = "hrtimer_start", "hrtimer_expire_entry"
_LOOP_OUT = "prev_comm=python prev_pid=100 prev_prio=19 prev_state=S ==> "
#: A loop (pid 100, SCHED_FIFO) that sleeps, a CFS task (pid 200) holding the CPU 210 us
#: after the loop's timer woke it, then a timer firing 650 us late after a span with no event.
TRACE = ["# tracer: nop", *(_line(*f) for f in (
    ("python-100", "d..1.", "1000.000100", _HS, "hrtimer=00000000aaaa function=hrtimer_wakeup "
     "expires=1000001000000 softexpires=1000001000000 mode=ABS"),
    ("python-100", "d..2.", "1000.000110", _SW,
     _LOOP_OUT + "next_comm=other next_pid=200 next_prio=120"),
    ("other-200", "d.h..", "1000.001008", "local_timer_entry", "vector=236"),
    ("other-200", "d.h..", "1000.001008", _HE,
     "hrtimer=00000000aaaa function=hrtimer_wakeup now=1000001008000"),
    ("other-200", "dNh3.", "1000.001010", "sched_wakeup",
     "comm=python pid=100 prio=19 target_cpu=001"),
    ("other-200", "dNh..", "1000.001010", "hrtimer_expire_exit", "hrtimer=00000000aaaa"),
    ("other-200", "dNh..", "1000.001011", "local_timer_exit", "vector=236"),
    ("other-200", "..s1.", "1000.001100", "softirq_entry", "vec=3 [action=NET_RX]"),
    ("other-200", "..s1.", "1000.001130", "softirq_exit", "vec=3 [action=NET_RX]"),
    ("other-200", "d..2.", "1000.001220", _SW, "prev_comm=other prev_pid=200 prev_prio=120 "
     "prev_state=R+ ==> next_comm=python next_pid=100 next_prio=19"),
    ("python-100", "d..1.", "1000.001300", _HS, "hrtimer=00000000bbbb function=hrtimer_wakeup "
     "expires=1000002000000 softexpires=1000002000000 mode=ABS"),
    ("python-100", "d..2.", "1000.001310", _SW,
     _LOOP_OUT + "next_comm=swapper/1 next_pid=0 next_prio=120"),
    ("<idle>-0", "d.h..", "1000.002650", _HE,
     "hrtimer=00000000bbbb function=hrtimer_wakeup now=1000002650000"),
))]


def test_the_trace_reads_as_events_with_their_fields() -> None:
    ev = parse_trace(TRACE)
    assert len(ev) == 13
    assert ev[0].t_ns == 1000_000_100_000 and ev[0].pid == 100 and ev[0].name == "hrtimer_start"
    assert ev[0].fields["expires"] == "1000001000000"
    assert ev[1].fields["next_pid"] == "200" and ev[9].fields["prev_state"] == "R+"


def test_a_wake_up_held_by_another_task_and_a_late_timer_are_named() -> None:
    ev = parse_trace(TRACE)
    assert wake_delays(ev, 100) == [(1000_001_010_000, 210_000, "other R+")]
    assert late_timers(ev) == [(1000_002_000_000, 650_000, "<idle>-0")]
    s = span_summary(ev, 1000_000_000_000, 1000_001_300_000, 100)
    assert s["wake_to_run_us"] == 210.0 and s["held_by"] == "other-200 R+"
    assert s["spent_us"]["softirq 3"] == 30.0
    assert s["run_us"]["other"] == 1110.0
    assert s["timers"] == [(1000_001_000_000, 1000_001_008_000)]
    assert s["gap_us"] == 898.0  # from the loop's switch out to the timer interrupt
