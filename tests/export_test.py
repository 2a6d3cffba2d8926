"""``aero-rt export --mat``: a real run's record, written by scipy.io and read back by it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from aero_rt.cli import main
from aero_rt.commands.export import mat_dict
from aero_rt.runtime.events import events_path, read_events
from aero_rt.runtime.faults import FAULT_PITCH_LIMIT, FAULT_STALE, STOP_SIGNAL
from aero_rt.runtime.record import FIELD_NAMES, RECORD_DTYPE, SCHEMA_VERSION
from aero_rt.runtime.recorder import read_record


@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("export") / "run.csv"
    assert main(["run", "--lockstep", "--duration", "3", "--record", str(path), "--quiet",
                 "--no-telemetry", "--disturb", "1,pitch_torque,0.5,0.2",
                 "--disturb", "2,pitch_kick,1.5,0"]) == 0
    return path


def test_mat_file_reads_back_equal(record: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.mat"
    assert main(["export", str(record), "--mat", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"-> {out}" in said and "2 events from run.events.csv" in said
    rec = read_record(record)
    mat = scipy.io.loadmat(out, squeeze_me=False)
    for name in FIELD_NAMES:
        assert mat[name].shape == (len(rec), 1)  # MATLAB column vectors
        np.testing.assert_array_equal(mat[name][:, 0], rec[name])
    assert int(mat["schema_version"][0, 0]) == SCHEMA_VERSION
    units = mat["units"][0, 0]
    assert str(units["v_pitch"][0]) == "V" and str(units["theta"][0]) == "rad"
    # the event log beside the record, as a struct of columns
    events = read_events(events_path(record))
    assert [e["kind"] for e in events] == ["pitch_torque", "pitch_kick"]
    ev = mat["events"][0, 0]
    assert [str(k[0]) for k in ev["kind"][:, 0]] == ["pitch_torque", "pitch_kick"]
    assert [str(k[0]) for k in ev["source"][:, 0]] == ["schedule", "schedule"]
    for name in ("tick", "t_s", "amplitude", "duration_s"):
        np.testing.assert_array_equal(ev[name][:, 0], [e[name] for e in events])


def test_default_output_name_and_bad_inputs(record: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(record), "--mat"]) == 0
    assert record.with_suffix(".mat").is_file()
    capsys.readouterr()
    assert main(["export", str(tmp_path / "none.csv"), "--mat"]) == 2
    assert "none.csv: not found; expected a CSV" in capsys.readouterr().err
    assert main(["export", str(record), "--mat", "--out", str(tmp_path / "x.txt")]) == 2
    assert "expected a file name ending in .mat" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["export", str(bad), "--mat"]) == 2
    assert "expected the header" in capsys.readouterr().err


def test_each_rows_faults_are_named_beside_the_bits(tmp_path: Path) -> None:
    """``fault`` keeps the bits; ``fault_names`` holds each row's faults by name, as the
    CSV writes them (``|``-joined, empty for none)."""
    rec = np.zeros(3, dtype=RECORD_DTYPE)
    rec["fault"] = [0, FAULT_STALE, FAULT_PITCH_LIMIT | STOP_SIGNAL]
    out = tmp_path / "f.mat"
    scipy.io.savemat(out, mat_dict(rec), format="5", oned_as="column")
    mat = scipy.io.loadmat(out, squeeze_me=False)
    np.testing.assert_array_equal(mat["fault"][:, 0], rec["fault"])
    names = [str(c[0]) if c.size else "" for c in mat["fault_names"][:, 0]]
    assert names == ["", "FAULT_STALE", "FAULT_PITCH_LIMIT|STOP_SIGNAL"]
