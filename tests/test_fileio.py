"""companion.fileio: the background-written append log and the atomic text file."""

from __future__ import annotations

import os

import pytest

from companion.fileio import AppendLog, write_text_atomic
from companion.flightlog import CsvRows, read_csv_rows


@pytest.mark.parametrize("background", [True, False])
def test_append_log_writes_every_chunk_in_order(tmp_path, background):
    log = AppendLog(tmp_path / "a.bin", background=background)
    expected = b""
    for i in range(2000):
        part = f"{i},".encode() * (1 + i % 7)
        log.write(part)
        expected += part
        if i % 3 == 0:
            log.flush()
    log.close()
    assert (tmp_path / "a.bin").read_bytes() == expected
    log.close()  # a second close is harmless


def test_append_log_reports_a_write_error(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    log = AppendLog("/dev/full")
    log.write(b"x" * 100)
    log.flush()
    with pytest.raises(OSError):  # ENOSPC, from the writer thread, to the owner
        log.close()


def test_csv_rows_are_whole_and_readable_while_open(tmp_path):
    path = tmp_path / "rows.csv"
    rows = CsvRows(path, ("t_s", "x_m"), comment="test")
    # the header is there as soon as the log exists (the rows follow from the thread)
    assert path.read_text() == "# test\nt_s,x_m\n"
    for i in range(500):
        rows.write((i * 0.004, float(i)))
    rows.close()
    comments, cols, data = read_csv_rows(path, ("t_s", "x_m"))
    assert comments == ["test"] and cols == ("t_s", "x_m")
    assert data.shape == (500, 2) and data[-1, 1] == 499.0


def test_write_text_atomic_replaces_whole(tmp_path):
    p = tmp_path / "m.json"
    write_text_atomic(p, "{}")
    write_text_atomic(p, '{"a": 1}')
    assert p.read_text() == '{"a": 1}'
    assert [f.name for f in tmp_path.iterdir()] == ["m.json"]
