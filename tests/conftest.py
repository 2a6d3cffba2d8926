"""Shared pytest configuration."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from aero_rt.runtime.signals import STOP_SIGNALS


def pytest_configure(config: pytest.Config) -> None:
    """The stop signals at their defaults, as in a shell's foreground, whatever the runner
    ignored (``nohup``: SIGHUP; a background job of a non-interactive shell: SIGINT and
    SIGQUIT). ``aero-rt run`` leaves an ignored signal ignored (``Supervisor.signals`` in
    :mod:`aero_rt.runtime.safety`), and a child inherits an ignored one: the tests that stop a
    run with a signal, in this process or in a child, would see it fly on to its end."""
    for sig in STOP_SIGNALS:
        if signal.getsignal(sig) is signal.SIG_IGN:
            signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT
                          else signal.SIG_DFL)


# Hypothesis's per-example deadline and its too-slow check are wall-clock bounds: the tests
# not marked realtime run at nice 19 beside the real-time ones and may wait for a CPU.
settings.register_profile("suite", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("suite")


@pytest.fixture(scope="session")
def bank_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An ``XDG_CACHE_HOME`` of the session's own for ``aero-rt`` subprocesses, not the
    user's cache: the first run that needs the paper's bank designs it there, once for
    every test that uses it."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(autouse=True)
def _normal_scheduler_after_each_test() -> Iterator[None]:
    """Fail a test that leaves this process under a real-time policy or its memory locked
    (a policy applied in-process and not taken back), and restore the normal scheduler:
    every later test and every child it starts would inherit the policy, and SCHED_FIFO
    children at one priority spin against each other (OpenBLAS's threads wait by spinning)
    until the machine hangs."""
    yield
    policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    with open("/proc/self/status", encoding="ascii") as f:
        locked_kb = next((int(ln.split()[1]) for ln in f if ln.startswith("VmLck:")), 0)
    rtpolicy = sys.modules.get("aero_rt.runtime.rtpolicy")
    blas_limited = getattr(rtpolicy, "_blas_limits", None) is not None
    if policy != os.SCHED_OTHER or locked_kb or blas_limited:
        from aero_rt.runtime.rtpolicy import restore

        restore()
        pytest.fail(f"the test left this process under scheduling policy {policy} with "
                    f"{locked_kb} kB of memory locked"
                    f"{' and its BLAS pools at one thread' if blas_limited else ''} "
                    "(restored to SCHED_OTHER, unlocked)", pytrace=False)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("AERO_RT_HARDWARE"):
        return
    skip = pytest.mark.skip(reason="needs a real AERO: set AERO_RT_HARDWARE=1 (and the driver URL)")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
