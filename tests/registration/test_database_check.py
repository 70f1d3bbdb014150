"""The COLMAP database check: a full SQLite quick_check once, then only while the file is unchanged a query."""

from __future__ import annotations

import sqlite3
import time

import pytest

from ptl_core.registration import database
from ptl_core.registration.database import DatabaseError, check_database, record_database_checked


def make_db(path, rows: int = 4000) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT UNIQUE)")
    con.execute("CREATE TABLE blobs (id INTEGER PRIMARY KEY, data BLOB)")
    con.executemany("INSERT INTO images VALUES (?, ?)", [(i, f"{i}.jpg") for i in range(rows)])
    con.executemany("INSERT INTO blobs VALUES (?, ?)", [(i, bytes(200)) for i in range(rows)])
    con.commit()
    con.close()


@pytest.fixture
def statements(monkeypatch):
    """Every SQL statement check_database runs."""
    seen: list[str] = []
    connect = sqlite3.connect

    def traced(*args, **kw):
        con = connect(*args, **kw)
        con.set_trace_callback(seen.append)
        return con

    monkeypatch.setattr(database.sqlite3, "connect", traced)
    return seen


def test_an_unchanged_database_is_not_read_through_again(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    assert any("quick_check" in s for s in statements)  # first sight: the full check, then recorded
    assert (tmp_path / ".colmap.db.checked").exists()
    statements.clear()
    check_database(db)
    assert statements and not any("quick_check" in s for s in statements)


def test_a_database_changed_since_the_check_is_checked_in_full_and_a_damaged_one_refused(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    time.sleep(0.02)  # a later mtime for the write below
    data = bytearray(db.read_bytes())
    page = 4096
    assert len(data) > 40 * page
    # garbage over pages of the blobs table, same size: the images query alone still answers
    data[20 * page:30 * page] = b"\xa5" * (10 * page)
    db.write_bytes(bytes(data))
    statements.clear()
    with pytest.raises(DatabaseError, match="corrupt"):
        check_database(db)
    assert any("quick_check" in s for s in statements)


def test_the_last_writer_records_the_file_it_left(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    con = sqlite3.connect(db)  # this program's own transaction (matching writes the database like this)
    con.execute("INSERT INTO images VALUES (999999, 'new.jpg')")
    con.commit()
    con.close()
    record_database_checked(db)
    statements.clear()
    check_database(db)
    assert not any("quick_check" in s for s in statements)
    db.with_name(".colmap.db.checked").write_text("not json")  # a damaged record counts as none
    statements.clear()
    check_database(db)
    assert any("quick_check" in s for s in statements)
