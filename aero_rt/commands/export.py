"""``aero-rt export RECORD.csv --mat``: a tick record as a MATLAB file (format 5).

One column vector per record field (:data:`aero_rt.runtime.record.FIELDS`, SI units; ``fault``
the bits), ``fault_names`` (a cell array: each row's faults by name, ``|``-joined, as in the
CSV), ``units``, ``descriptions``, ``schema_version``, and, when ``RECORD.events.csv`` is beside
it, ``events``: a struct of columns (:data:`aero_rt.runtime.events.EVENT_FIELDS`; ``kind``
and ``source`` as cell arrays). In MATLAB: ``r = load('run.mat'); plot(r.t_s, r.theta)``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["HELP", "add_arguments", "events_dict", "mat_dict", "run"]

HELP = "export a tick record (CSV from `aero-rt run --record`) to a MATLAB .mat file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("record", metavar="RECORD.csv", help="tick record written by --record")
    p.add_argument("--mat", action="store_true", required=True,
                   help="write a MATLAB .mat file (format 5, scipy.io)")
    p.add_argument("--out", metavar="FILE.mat",
                   help="output file (default: the record's name with .mat, beside it)")


def mat_dict(records: object) -> dict[str, object]:
    """The variables of the .mat file for a record array (see the module docstring)."""
    import numpy as np

    from aero_rt.runtime.faults import fault_names
    from aero_rt.runtime.record import FIELDS, SCHEMA_VERSION

    rec = np.asarray(records)
    out: dict[str, object] = {name: rec[name].astype(float if dt.startswith("f") else np.int64)
                                    .reshape(-1, 1) for name, dt, _, _ in FIELDS}
    names: dict[int, str] = {}
    out["fault_names"] = np.array([names.setdefault(b, fault_names(b)) for b in
                                   rec["fault"].astype(int).tolist()],
                                  dtype=object).reshape(-1, 1)  # a cell array
    out["units"] = {name: unit for name, _, unit, _ in FIELDS}
    out["descriptions"] = {name: doc for name, _, _, doc in FIELDS}
    out["schema_version"] = SCHEMA_VERSION
    return out


def events_dict(events: list[dict[str, object]]) -> dict[str, object]:
    """The ``events`` struct of the .mat file: one column per event column."""
    import numpy as np

    from aero_rt.runtime.events import EVENT_FIELDS

    out: dict[str, object] = {}
    for name, dt, _, _ in EVENT_FIELDS:
        col = [e[name] for e in events]
        if name in ("kind", "source"):
            out[name] = np.array(col, dtype=object).reshape(-1, 1)  # a cell array
        else:
            out[name] = np.array(col, dtype=np.int64 if dt.startswith("i") else float
                                 ).reshape(-1, 1)
    return out


def run(args: argparse.Namespace) -> int:
    import scipy.io

    from aero_rt.commands.options import make_runs_parent
    from aero_rt.runtime.arguments import check_writable
    from aero_rt.runtime.errors import AeroRtError
    from aero_rt.runtime.recorder import read_record

    src = Path(args.record)
    if not src.is_file():
        raise AeroRtError(f"record {src}: not found; expected a CSV from `aero-rt run --record`")
    records = read_record(src)
    out = Path(args.out) if args.out else src.with_suffix(".mat")
    if out.suffix != ".mat":
        raise AeroRtError(f"--out {out}: expected a file name ending in .mat")
    make_runs_parent(out)
    check_writable(out, "--out")
    variables = mat_dict(records)
    from aero_rt.runtime.events import events_path, read_events

    log = events_path(src)
    events = read_events(log) if log.is_file() else None
    if events is not None:
        variables["events"] = events_dict(events)
    try:
        scipy.io.savemat(out, variables, format="5", do_compression=True, oned_as="column")
    except OSError as exc:
        raise AeroRtError(f"--out {out}: cannot be written ({exc.strerror})") from None
    from aero_rt.runtime.record import FIELD_NAMES

    n_fields = len(FIELD_NAMES)
    with_events = f", {len(events)} events from {log.name}" if events is not None else ""
    print(f"export: {len(records)} ticks, {n_fields} fields{with_events} -> {out}")
    return 0
