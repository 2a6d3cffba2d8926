"""``aero-rt bench``, briefly: real child loops, a real CPU hog that it cleans up, real
cyclictest when installed. The figures themselves are not asserted (they belong to the
machine); the table's structure, the hog's bounds and the histogram reading are.
About 5 s in all.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aero_rt.analysis.bench import cyclictest
from aero_rt.analysis.bench_report import format_table

KEYS = {"source", "policy", "load", "spin_us", "samples", "late_median_us", "late_p99_us",
        "late_p999_us", "late_max_us", "compute_median_us", "compute_p99_us", "misses",
        "late_ticks", "skipped"}


def _hog_pids() -> list[int]:
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                cmd = Path(f"/proc/{d}/cmdline").read_bytes()
            except OSError:
                continue
            if b"end=time.monotonic()+" in cmd:
                pids.append(int(d))
    return pids


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    e = dict(os.environ)
    e["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("cache"))
    return e


@pytest.mark.realtime
def test_bench_runs_idle_and_loaded_and_writes_json(env: dict[str, str], tmp_path: Path) -> None:
    out_json = tmp_path / "bench.json"
    before = set(_hog_pids())
    out = subprocess.run(
        [sys.executable, "-m", "aero_rt", "bench", "--duration", "0.6", "--policies", "none",
         "--loads", "idle,hog", "--hogs", "1", "--out", str(out_json)],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    doc = json.loads(out_json.read_text())
    rows = doc["rows"]
    loops = [r for r in rows if r["source"] == "aero-rt loop"]
    assert [(r["policy"], r["load"]) for r in loops] == [("none", "idle"), ("none", "hog")]
    for r in rows:
        assert set(r) >= KEYS
    for r in loops:
        # 0.6 s is 30 deadlines: each ran (a sample) or was skipped (a loaded machine may)
        assert r["samples"] + r["skipped"] == 30 and r["clean"] is True
        # a miss (a wake-up a period or more late) skips at least one period and is late
        assert r["misses"] <= r["skipped"] and r["misses"] <= r["late_ticks"]
        assert (r["misses"] > 0) == (r["skipped"] > 0)
        assert r["late_median_us"] <= r["late_p99_us"] <= r["late_p999_us"] <= r["late_max_us"]
    if shutil.which("cyclictest"):
        assert [r["load"] for r in rows if r["source"] == "cyclictest"] == ["idle", "hog"]
    assert "late med (us)" in out.stdout and "compute med (us)" in out.stdout
    assert "misses" in out.stdout and "late ticks" in out.stdout and 'key: "late"' in out.stdout
    # progress on stderr: a line per configuration as it starts, with elapsed/total
    jobs = len(rows)
    progress = [ln for ln in out.stderr.splitlines() if ln.startswith("bench: [")]
    assert [ln.split("]")[0] for ln in progress] == [f"bench: [{i}/{jobs}" for i in
                                                     range(1, jobs + 1)]
    assert progress[0].startswith("bench: [1/") and "loop none idle: 0:00 elapsed of about" \
        in progress[0]
    assert f"bench: {jobs} configurations in " in out.stderr
    assert set(_hog_pids()) - before == set()  # the bench killed its own load


@pytest.mark.realtime
@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) missing")
def test_together_runs_cyclictest_over_the_loops_own_window(env: dict[str, str],
                                                            tmp_path: Path) -> None:
    """``--together``: one configuration, two rows, cyclictest timed beside the loop (it
    starts when the child says its loop starts, so that its window is the loop's)."""
    out_json = tmp_path / "bench.json"
    out = subprocess.run(
        [sys.executable, "-m", "aero_rt", "bench", "--duration", "1", "--policies", "none",
         "--loads", "idle", "--together", "--out", str(out_json)],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    rows = json.loads(out_json.read_text())["rows"]
    assert [r["source"] for r in rows] == ["aero-rt loop", "cyclictest"]
    assert all(r["together"] for r in rows) and rows[1]["samples"] == 50
    assert rows[0]["samples"] + rows[0]["skipped"] == 50
    assert "bench: 1 configurations in " in out.stderr


def test_halves_merge_by_their_histograms() -> None:
    """``--together``'s two halves (the CPUs swapped) make one row: counts summed, the
    quantiles those of the summed histogram (not an average of the halves')."""
    from aero_rt.analysis.bench_report import merge_rows

    a = {"source": "cyclictest", "samples": 100, "late_max_us": 50.0, "misses": 1,
         "late_ticks": None, "skipped": None, "compute_median_us": None,
         "compute_p99_us": None, "hist": {"10": 99}, "overflows": 1, "cpu": 0}
    b = {**a, "late_max_us": 30.0, "misses": 0, "hist": {"20": 100}, "overflows": 0,
         "cpu": 1}
    m = merge_rows([a, b], 1000)
    assert m["samples"] == 200 and m["misses"] == 1 and m["late_max_us"] == 50.0
    assert m["late_median_us"] == 20.0  # 99 of 200 at 10 us: the 100th is at 20
    assert m["late_p99_us"] == 20.0 and m["late_p999_us"] == 100_000.0  # the overflow
    assert m["hist"] == {"10": 99, "20": 100} and m["cpu"] == "0+1"


def test_bad_options_are_one_line_errors(env: dict[str, str]) -> None:
    for args, msg in (
        (["--loads", "idle,storm"], "--loads 'idle,storm': expected"),
        (["--policies", "rr"], "--policies 'rr': expected a comma-separated list"),
        (["--duration", "0"], "argument --duration: expected a number of seconds > 0"),
    ):
        out = subprocess.run([sys.executable, "-m", "aero_rt", "bench", *args],
                             capture_output=True, text=True, env=env, timeout=60)
        assert out.returncode == 2
        assert msg in out.stderr and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.realtime
@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) missing")
def test_cyclictest_histogram_is_read() -> None:
    row = cyclictest("none", 0.5, 20_000, 80)
    assert row["samples"] == 25
    assert 0 <= row["late_median_us"] <= row["late_p99_us"] <= row["late_max_us"] + 1
    # misses are the samples later than one period (20 ms): consistent with the maximum
    assert 0 <= row["misses"] <= row["samples"]
    assert (row["misses"] > 0) == (row["late_max_us"] >= 20_000)


def test_table_has_one_line_per_row_and_aligned_columns() -> None:
    rows = [
        {"source": "aero-rt loop", "policy": "fifo", "load": "idle", "spin_us": 300,
         "samples": 10, "late_median_us": 1.5, "late_p99_us": 12.0, "late_p999_us": 13.0,
         "late_max_us": 14.0, "compute_median_us": 100.0, "compute_p99_us": 200.0, "misses": 0},
        {"source": "cyclictest", "policy": "fifo", "load": "idle", "spin_us": 0,
         "samples": 10, "late_median_us": 30.0, "late_p99_us": 80.0, "late_p999_us": 90.0,
         "late_max_us": 99.0, "compute_median_us": None, "compute_p99_us": None, "misses": 0},
    ]
    lines = format_table(rows).splitlines()
    assert len(lines) == 4
    assert len({len(line) for line in lines}) == 1
    assert "1.5" in lines[2] and lines[3].split()[-4] == "-"  # cyclictest: no compute


def test_miss_ratio_interval_is_the_exact_binomial_one() -> None:
    """Golden: the Clopper-Pearson 95 % interval of 50 successes in 100 is 0.3983-0.6017
    (R's ``binom.test(50, 100)``), so equal counts give a rate ratio of 1 within
    0.662-1.511; the interval is symmetric in the logarithm when the counts swap."""
    from aero_rt.analysis.bench_report import describe_misses, miss_ratio

    ratio, lo, hi = miss_ratio(50, 50)
    assert ratio == 1.0
    assert lo == pytest.approx(0.3983 / 0.6017, abs=1e-3)
    assert hi == pytest.approx(0.6017 / 0.3983, abs=1e-3)
    r2, lo2, hi2 = miss_ratio(43, 53)
    assert r2 == pytest.approx(43 / 53)
    _, lo1, hi1 = miss_ratio(53, 43)
    assert lo2 == pytest.approx(1.0 / hi1) and hi2 == pytest.approx(1.0 / lo1)
    # one count above the other is no evidence; 100 against 40 is
    assert "within the counts' noise" in describe_misses(53, 43)
    assert "more than cyclictest's" in describe_misses(100, 40)
    assert "fewer than cyclictest's" in describe_misses(40, 100)
    assert describe_misses(0, 0) == "no misses on either"
    with pytest.raises(ValueError, match="expected integers >= 0"):
        miss_ratio(-1, 3)


def test_ratios_pool_the_configurations_run_beside_cyclictest() -> None:
    """Each ``--together`` configuration says its miss ratio and interval; with two or more,
    one line pools their counts (the test that has the power to tell)."""
    from aero_rt.analysis.bench_report import ratio_lines

    def pair(load: str, mine: int, ref: int) -> list[dict[str, object]]:
        loop = {"source": "aero-rt loop", "policy": "fifo", "load": load, "spin_us": 300,
                "late_p99_us": 10.0, "misses": mine, "late_ticks": mine, "skipped": mine,
                "together": True, "cpu": "0+1"}
        return [loop, {"source": "cyclictest", "policy": "fifo", "load": load,
                       "late_p99_us": 50.0, "misses": ref, "together": True, "cpu": "1+0"}]

    lines = ratio_lines(pair("idle", 32, 25) + pair("hog", 24, 18))
    assert len(lines) == 3
    assert "misses 32 against cyclictest's 25" in lines[0] and "miss ratio 1.28" in lines[0]
    assert lines[2].startswith("SCHED_FIFO, all 2 configurations beside cyclictest: misses "
                               "56 against 43; miss ratio 1.3")
    assert "within the counts' noise" in lines[2]
    assert len(ratio_lines(pair("idle", 1, 1))) == 1  # one configuration: nothing to pool


@pytest.mark.realtime
@pytest.mark.parametrize("variant", ["bare", "nosockets"])
def test_the_lighter_child_loops_keep_the_grid_and_the_rule(env: dict[str, str],
                                                           variant: str) -> None:
    """The children ``benchmarks/miss_sources.py`` flies beside cyclictest: the bare wait
    and the loop without its sockets cover the same grid (ticks + skipped periods = the
    deadlines of the window) and count a miss by the same rule (a tick after skipped
    periods) as the loop."""
    out = subprocess.run(
        [sys.executable, "-m", "aero_rt", "bench", "--child", "none", "--duration", "1",
         "--child-variant", variant],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout.strip().splitlines()[-1])
    assert KEYS - {"load"} <= set(row)  # (the parent adds the load)
    assert row["samples"] + row["skipped"] == 50
    assert row["misses"] <= row["late_ticks"]
    assert (row["misses"] > 0) == (row["skipped"] > 0)
    assert 0.0 <= row["late_median_us"] <= row["late_max_us"] < 20_000.0  # behind the
    # deadline it kept (a skipped period moves the deadline on)
    assert row["source"] == ("bare loop" if variant == "bare" else "aero-rt loop")


def test_a_loop_row_lists_its_late_wake_ups_with_their_counters_and_causes() -> None:
    """``late_rows``: each late wake-up's time, how far behind it woke (a skip counts its
    periods), its run-queue wait over its row and the one before, its CPU's steal with the
    follow-up reading's, and the causes it met (``host`` for none); the table names the
    kernel's causes, and merged halves sum the run's steal and keep every late wake-up."""
    from aero_rt.analysis.bench import late_rows
    from aero_rt.analysis.bench_report import merge_rows
    from aero_rt.runtime.record import RECORD_DTYPE

    rec = np.zeros(50, dtype=RECORD_DTYPE)
    rec["t_s"] = np.arange(50) * 0.02
    rec["steal_us"], rec["irqs"] = -1.0, -1
    rec["late_us"][10], rec["runq_us"][9], rec["runq_us"][10] = 2500.0, 1000.0, 500.0
    rec["late_us"][30], rec["missed"][30] = 100.0, 1
    rec["steal_us"][[10, 11, 30, 31]] = [0.0, 0.0, 0.0, 10000.0]
    rec["irqs"][[10, 11, 30, 31]] = 0
    rows = late_rows(rec, 0.02)
    assert [(w["t_s"], w["behind_us"], w["runq_us"], w["steal_us"]) for w in rows] == [
        (0.2, 2500.0, 1500.0, 0.0), (0.6, 20100.0, 0.0, 10000.0)]
    assert rows[0]["causes"] == ["runnable"] and rows[1]["causes"] == ["steal"]
    rec["runq_us"][9] = 0.0
    assert late_rows(rec, 0.02)[0]["causes"] == ["host"]

    half = {"source": "aero-rt loop", "samples": 25, "late_max_us": 10.0, "misses": 0,
            "late_ticks": 1, "skipped": 0, "compute_median_us": 1.0, "compute_p99_us": 2.0,
            "hist": {"1": 25}, "overflows": 0, "steal_run_ms": 20.0, "late_rows": rows[:1],
            "cpu": 0, "clean": True, "reason": "completed"}
    m = merge_rows([half, {**half, "cpu": 1, "late_rows": rows[1:]}], 20_000)
    assert m["steal_run_ms"] == 40.0
    assert [(w["t_s"], w["cpu"]) for w in m["late_rows"]] == [(0.2, 0), (0.6, 1)]
    head = format_table([m]).splitlines()[0].split()
    for name in ("runq", "steal", "irq", "stopped", "host"):
        assert name in head
