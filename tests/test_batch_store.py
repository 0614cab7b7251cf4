"""The batch store's own guarantees, each checked directly (mutants that survived in
``BatchStore``): read-only means read-only, foreign and corrupt files are refused word for word
and left unchanged, a new store makes its folders, rows without a scenario row decode."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from npd_mpc.batch import BatchStore
from npd_mpc.errors import BatchError

ADVICE = "give the --out folder of an `npd-mpc batch` run"


def _store(path: Path) -> None:
    with BatchStore(path) as st:
        st.record({"scenario_id": "s-0", "strategy": "auto", "family": "f", "outcome": "ok"})


def test_a_new_store_makes_its_folders_and_a_read_only_one_only_reads(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "batch.sqlite"
    _store(path)  # the folders a/b are made
    with BatchStore(path, read_only=True) as ro:
        assert ro.read_only is True
        assert ro.count() == 1 and [r["scenario_id"] for r in ro.rows()] == ["s-0"]
        assert ro.rows()[0]["params"] == {}  # no scenario row: empty parameters
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            ro.conn.execute("INSERT INTO meta VALUES ('k', 'v')")


def test_read_only_without_a_store_is_one_line_and_creates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "none" / "batch.sqlite"
    with pytest.raises(BatchError) as e:
        BatchStore(path, read_only=True)
    assert str(e.value) == f"{path}: no batch store here; {ADVICE}"
    assert not path.parent.exists()


def test_foreign_and_corrupt_files_are_refused_word_for_word_and_unchanged(
        tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.sqlite"
    with sqlite3.connect(foreign) as c:
        c.execute("CREATE TABLE photos (id INTEGER)")
    c.close()
    corrupt = tmp_path / "corrupt.sqlite"
    corrupt.write_bytes(b"not a database, " * 512)
    before = {p: p.read_bytes() for p in (foreign, corrupt)}
    for read_only in (True, False):
        with pytest.raises(BatchError) as e:
            BatchStore(foreign, read_only=read_only)
        assert str(e.value) == (f"{foreign}: not a batch store of npd-mpc (no 'meta' table; it "
                                f"holds photos); {ADVICE}, or move this file away")
        with pytest.raises(BatchError) as e:
            BatchStore(corrupt, read_only=read_only)
        assert str(e.value) == (f"{corrupt}: not a batch store (file is not a database); "
                                f"{ADVICE}, or move this file away")
    assert {p: p.read_bytes() for p in before} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corrupt.sqlite", "foreign.sqlite"]
