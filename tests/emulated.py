"""Test helpers for `aero-rt emulate` subprocesses: start one on a pty, finish a process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def start_emulator(*args: str) -> tuple[subprocess.Popen[str], str]:
    """``aero-rt emulate ARGS`` in a subprocess; returns it and the pty it serves."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "aero_rt", "emulate", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("aero-rt emulate: emulated AERO on /dev/"), line
    return proc, line.split(" on ", 1)[1].split()[0]


def finish(proc: subprocess.Popen[str], timeout: float = 60) -> tuple[str, str]:
    """Wait for ``proc``'s output; kill it if it outlives ``timeout`` seconds."""
    try:
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
