"""The per-cycle telemetry CSV of every runtime (EyeBot, arm): one writer, each its own columns.

A header row, then one row per control cycle, flushed as it is written, so a crash, Ctrl-C or
SIGTERM leaves every finished row on disk. Floats are written with 3 decimals; a runtime that
wants other precision passes the value already formatted. A column a row lacks is left empty,
and keys that are not columns are left out: telemetry never stops a control loop. The columns
of each format: ``eyebot/telemetry.py``, ``arm/telemetry.py``.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import IO, Mapping, Sequence


class TelemetryWriter:
    """Writes ``columns`` as the header, then one flushed row per ``write``."""

    def __init__(self, path: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] = open(self.path, "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.columns)
        self._writer.writeheader()
        self._file.flush()
        self.rows = 0

    def write(self, row: Mapping[str, object]) -> None:
        self._writer.writerow({k: _cell(row.get(k, "")) for k in self.columns})
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "TelemetryWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cell(value: object) -> object:
    return f"{value:.3f}" if isinstance(value, float) else value


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a telemetry CSV, as strings keyed by column."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
