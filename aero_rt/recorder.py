"""The CSV tick record: header = :data:`aero_rt.record.FIELD_NAMES`, one row per tick.

The loop hands the recorder slices of its preallocated record buffer from its slack time
(about once a second) and the remainder on every exit path, including a trip or an
exception, so the file holds every tick up to the end of the run. Each write is flushed
to the operating system, so a later crash of the process loses at most the unwritten
second, never a row already written. Angles in rad, volts in V, times as in
:mod:`aero_rt.record`.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from types import TracebackType
from typing import TextIO

import numpy as np

from aero_rt.errors import AeroRtError
from aero_rt.record import FIELD_NAMES, RECORD_DTYPE

__all__ = ["CsvRecorder", "RecordError", "read_record"]


class RecordError(AeroRtError):
    """A record file that cannot be written or read back."""


def _row_format() -> str:
    parts = []
    for name in FIELD_NAMES:
        kind = RECORD_DTYPE[name].kind
        parts.append("%d" if kind in "iu" else "%.10g")
    return ",".join(parts) + "\n"


class CsvRecorder:
    """Write tick records to ``path`` (created or truncated; the header first).

    Parameters
    ----------
    path : str or Path
        Output CSV file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._f: TextIO = open(self.path, "w", encoding="utf-8", newline="")  # noqa: SIM115
        except OSError as exc:
            raise RecordError(f"--record {self.path}: cannot be written ({exc.strerror})") from None
        self._fmt = _row_format()
        self.rows = 0
        self._f.write(",".join(FIELD_NAMES) + "\n")
        self._f.flush()

    def write_rows(self, rows: np.ndarray) -> None:
        """Append rows of :data:`~aero_rt.record.RECORD_DTYPE` and flush them to the OS."""
        if len(rows) == 0:
            return
        fmt = self._fmt
        self._f.write("".join(fmt % r for r in rows.tolist()))
        self._f.flush()
        self.rows += len(rows)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> CsvRecorder:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def read_record(path: str | Path) -> np.ndarray:
    """Read a CSV record back into a :data:`~aero_rt.record.RECORD_DTYPE` array.

    Refuses, with one line, a file whose header is not :data:`FIELD_NAMES`.
    """
    p = Path(path)
    try:
        with open(p, encoding="utf-8", newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None or tuple(header) != FIELD_NAMES:
                raise RecordError(
                    f"record {p}: expected the header {','.join(FIELD_NAMES)}, got "
                    f"{','.join(header or [])!r}"
                )
            rows = [tuple(r) for r in reader if r]
    except OSError as exc:
        raise RecordError(f"record {p}: cannot be read ({exc.strerror})") from None
    out = np.zeros(len(rows), dtype=RECORD_DTYPE)
    for j, name in enumerate(FIELD_NAMES):
        col = [r[j] for r in rows]
        if RECORD_DTYPE[name].kind in "iu":
            out[name] = [int(v) for v in col]
        else:
            out[name] = [float(v) if v.lower() != "nan" else math.nan for v in col]
    return out
