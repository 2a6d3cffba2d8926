"""Bad inputs to the CLI: each one is a one-line error naming the input and what was
expected, exit code 2, never a traceback (exit 1 would read as a trip).

Every case here ended in a traceback and exit 1 before (overflows, a 173 GiB record
allocation, decoding errors, recursion in the JSON parser, an infinite poll timeout, a
full disk at the record's header).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from aero_rt.cli import main

BINARY = bytes(range(256)) * 4  # not UTF-8 from byte 0x80 on


def _write(path: Path, data: str | bytes) -> Path:
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data, encoding="utf-8")
    return path


RUN = ("run", "--lockstep", "--no-telemetry", "--quiet", "--disturb", "none")

# (id, argv builder given a tmp dir, the input named in the message, what the message says)
CASES: list[tuple[str, Callable[[Path], list[str]], str, str]] = [
    ("sndhwm-2^31",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml", "[telemetry]\nsndhwm = 2147483648\n"))],
     "telemetry.sndhwm", "expected an integer >= 1 and <= 100000"),
    ("plant-l-1e200",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml", "[plant]\nl = 1e200\n"))],
     "plant.l", "expected a number > 0 and <= 1e+06"),
    ("period-1e-9",
     lambda d: [*RUN, "--config", str(_write(
         d / "c.toml", "[loop]\nperiod_s = 1e-9\n[design]\nperiod_s = 1e-9\n"))],
     "design.period_s", "expected a number >= 0.001"),
    ("binary-config",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml", BINARY))],
     "c.toml", "not UTF-8 text"),
    ("nested-config",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml", "a = " + "[" * 100000))],
     "c.toml", "nested too deeply"),
    ("duration_s-1e300",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml", "[loop]\nduration_s = 1e300\n"))],
     "loop.duration_s", "expected a number > 0 and <= 86400"),
    ("duration-ticks",
     lambda d: [*RUN, "--config", str(_write(
         d / "c.toml", "[loop]\nperiod_s = 0.001\nduration_s = 80000\n"
         "[design]\nperiod_s = 0.001\n"))],
     "loop.duration_s", "4320000 ticks"),
    ("--duration-1e9", lambda d: [*RUN, "--duration", "1e9"], "--duration",
     "expected a number of seconds > 0 and <= 86400"),
    ("--duration-inf", lambda d: [*RUN, "--duration", "inf"], "--duration", "got inf"),
    ("binary-bank",
     lambda d: [*RUN, "--bank", str(_write(d / "b.json", BINARY))], "b.json", "not UTF-8 text"),
    ("nested-bank-array",
     lambda d: [*RUN, "--bank", str(_write(d / "b.json", "[" * 100000))],
     "b.json", "nested too deeply"),
    ("nested-bank-object",
     lambda d: [*RUN, "--bank", str(_write(d / "b.json", '{"a":' * 100000))],
     "b.json", "nested too deeply"),
    ("binary-profile",
     lambda d: [*RUN, "--profile", str(_write(d / "p.csv", BINARY))], "p.csv", "not UTF-8 text"),
    ("inject-timeout-inf", lambda d: ["inject", "status", "--timeout", "inf"], "--timeout",
     "expected a number of seconds > 0 and <= 3600"),
    ("inject-timeout-nan", lambda d: ["inject", "status", "--timeout", "nan"], "--timeout",
     "expected a number of seconds > 0"),
    ("disk-full-at-start", lambda d: [*RUN, "--duration", "1", "--record", "/dev/full"],
     "--record /dev/full", "No space left on device"),
    ("soft-limit-90",
     lambda d: [*RUN, "--config", str(_write(d / "c.toml",
                                             "[safety]\npitch_soft_limit_deg = 90\n"))],
     "safety.pitch_soft_limit_deg", "expected a number > 0 and < 60"),
    ("disturb-1e6",
     lambda d: [*RUN[:-2], "--disturb", "1,pitch_torque,1e6,0.5"], "--disturb",
     "expected a number in [-5, 5]"),
    ("profile-yaw-1e9",
     lambda d: [*RUN, "--profile", str(_write(d / "p.csv", "t_s,theta_deg,psi_deg\n0,0,1e9\n"))],
     "p.csv", "psi_deg"),
]


@pytest.mark.parametrize(("argv", "name", "expected"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_naming_it_and_exit_2(
    argv: Callable[[Path], list[str]], name: str, expected: str, tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = argv(tmp_path)
    rc = main(args)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"aero-rt {args[0]}: error: "), err
    assert name in lines[0] and expected in lines[0], err
    assert "Traceback" not in err
