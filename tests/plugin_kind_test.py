"""A controller kind is one module plus one ``aero_rt.kinds`` entry point: the toy kind of
``toy_kind.py``, registered by a test-only distribution on ``PYTHONPATH`` (no edit of the
service), is designed, flown, campaigned and reported through the command line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def plugin(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment of a process that sees the toy kind's distribution."""
    site = tmp_path_factory.mktemp("site")
    shutil.copy(HERE / "toy_kind.py", site / "toy_kind.py")
    info = site / "aero_rt_toy_kind-0.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: aero-rt-toy-kind\n"
                                   "Version: 0.0\n", encoding="utf-8")
    (info / "entry_points.txt").write_text("[aero_rt.kinds]\ntoy = toy_kind\n",
                                           encoding="utf-8")
    return dict(os.environ, PYTHONPATH=str(site), XDG_CACHE_HOME=str(site / "cache"))


def _cli(env: dict[str, str], *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "aero_rt", *argv], capture_output=True,
                          text=True, env=env, timeout=240)


def test_the_toy_kind_is_unknown_without_its_distribution(tmp_path: Path) -> None:
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    done = _cli(env, "design", "--method", "toy", "--out", str(tmp_path / "toy.json"))
    assert done.returncode == 2 and "toy" in done.stderr


def test_a_registered_kind_is_designed_flown_campaigned_and_reported(
        plugin: dict[str, str], tmp_path: Path) -> None:
    bank = tmp_path / "toy.json"
    done = _cli(plugin, "design", "--method", "toy", "--out", str(bank))
    assert done.returncode == 0, done.stderr
    data = json.loads(bank.read_text(encoding="utf-8"))
    assert data["kind"] == "toy" and len(data["points"]) == 2
    assert data["points"][0]["gains"] == {"kp": [3.0, 3.0], "ki": [2.0, 2.0]}

    record = tmp_path / "run.csv"
    done = _cli(plugin, "run", "--bank", str(bank), "--lockstep", "--no-telemetry", "--quiet",
                "--duration", "4", "--record", str(record))
    assert done.returncode == 0, done.stderr
    assert len(record.read_text(encoding="utf-8").splitlines()) > 4 / 0.02  # header + ticks

    out = tmp_path / "campaign"
    done = _cli(plugin, "campaign", "--controllers", "toy", "--samples", "1", "--duration",
                "6", "--workers", "1", "--quiet", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert [ln for ln in done.stdout.splitlines() if ln.startswith("| toy |")]
    assert json.loads((out / "banks" / "toy.json").read_text(encoding="utf-8"))["kind"] == "toy"

    done = _cli(plugin, "report", "--bank", str(bank), "--duration", "6", "--json")
    assert done.returncode == 0, done.stderr
    figures = json.loads(done.stdout)
    assert figures["kind"] == "toy"
    configured = figures["variants"]["weight, u_eq measured, decoupler (configured)"]
    assert configured["axes"]["pitch"]["iae"] > 0.0
