"""The CSV files a run or a Palette training writes as it goes (``eval.csv``, ``curriculum.csv``,
``train_log.csv``): rows appended, each file closed after each write so that a person can open it
while the run goes on, and the rows written after a checkpoint dropped when the run resumes from it.

Every row starts with the step it was written at. Rows are written by :mod:`csv` (line ends
``"\\r\\n"``), and a resume keeps the line ends of the rows it keeps, so a resumed file is byte for
byte the file an uninterrupted run writes.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

from pidcrl.checkpoint import atomic_write_bytes

__all__ = ["append_rows", "truncate_rows_after"]


def append_rows(path: str | Path, rows: Iterable[Sequence], *, mode: str = "a") -> None:
    """Appends rows to a CSV file (``mode="w"`` starts it, with its header as the first row)."""
    with Path(path).open(mode, newline="") as f:
        csv.writer(f).writerows(rows)


def truncate_rows_after(path: str | Path, step: int) -> None:
    """Drops the rows of ``path`` whose first field (the step) is past ``step``; the header and
    every kept row stay as they were, line ends included. A missing file is left alone."""
    path = Path(path)
    if not path.is_file():
        return
    lines = path.read_bytes().splitlines(keepends=True)
    kept = [ln for ln in lines if not ln[:1].isdigit() or int(ln.split(b",", 1)[0]) <= step]
    if len(kept) != len(lines):  # replaced whole, so a reader (pidcrl keep) never sees it half written
        atomic_write_bytes(path, b"".join(kept))
