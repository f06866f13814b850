"""The telemetry writer both runtimes share: header first, every row on disk once written."""

from __future__ import annotations

from mjxlab_deploy.telemetry import TelemetryWriter, read_rows


def test_rows_are_on_disk_before_close_and_cells_are_normalised(tmp_path):
    path = tmp_path / "run" / "t.csv"
    writer = TelemetryWriter(path, ("cycle", "ms", "note"))
    assert path.read_bytes() == b"cycle,ms,note\r\n"
    writer.write({"cycle": 0, "ms": 1.23456, "note": "x", "not_a_column": 9})
    writer.write({"cycle": 1, "note": None})
    assert read_rows(path) == [{"cycle": "0", "ms": "1.235", "note": "x"}, {"cycle": "1", "ms": "", "note": ""}]
    assert writer.rows == 2
    writer.close()
