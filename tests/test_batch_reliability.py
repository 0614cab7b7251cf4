"""The batch's guarantees under attack, with real processes: no orphaned workers after kill -9, one
batch per folder (an OS lock that dies with its holder), a resume is the same batch (--extend to
add to it), a run stuck in a C call is stopped and recorded, read-only and full disks, and a
report that never writes into a foreign SQLite file.

Run functions are stand-ins (module-level, so spawned workers import them by name); the real CLI
entry point runs in subprocesses with ``npd_mpc.batch.default_run`` pointed at one of them.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from test_batch import standin_run

from npd_mpc.batch import (
    DB_NAME,
    LOCK_NAME,
    BatchConfig,
    BatchLock,
    BatchStore,
    run_batch,
)
from npd_mpc.cli import main
from npd_mpc.errors import BatchError

TESTS = Path(__file__).resolve().parent
LINUX = sys.platform.startswith("linux") and Path("/proc/self/stat").exists()


def c_stuck_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """``potential`` sleeps 60 s inside one C call that holds the GIL (libc ``sleep`` through
    ``ctypes.PyDLL``): neither the watchdog thread nor a Python signal handler can run; the
    other strategies return at once."""
    if strategy == "potential":
        ctypes.PyDLL(None).sleep(60)
    return standin_run(scenario, strategy)


def first_then_stuck_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """The first scenario's runs return at once; every other run sleeps 60 s in one C call that
    holds the GIL (nothing in Python can end it)."""
    if not scenario.name.endswith("-0000"):
        ctypes.PyDLL(None).sleep(60)
    return standin_run(scenario, strategy)


def nap_run(scenario: Any, strategy: str) -> dict[str, Any]:
    time.sleep(0.3)
    return standin_run(scenario, strategy)


def gated_run(scenario: Any, strategy: str) -> dict[str, Any]:
    """The first scenario's ``auto`` returns at once; every other run waits (at most 60 s) until
    the file named by ``NPD_TEST_GATE`` exists: a batch that holds its folder as long as the test
    needs."""
    gate = Path(os.environ["NPD_TEST_GATE"])
    if not (strategy == "auto" and scenario.name.endswith("-0000")):
        deadline = time.monotonic() + 60.0
        while not gate.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
    return standin_run(scenario, strategy)


_CLI = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    import npd_mpc.batch, test_batch_reliability as t
    npd_mpc.batch.default_run = getattr(t, {fn!r})
    from npd_mpc.cli import main
    sys.exit(main({argv!r}))
""")


def _cli(fn: str, argv: list[str]) -> list[str]:
    """A command line running ``npd-mpc ARGV`` with the stand-in run function ``fn``."""
    return [sys.executable, "-c", _CLI.format(tests=str(TESTS), fn=fn, argv=argv)]


def _batch_args(out: Path, *extra: str, count: int = 6, workers: int = 0) -> list[str]:
    return ["batch", "--family", "corridor,clutter", "--count", str(count), "--seed", "3",
            "--strategies", "auto,potential", "--workers", str(workers), "--out", str(out),
            "--no-progress", *extra]


def _rows(db: Path) -> int:
    try:
        con = sqlite3.connect(db, timeout=5.0)
        try:
            return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _wait_rows(proc: subprocess.Popen, db: Path, n: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while _rows(db) < n:
        assert proc.poll() is None, "the batch ended before the test could act"
        assert time.monotonic() < deadline, "the batch stored nothing in time"
        time.sleep(0.05)


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (Linux /proc)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited (its new parent may not reap it)


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)


# ------------------------------------------------------------------------------ no orphans
@pytest.mark.skipif(not LINUX, reason="reads the process tree from /proc")
def test_kill_9_of_the_batch_leaves_no_worker_alive(tmp_path: Path) -> None:
    out = tmp_path / "b"
    proc = subprocess.Popen(_cli("first_then_stuck_run", _batch_args(out, workers=2)),
                            start_new_session=True)
    try:
        _wait_rows(proc, out / DB_NAME, 2)  # the workers are up, and go on into stuck runs
        time.sleep(0.5)
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers
        os.kill(proc.pid, signal.SIGKILL)  # the batch only, not its process group
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)], "workers outlived the batch"
    finally:
        _kill_group(proc)


# ------------------------------------------------------------------------------ lock
def test_second_batch_into_a_held_folder_refuses_and_the_lock_dies_with_its_holder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "held"
    gate = tmp_path / "gate"
    monkeypatch.setenv("NPD_TEST_GATE", str(gate))  # inherited by the subprocesses
    first = subprocess.Popen(_cli("gated_run", _batch_args(out)), start_new_session=True)
    try:
        _wait_rows(first, out / DB_NAME, 1)  # it runs, and waits at the gate
        second = subprocess.run(_cli("gated_run", _batch_args(out)), capture_output=True,
                                text=True, timeout=60)
        err = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(err) == 1, second.stderr
        assert str(out) in err[0] and f"PID {first.pid}" in err[0], err
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=10)
    finally:
        _kill_group(first)
    assert (out / LOCK_NAME).exists()  # the file stays; only the OS lock counted, and it is gone
    gate.touch()
    s = run_batch(BatchConfig(families="corridor,clutter", count=6, seed=3,
                              strategies=("auto", "potential"), out=out, workers=0,
                              progress=False), gated_run)  # the same batch, resumed
    assert (s.skipped, s.ran) == (1, 11)
    with BatchStore(out / DB_NAME, read_only=True) as st:
        assert st.count() == 12 and [i["id"] for i in st.invocations()] == [1, 2]


def test_the_lock_is_checked_before_the_arguments(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "held"
    out.mkdir()
    with BatchLock(out):
        assert main(_batch_args(out, "--seed", "4")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"in use by another npd-mpc batch (PID {os.getpid()})" in err[0]
    assert not (out / DB_NAME).exists()  # refused before the store was opened


# ------------------------------------------------------------------------------ same batch
@pytest.fixture
def stored(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    kw: dict[str, Any] = dict(families="corridor,clutter", count=4, seed=3,
                              strategies=("auto", "potential"), out=tmp_path / "s", workers=0,
                              time_limit=60.0, progress=False)
    run_batch(BatchConfig(**kw), standin_run)
    return tmp_path / "s", kw


@pytest.mark.parametrize("option, value, said", [
    ("--seed", "4", "--seed 3 (stored) vs 4 (now)"),
    ("--count", "6", "--count 4 (stored) vs 6 (now)"),
    ("--strategies", "auto", "--strategies auto,potential (stored) vs auto (now)"),
    ("--time-limit", "30", "--time-limit 60 (stored) vs 30 (now)"),
    ("--family", "corridor", "--family corridor,clutter (stored) vs corridor (now)"),
    ("--duration", "2.5", "--duration (the scenarios' own) (stored) vs 2.5 (now)"),
])
def test_resume_with_other_arguments_refuses_saying_what_differs(
        stored: tuple[Path, dict[str, Any]], option: str, value: str, said: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    out, kw = stored
    args = {"--family": "corridor,clutter", "--count": "4", "--seed": "3",
            "--strategies": "auto,potential", "--time-limit": "60", option: value}
    argv = ["batch", "--out", str(out), "--workers", "0", "--no-progress"]
    for k, v in args.items():
        argv += [k, v]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0] and "--extend" in err[0], err
    with BatchStore(out / DB_NAME, read_only=True) as st:
        assert st.count() == 8 and len(st.invocations()) == 1  # nothing was added


def test_extend_adds_scenarios_and_strategies_and_is_recorded(
        stored: tuple[Path, dict[str, Any]]) -> None:
    out, kw = stored
    more = run_batch(BatchConfig(**{**kw, "count": 6, "strategies": ("auto", "offset"),
                                    "extend": True}), standin_run)
    assert (more.ran, more.skipped) == (8, 4)  # 2 new scenarios x auto + 6 x offset
    again = run_batch(BatchConfig(**kw), standin_run)  # the first part, resumed: nothing to do
    assert again.ran == 0
    with BatchStore(out / DB_NAME, read_only=True) as st:
        invs = st.invocations()
        rows = st.rows()
    assert [(i["id"], i["part"], i["extend"]) for i in invs] == [(1, 1, False), (2, 2, True),
                                                                 (3, 1, False)]
    assert invs[1]["args"]["strategies"] == ["auto", "offset"] and invs[1]["ran"] == 8
    by_inv = {r["invocation"] for r in rows if r["strategy"] == "offset"}
    assert by_inv == {2} and len(rows) == 16
    assert {r["invocation"] for r in rows if r["strategy"] == "potential"} == {1}
    with pytest.raises(BatchError, match=r"--seed 3 \(stored\) vs 5 \(now\)"):
        run_batch(BatchConfig(**{**kw, "seed": 5, "extend": True}), standin_run)


# ------------------------------------------------------------------------------ bounded runs
def test_a_run_stuck_in_a_c_call_is_killed_and_recorded_as_a_timeout(tmp_path: Path) -> None:
    t0 = time.monotonic()
    s = run_batch(BatchConfig(families="corridor", count=1, seed=0,
                              strategies=("potential", "auto"), out=tmp_path, workers=2,
                              time_limit=1.0, progress=False), c_stuck_run)
    elapsed = time.monotonic() - t0
    with BatchStore(tmp_path / DB_NAME, read_only=True) as st:
        rows = {(r["idx"], r["strategy"]): r for r in st.rows()}
    assert s.ran == 2 and len(rows) == 2
    for i in range(1):
        assert rows[(i, "auto")]["outcome"] == "ok", rows[(i, "auto")]["reason"]
        r = rows[(i, "potential")]
        assert r["outcome"] == "timeout" and "limit of 1 s" in r["reason"], r["reason"]
        assert "killed" in r["reason"]
    assert elapsed < 40.0  # not the 60 s of the stuck calls (killed at 1 s + 2 s grace)


# ------------------------------------------------------------------------------ disks
def _namespace_mount_works() -> bool:
    if not LINUX or shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c",
                            "mount -t tmpfs -o size=64k none /mnt 2>/dev/null || "
                            "mount -t tmpfs -o size=64k none /tmp"],
                           capture_output=True, timeout=30)
    return probe.returncode == 0


MOUNTS = _namespace_mount_works()
needs_mounts = pytest.mark.skipif(
    not MOUNTS, reason="needs a private mount namespace (unshare -m, as root) for a read-only or "
    "small file system")


def _in_namespace(script: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``script`` (sh) in a private mount namespace: its mounts vanish with it."""
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True,
                          timeout=timeout)


def _sh(cmd: list[str]) -> str:
    import shlex

    return " ".join(shlex.quote(c) for c in cmd)


_THREE_BATCHES = textwrap.dedent("""
    import contextlib, io, sys
    sys.path.insert(0, {tests!r})
    import npd_mpc.batch, test_batch_reliability as t
    npd_mpc.batch.default_run = t.nap_run
    from npd_mpc.cli import main
    for argv in {argvs!r}:
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            rc = main(argv)
        print(rc, err.getvalue().strip().replace("\\n", " | "))
""")


@needs_mounts
def test_read_only_folder_is_one_line_before_any_run(tmp_path: Path,
                                                     stored: tuple[Path, dict[str, Any]]) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    old, _ = stored  # an existing batch, mounted read-only, started again
    argvs = [_batch_args(ro), _batch_args(ro / "new"),
             ["batch", "--family", "corridor,clutter", "--count", "4", "--seed", "3",
              "--strategies", "auto,potential", "--time-limit", "60", "--workers", "0", "--out",
              str(old)]]
    script = _THREE_BATCHES.format(tests=str(TESTS), argvs=argvs)
    res = _in_namespace(f"mount -t tmpfs -o ro,size=64k none {ro} && "
                        f"mount --bind {old} {old} && mount -o remount,bind,ro {old} && "
                        f"exec {_sh([sys.executable, '-c', script])}")
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 3, (res.stdout, res.stderr)
    for line, target in zip(lines, (ro, ro / "new", old)):
        rc, msg = line.split(" ", 1)
        assert rc == "2" and " | " not in msg, line
        assert msg.startswith("npd-mpc: error: ") and str(target) in msg, line
        assert "Read-only file system" in msg, line
    with BatchStore(old / DB_NAME, read_only=True) as st:
        assert st.count() == 8 and len(st.invocations()) == 1


@needs_mounts
def test_full_disk_during_a_batch_is_one_line_and_keeps_the_stored_rows(tmp_path: Path) -> None:
    small = tmp_path / "small"
    small.mkdir()
    count = _sh([sys.executable, "-c", "import sqlite3, sys; print('rows', sqlite3.connect("
                 "sys.argv[1]).execute('SELECT COUNT(*) FROM runs').fetchone()[0])",
                 str(small / DB_NAME)])
    argv = ["batch", "--family", "all", "--count", "60", "--seed", "0", "--strategies",
            "auto", "--workers", "0", "--out", str(small), "--no-progress"]
    run = _sh([sys.executable, "-c", "import sys; from npd_mpc.cli import main; "
               "sys.exit(main())", "run", "thesis-offset", "--no-figures", "--out",
               str(small / "run")])
    res = _in_namespace(f"mount -t tmpfs -o size=512k none {small} && "
                        f"{_sh(_cli('nap_run_fast', argv))}; echo rc=$?; {count}; "
                        f"{run} 2>&1; echo rc=$?", timeout=180)
    lines = res.stdout.strip().splitlines()
    err = res.stderr.strip().splitlines()
    assert lines[0] == "rc=2", (res.stdout, res.stderr)
    assert len(err) == 1 and "disk is full" in err[0] and "resume" in err[0], err
    stored = int(lines[1].split()[1])
    assert 0 < stored < 60, res  # what was stored before the disk filled up is still there
    # a single run on the full disk: one line naming the file it could not write
    assert lines[2:] == [lines[2], "rc=2"] and lines[2].startswith("npd-mpc: error: "), lines
    assert "No space left on device" in lines[2] and str(small / "run") in lines[2], lines


def nap_run_fast(scenario: Any, strategy: str) -> dict[str, Any]:
    m = standin_run(scenario, strategy)
    m["padding"] = "x" * 20000  # rows big enough to fill a small disk quickly
    return m


# ------------------------------------------------------------------------------ report reads only
def test_report_on_foreign_or_corrupt_sqlite_is_one_line_and_changes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    con = sqlite3.connect(foreign / DB_NAME)
    con.execute("CREATE TABLE accounts (id INTEGER, name TEXT)")
    con.execute("INSERT INTO accounts VALUES (1, 'x')")
    con.commit()
    con.close()
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / DB_NAME).write_bytes(b"SQLite format 3\x00" + os.urandom(3000))

    def digest(d: Path) -> dict[str, str]:
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in d.iterdir()}

    for d, said in ((foreign, "not a batch store of npd-mpc"), (corrupt, "not a batch store")):
        before = digest(d)
        assert main(["report", str(d)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0] and str(d) in err[0], err
        assert digest(d) == before  # no table added, no journal left behind
        assert main(_batch_args(d)) == 2  # a batch refuses it too, and leaves it alone
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
        assert {k: v for k, v in digest(d).items() if k != LOCK_NAME} == before


_WATCHED_CHILD = textwrap.dedent("""
    import sys, time
    sys.platform = "darwin"  # no prctl: the portable parent-PID watch alone
    from pathlib import Path
    from npd_mpc.batch import watch_parent
    watch_parent({ppid}, interval=0.05)
    Path({ready!r}).touch()
    time.sleep(60)
""")
_PARENT = textwrap.dedent("""
    import subprocess, sys, time, os
    child = subprocess.Popen([sys.executable, "-c", {child!r}.format(ppid=os.getpid())])
    print(child.pid, flush=True)
    time.sleep(60)
""")


@pytest.mark.skipif(not LINUX, reason="reads the process table from /proc")
def test_the_portable_parent_watch_alone_ends_an_orphan(tmp_path: Path) -> None:
    ready = tmp_path / "ready"
    child_src = _WATCHED_CHILD.replace("{ready!r}", repr(str(ready)))
    parent = subprocess.Popen([sys.executable, "-c", _PARENT.format(child=child_src)],
                              stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60.0
        while not ready.exists():
            assert time.monotonic() < deadline and _alive(child)
            time.sleep(0.02)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 3.0
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not _alive(child)
    finally:
        _kill_group(parent)


def test_a_store_of_the_previous_version_is_resumed_and_checked(tmp_path: Path) -> None:
    """Stores made before invocation ids: the column is added, the old meta still decides."""
    kw: dict[str, Any] = dict(families="corridor", count=2, seed=1, strategies=("auto",),
                              out=tmp_path, workers=0, time_limit=60.0, progress=False)
    cfg = BatchConfig(**kw)
    con = sqlite3.connect(tmp_path / DB_NAME)
    from npd_mpc.batch import RUN_COLUMNS

    cols = ", ".join(f"{n} {t}" for n, t in RUN_COLUMNS if n != "invocation")
    con.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    con.execute("CREATE TABLE scenarios (scenario_id TEXT PRIMARY KEY, family TEXT, seed INTEGER, "
                "idx INTEGER, params TEXT, scenario TEXT)")
    con.execute(f"CREATE TABLE runs ({cols}, PRIMARY KEY (scenario_id, strategy))")
    import json

    con.execute("INSERT INTO meta VALUES ('invocations', ?)",
                (json.dumps([{"args": cfg.identity(), "workers": 0, "scheduler": None,
                              "started": "2024-01-01T00:00:00+00:00"}]),))
    con.commit()
    con.close()
    with pytest.raises(BatchError, match=r"--seed 1 \(stored\) vs 2 \(now\)"):
        run_batch(BatchConfig(**{**kw, "seed": 2}), standin_run)
    s = run_batch(cfg, standin_run)
    assert s.ran == 2
    with BatchStore(tmp_path / DB_NAME, read_only=True) as st:
        assert [(i["id"], i["part"]) for i in st.invocations()] == [(1, 1), (2, 1)]
        assert {r["invocation"] for r in st.rows()} == {2}


def test_local_workers_without_pebble_is_one_line(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pebble", None)  # as if the [batch] extra was not installed
    with pytest.raises(BatchError, match=r"pip install 'npd_mpc\[batch\]'.*--workers 0"):
        run_batch(BatchConfig(families="corridor", count=1, seed=0, strategies=("auto",),
                              out=tmp_path, workers=1, progress=False), standin_run)
