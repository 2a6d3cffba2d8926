"""The results table of docs/results.md is the comparison benchmark's table (its format, its rows);
the numbers drift with the code and are not asserted here."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"


def _benchmark() -> Any:
    """``benchmarks/comparison.py`` (the benchmarks are a folder of the repository, not an
    installed package)."""
    name = "benchmarks.comparison"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "comparison.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


bench = _benchmark()
CAMPAIGN_COLUMNS = bench.CAMPAIGN_COLUMNS
COLUMNS = bench.COLUMNS
TABLE_BEGIN = bench.TABLE_BEGIN
TABLE_END = bench.TABLE_END
ROWS = bench.ROWS
Row = bench.Row
format_markdown = bench.format_markdown


def _cells(line: str) -> list[str]:
    assert line.startswith("|") and line.endswith("|"), line
    return [c.strip() for c in line[1:-1].split("|")]


def _rows(campaign: bool) -> list[Any]:
    extra = {"pitch_median": 2.3, "yaw_median": 2.0, "pitch_p95": 4.0, "yaw_p95": 2.4,
             "clean_pct": 100.0, "samples": 200} if campaign else {}
    return [Row(label, config, kind, (2.25, 1.9), (12.0, 3.0), 0.8,
                0.377 if kind == "dnrc" else None, True, dict(extra))
            for label, config, kind in ROWS]


def test_markdown_has_one_row_per_controller_and_the_campaign_only_when_flown() -> None:
    for campaign in (False, True):
        lines = format_markdown(_rows(campaign)).splitlines()
        cols = COLUMNS + (CAMPAIGN_COLUMNS if campaign else ())
        assert _cells(lines[0]) == list(cols)
        assert len(lines) == 2 + len(ROWS)
        for line, (label, config, _) in zip(lines[2:], ROWS, strict=True):
            cells = _cells(line)
            assert len(cells) == len(cols)
            assert cells[0] == label and cells[1] == f"`{config}`"
    first = _cells(format_markdown(_rows(True)).splitlines()[2])
    assert first[2] == f"{math.degrees(2.25):.1f}" and first[6] == "0.377"


def test_results_table_is_the_benchmarks_format() -> None:
    text = RESULTS.read_text(encoding="utf-8").splitlines()
    assert text.count(TABLE_BEGIN) == 1 and text.count(TABLE_END) == 1
    body = [ln for ln in text[text.index(TABLE_BEGIN) + 1:text.index(TABLE_END)] if ln]
    assert _cells(body[0]) == list(COLUMNS + CAMPAIGN_COLUMNS)
    assert set(body[1].strip("|").split("|")) == {"---"}
    rows = body[2:]
    assert len(rows) == len(ROWS)
    for line, (label, config, _) in zip(rows, ROWS, strict=True):
        cells = _cells(line)
        assert len(cells) == len(COLUMNS) + len(CAMPAIGN_COLUMNS)
        assert cells[0] == label and cells[1] == f"`{config}`"
