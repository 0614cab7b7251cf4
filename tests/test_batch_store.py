"""The batch store's own guarantees, each checked directly (mutants that survived in
``BatchStore``): read-only means read-only, foreign and corrupt files are refused word for word
and left unchanged, a new store makes its folders, rows without a scenario row decode."""

from __future__ import annotations

import os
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


def test_an_empty_database_and_one_of_several_tables_are_refused_saying_what_they_hold(
        tmp_path: Path) -> None:
    empty = tmp_path / "empty.sqlite"
    with sqlite3.connect(empty) as c:
        c.execute("CREATE TABLE t (x)")
        c.execute("DROP TABLE t")
    c.close()
    with pytest.raises(BatchError) as e:  # read-only: an empty database is no store (yet)
        BatchStore(empty, read_only=True)
    assert str(e.value) == (f"{empty}: not a batch store of npd-mpc (no 'meta' table); {ADVICE}, "
                            "or move this file away")
    several = tmp_path / "several.sqlite"
    with sqlite3.connect(several) as c:
        c.execute("CREATE TABLE zebra (x)")
        c.execute("CREATE TABLE apple (x)")
    c.close()
    with pytest.raises(BatchError) as e:
        BatchStore(several)
    assert "(no 'meta' table; it holds apple, zebra)" in str(e.value)


def _cfg(tmp_path: Path, **kw):
    from npd_mpc.batch import BatchConfig

    args = {"families": ("corridor",), "count": 2, "seed": 3, "strategies": ("auto",),
            "out": tmp_path, "workers": 2, "time_limit": 60.0, **kw}
    return BatchConfig(**args)


def test_each_invocation_is_recorded_with_its_part_arguments_and_times(
        tmp_path: Path, monkeypatch) -> None:
    """begin_invocation / end_invocation: the meta table keeps every invocation (id, the part
    it belongs to, its arguments, whether it extends the batch, its options, start and finish
    times, runs stored), the current one as "batch", and when the store was made (at the first
    invocation, kept after) and finished. A clock that ticks one second per reading."""
    import itertools
    import platform
    from datetime import datetime, timedelta, timezone

    import npd_mpc.batch as batch_module

    ticks = itertools.count()
    t0 = datetime(2026, 1, 1, tzinfo=timezone.utc)
    monkeypatch.setattr(batch_module, "_now",
                        lambda: (t0 + timedelta(seconds=next(ticks))).isoformat())

    path = tmp_path / "batch.sqlite"
    first, again = _cfg(tmp_path), _cfg(tmp_path, retry_failed=True, workers=1)
    more = _cfg(tmp_path, strategies=("auto", "offset"), extend=True, scheduler="tcp://h:8786")
    with BatchStore(path) as st:
        assert st.begin_invocation(first) == 1
        st.end_invocation(1, ran=2)
        assert st.begin_invocation(again) == 2  # a resume: same arguments, same part
        st.end_invocation(2, ran=0)
        assert st.begin_invocation(more) == 3  # another part of the same batch
        invs = st.invocations()
        batch, created = st.get_meta("batch"), st.get_meta("created")
        versions, machine = st.get_meta("versions"), st.get_meta("machine")
        st.end_invocation(3, ran=2)
        finished = st.get_meta("finished")
        after, batch_after = st.invocations(), st.get_meta("batch")
        # the extension resumed with the same arguments: part 3 again, and no new extension
        assert st.begin_invocation(more) == 4
        resumed = st.invocations()[3]
    assert (resumed["part"], resumed["extend"]) == (3, False)
    started = [datetime.fromisoformat(inv.pop("started")) for inv in invs]
    assert started[0] < started[1] < started[2]
    assert [{k: v for k, v in i.items() if k not in ("finished",)} for i in invs] == [
        {"id": 1, "part": 1, "args": first.identity(), "extend": False, "retry_failed": False,
         "workers": 2, "scheduler": None, "ran": 2},
        {"id": 2, "part": 1, "args": first.identity(), "extend": False, "retry_failed": True,
         "workers": 1, "scheduler": None, "ran": 0},
        {"id": 3, "part": 3, "args": more.identity(), "extend": True, "retry_failed": False,
         "workers": 2, "scheduler": "tcp://h:8786"},
    ]
    assert batch["id"] == 3 and batch["args"] == more.identity() and batch["extend"] is True
    assert datetime.fromisoformat(created) == started[0]  # made at the first invocation only
    assert invs[0]["finished"] < finished and datetime.fromisoformat(finished) > started[2]
    assert after[2]["ran"] == 2 and after[2]["finished"] == finished
    assert batch_after == after[2]
    assert "numpy" in versions
    assert machine == {"processor": platform.processor() or platform.machine(),
                       "cpu_count": os.cpu_count(), "system": platform.system()}


def test_invocations_of_an_older_store_get_their_parts_from_their_arguments(
        tmp_path: Path) -> None:
    """A store written before invocations had a ``part``: the part is the id of the first
    invocation with the same arguments."""
    a, b = {"seed": 1}, {"seed": 2}
    with BatchStore(tmp_path / "batch.sqlite") as st:
        st.set_meta("invocations", [{"args": a}, {"args": b}, {"args": a}, {"args": b}])
        assert [(i["id"], i["part"]) for i in st.invocations()] == [(1, 1), (2, 2), (3, 1), (4, 2)]


def test_a_resume_with_other_arguments_names_the_folder(tmp_path: Path) -> None:
    with BatchStore(tmp_path / "batch.sqlite") as st:
        st.begin_invocation(_cfg(tmp_path))
        with pytest.raises(BatchError) as e:
            st.begin_invocation(_cfg(tmp_path, seed=4))
    assert str(e.value).startswith(f"{tmp_path} holds another batch: --seed 3 (stored) vs 4 (now)")


def test_scenarios_are_stored_once_and_a_changed_one_is_refused(tmp_path: Path) -> None:
    """add_scenarios stores each scenario's data as sorted JSON, once; the same scenario again
    (its keys in any order) is no change, a scenario after a known one is still stored, and a
    scenario whose data changed under the same id is refused word for word."""
    import dataclasses
    import json

    from npd_mpc.families import generate

    a, b = generate("corridor", 0, 0), generate("corridor", 0, 1)
    path = tmp_path / "batch.sqlite"
    with BatchStore(path) as st:
        st.add_scenarios([a])
        shuffled = dataclasses.replace(a, data=dict(reversed(list(a.data.items()))))
        st.add_scenarios([shuffled, b])
        stored = dict(st.conn.execute("SELECT scenario_id, scenario FROM scenarios"))
        changed = dataclasses.replace(b, data={**b.data, "duration": b.data["duration"] + 1.0})
        with pytest.raises(BatchError) as e:
            st.add_scenarios([changed])
    assert stored == {a.scenario_id: json.dumps(a.data, sort_keys=True),
                      b.scenario_id: json.dumps(b.data, sort_keys=True)}
    assert str(e.value) == (f"{path}: scenario {b.scenario_id} differs from the one stored by the "
                            "earlier batch (the generator changed); use a new --out folder")


def test_to_dataframe_is_one_row_per_run(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    with BatchStore(tmp_path / "batch.sqlite") as st:
        for i in range(3):
            st.record({"scenario_id": f"s-{i}", "strategy": "auto", "family": "f", "outcome": "ok"})
        df = st.to_dataframe()
    assert sorted(df["scenario_id"]) == ["s-0", "s-1", "s-2"] and len(df) == 3
