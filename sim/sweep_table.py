"""The sweep's results table: one CSV row per run, appended as each run finishes.

Columns: ``sweep_hash`` (:func:`sim.sweep_spec.file_hash` of the sweep and scenario
files), ``sweep`` (its name), ``point`` (index in the sweep), one column per axis, then
:data:`~sim.sweep_worker.PUSH_COLUMNS`, :data:`~sim.sweep_worker.METRIC_COLUMNS` and
:data:`~sim.sweep_worker.RUN_COLUMNS`. An empty cell is none; the text columns
(:data:`TEXT_COLUMNS`) hold their text; every other cell is JSON (numbers, ``true``/``false``,
lists and objects JSON-encoded; a string parameter such as ``phase`` is its text), so a cell
reads back as the value it was.

A table that exists is appended to when its header is the same; the points it already
holds for the same ``sweep_hash`` are done (an interrupted sweep resumes), rows of another
hash are kept as they are.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, TextIO

from sim.sweep_spec import SweepError
from sim.sweep_worker import METRIC_COLUMNS, PUSH_COLUMNS, RUN_COLUMNS


def columns(axes: Iterable[str]) -> tuple[str, ...]:
    """The table's header for a sweep with these axes."""
    return ("sweep_hash", "sweep", "point", *axes, *PUSH_COLUMNS, *METRIC_COLUMNS, *RUN_COLUMNS)


#: Columns whose cells are text as it is (never JSON-decoded).
TEXT_COLUMNS = frozenset({"sweep_hash", "sweep", "host", "error", "refused"})


def encode(value: Any) -> str:
    """A cell: ``""`` for ``None``, a string as it is, anything else as JSON."""
    if value is None:
        return ""
    return value if isinstance(value, str) else json.dumps(value, allow_nan=True)


def decode(cell: str, column: str = "") -> Any:
    """A cell's value: ``None`` when empty, text for :data:`TEXT_COLUMNS` or text that is not JSON."""
    if cell == "":
        return None
    if column in TEXT_COLUMNS:
        return cell
    try:
        return json.loads(cell)
    except ValueError:
        return cell


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Every row of a table, decoded (``[]`` when the file does not exist)."""
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as f:
        return [{k: decode(v, k) for k, v in row.items()} for row in csv.DictReader(f)]


class Table:
    """An open results table (:meth:`append` one row at a time, flushed); use as a context manager."""

    def __init__(self, path: Path, header: Sequence[str], sweep_hash: str) -> None:
        self.path = path
        self.header = tuple(header)
        self.sweep_hash = sweep_hash
        self.done: dict[int, dict[str, Any]] = {}
        exists = path.exists() and path.stat().st_size > 0
        if exists:
            with path.open(newline="", encoding="utf-8") as f:
                found = tuple(next(csv.reader(f), ()))
            if found != self.header:
                raise SweepError(
                    f"{path}: its columns {list(found)} are not this sweep's {list(self.header)}; "
                    "give another --out directory (or remove the table)"
                )
            for row in read_rows(path):
                if row["sweep_hash"] == sweep_hash:
                    self.done[int(row["point"])] = row
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: TextIO = path.open("a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file)
        if not exists:
            self._writer.writerow(self.header)
            self._file.flush()

    def append(self, row: dict[str, Any]) -> None:
        """Write one run's row (missing columns are ``null``) and flush it to the file."""
        full = {"sweep_hash": self.sweep_hash, **row}
        self._writer.writerow([encode(full.get(c)) for c in self.header])
        self._file.flush()
        self.done[int(row["point"])] = {c: full.get(c) for c in self.header}

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> Table:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
