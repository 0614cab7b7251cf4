"""Batch evaluation: every strategy on every scenario of seeded families, resumable.

A batch is a list of :class:`Task` (one per (scenario, strategy)) run by process workers — a local
:class:`concurrent.futures.ProcessPoolExecutor` (spawned processes, single-threaded BLAS) or an
existing Dask distributed cluster (``scheduler``). Only the calling process writes results: one row
per (scenario, strategy) into the SQLite database ``<out>/batch.sqlite`` (WAL mode), each in its own
transaction as the run finishes. A batch killed at any moment (``kill -9`` included) and started
again with the same arguments skips the rows already stored: nothing is lost or duplicated.

A run that raises, exceeds the per-run wall-time limit, or diverges is recorded with its reason
(``outcome`` = ``error`` / ``timeout`` / ``diverged``) and the batch goes on. The time limit is
enforced inside the worker by a watchdog thread that raises in the running thread at its next
Python bytecode (a solver stuck inside one C call is only interrupted when that call returns).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import platform
import sqlite3
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ConfigurationError
from .families import GeneratedScenario, generate_batch, parse_families

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import Scenario

#: A run function: (validated scenario, strategy kind) -> JSON-ready metrics dict (see
#: :func:`default_run`). It must be importable by name (module-level) to reach worker processes.
RunFunction = Callable[["Scenario", str], dict[str, Any]]

#: The strategies a batch runs when none are named.
DEFAULT_STRATEGIES = ("auto", "potential", "offset", "reconfiguration", "mpc-osqp", "mpc-ipopt")
#: Per-run wall-time limit [s] unless told otherwise.
DEFAULT_TIME_LIMIT = 300.0  # [s]
DB_NAME = "batch.sqlite"
#: Simulation statuses that count as a diverged run.
DIVERGED = ("non_finite", "singularity")
#: Columns of the ``runs`` table (besides the JSON ``metrics`` column), with SQLite types.
RUN_COLUMNS: tuple[tuple[str, str], ...] = (
    ("scenario_id", "TEXT NOT NULL"), ("strategy", "TEXT NOT NULL"), ("family", "TEXT"),
    ("seed", "INTEGER"), ("idx", "INTEGER"),
    ("outcome", "TEXT"),  # ok | diverged | error | timeout
    ("sim_status", "TEXT"), ("reason", "TEXT"),
    ("success", "INTEGER"), ("collided", "INTEGER"),
    ("min_clearance", "REAL"),  # [m]
    ("max_grasp_error", "REAL"),  # [m]
    ("max_object_path_error", "REAL"),  # [m]
    ("min_X", "REAL"),  # [m]
    ("final_time", "REAL"),  # [s]
    ("wall_time", "REAL"),  # [s]
    ("feasible", "INTEGER"), ("Tc", "REAL"),  # feasibility test verdict and collision time [s]
    ("solve_ms_median", "REAL"), ("solve_ms_p95", "REAL"), ("solve_ms_max", "REAL"),  # [ms]
    ("metrics", "TEXT"), ("finished_at", "TEXT"),
)
#: Columns that vary between identical runs (wall-clock timings).
TIMING_COLUMNS = ("wall_time", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "finished_at")


# ------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class Task:
    """One run: ``strategy`` on the scenario ``data`` (scenario-file layout)."""

    scenario_id: str
    family: str
    seed: int
    index: int
    strategy: str
    data: dict[str, Any]
    time_limit: float | None = DEFAULT_TIME_LIMIT  # [s]

    @property
    def key(self) -> tuple[str, str]:
        return (self.scenario_id, self.strategy)


@dataclass(frozen=True)
class BatchConfig:
    """The arguments of a batch (what ``npd-mpc batch`` takes).

    ``count`` scenarios in all, dealt round-robin over ``families``; every strategy runs on each.
    ``workers`` local processes (0: run in this process), or the Dask cluster at ``scheduler``.
    ``duration`` [s] overrides the scenarios' own; ``time_limit`` [s] is the per-run wall limit.
    """

    families: tuple[str, ...]
    count: int
    seed: int
    strategies: tuple[str, ...] = DEFAULT_STRATEGIES
    out: Path = Path("out/batch")
    workers: int = 1
    scheduler: str | None = None
    time_limit: float | None = DEFAULT_TIME_LIMIT  # [s]
    duration: float | None = None  # [s]
    retry_failed: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "families", parse_families(self.families))
        object.__setattr__(self, "strategies", parse_strategies(self.strategies))
        object.__setattr__(self, "out", Path(self.out))
        if self.count < 1:
            raise ConfigurationError(f"--count must be >= 1 scenario, got {self.count}")
        if self.seed < 0:
            raise ConfigurationError(f"--seed must be >= 0, got {self.seed}")
        if self.workers < 0:
            raise ConfigurationError(f"--workers must be >= 0 (0: in this process), got {self.workers}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ConfigurationError(f"--time-limit must be > 0 s, got {self.time_limit}")

    def identity(self) -> dict[str, Any]:
        """The arguments that decide the results (stored in the database's meta table)."""
        return {"families": list(self.families), "count": self.count, "seed": self.seed,
                "strategies": list(self.strategies), "duration": self.duration,
                "time_limit": self.time_limit}


def parse_strategies(spec: str | Sequence[str]) -> tuple[str, ...]:
    """A comma list (or sequence) of strategy kinds -> validated tuple (``all`` for every kind)."""
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    names = [n.strip() for n in names if n.strip()]
    known = _strategy_kinds()
    if names == ["all"]:
        return tuple(known) if known else DEFAULT_STRATEGIES
    if not names:
        raise ConfigurationError("no strategy given; name one or more, e.g. auto,potential,mpc-osqp")
    if known:
        bad = [n for n in names if n not in known]
        if bad:
            raise ConfigurationError(
                f"unknown strategy {bad[0]!r}; choose from {', '.join(known)} (comma list)")
    return tuple(dict.fromkeys(names))


def _strategy_kinds() -> tuple[str, ...]:
    try:
        from .strategies import STRATEGY_KINDS
    except ImportError:  # pragma: no cover - strategies not installed
        return ()
    return tuple(STRATEGY_KINDS)


def plan_tasks(cfg: BatchConfig) -> tuple[list[GeneratedScenario], list[Task]]:
    """The scenarios of ``cfg`` and one task per (scenario, strategy), scenario-major order."""
    scenarios = generate_batch(cfg.families, cfg.count, cfg.seed, duration=cfg.duration)
    tasks = [Task(s.scenario_id, s.family, s.seed, s.index, k, s.data, cfg.time_limit)
             for s in scenarios for k in cfg.strategies]
    return scenarios, tasks


# ------------------------------------------------------------------------------------ worker
def default_run(scenario: Scenario, strategy: str) -> dict[str, Any]:
    """Run ``strategy`` on ``scenario`` with :func:`npd_mpc.run.run_scenario` (no files written);
    the metrics plus the simulation ``status`` and ``reason``, and the feasibility test's report
    for the ``reconfiguration`` kind when the run did not evaluate it."""
    from .run import run_scenario

    outcome = run_scenario(scenario, strategy=strategy, out_dir=None, figures=False)
    metrics = dict(outcome.metrics)
    result = getattr(outcome, "result", None)
    if result is not None:
        metrics.setdefault("status", result.status)
        metrics.setdefault("reason", result.reason)
    if strategy == "reconfiguration" and not metrics.get("feasibility"):
        try:
            from .feasibility import feasibility_test

            metrics["feasibility"] = feasibility_test(scenario).to_dict()
        except Exception as e:  # the verdict is optional; say why it is missing
            metrics["feasibility"] = {"error": f"{type(e).__name__}: {e}"}
    return metrics


class _RunTimedOut(BaseException):
    """Raised inside a worker thread by the watchdog (a BaseException so that no ``except
    Exception`` in the run swallows it); it never leaves :func:`execute_task`."""


_THREADS_LIMITED = False


def _single_threaded() -> None:
    """Limit BLAS/OpenMP to one thread in this process (once): parallelism is across runs."""
    global _THREADS_LIMITED
    if _THREADS_LIMITED:
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - the variables above still reach new libraries
        pass
    _THREADS_LIMITED = True


def execute_task(task: Task, run_fn: RunFunction = default_run) -> dict[str, Any]:
    """Run one task in this process and return its ``runs`` row (never raises for a failed run)."""
    _single_threaded()
    start = time.perf_counter()
    row: dict[str, Any] = {"scenario_id": task.scenario_id, "strategy": task.strategy,
                           "family": task.family, "seed": task.seed, "idx": task.index}
    lock = threading.Lock()
    state = {"finished": False}
    tid = threading.get_ident()

    def expire() -> None:
        with lock:
            if not state["finished"]:
                ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(tid),
                                                           ctypes.py_object(_RunTimedOut))

    timer = threading.Timer(task.time_limit, expire) if task.time_limit else None
    try:
        try:
            from .scenario import scenario_from_dict

            scenario = scenario_from_dict(task.data, task.scenario_id)
            if timer is not None:  # the limit is on the run, not on importing and validating
                timer.daemon = True
                timer.start()
            metrics = run_fn(scenario, task.strategy)
            with lock:
                state["finished"] = True
            row.update(_metric_columns(metrics))
        except _RunTimedOut:
            row.update(outcome="timeout", metrics="{}",
                       reason=f"exceeded the per-run limit of {task.time_limit:g} s")
        except Exception as e:
            with lock:
                state["finished"] = True
            tb = traceback.extract_tb(e.__traceback__)
            where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
            row.update(outcome="error", metrics="{}",
                       reason=f"{type(e).__name__}: {e}{where}".replace("\n", " ")[:2000])
    except _RunTimedOut:  # delivered just after the run finished: the row is complete
        row.setdefault("outcome", "timeout")
    finally:
        if timer is not None:
            timer.cancel()
    row.setdefault("metrics", "{}")
    row["wall_time"] = row.get("wall_time") or time.perf_counter() - start
    row["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return row


def _metric_columns(m: dict[str, Any]) -> dict[str, Any]:
    status = str(m.get("status", "completed"))
    if status in DIVERGED:
        outcome = "diverged"
    elif status == "controller_error":
        outcome = "error"
    else:
        outcome = "ok"
    feas = m.get("feasibility") or {}
    solve = m.get("solve_time_ms") or {}
    row = {
        "outcome": outcome, "sim_status": status, "reason": str(m.get("reason", "") or ""),
        "success": _bool(m.get("success")), "collided": _bool(m.get("collided")),
        "feasible": _bool(feas.get("feasible")) if isinstance(feas, dict) else None,
        "Tc": _num(feas.get("Tc")) if isinstance(feas, dict) else None,
        "solve_ms_median": _num(solve.get("median")), "solve_ms_p95": _num(solve.get("p95")),
        "solve_ms_max": _num(solve.get("max")),
        "metrics": json.dumps(_json_ready(m), sort_keys=True),
    }
    for k in ("min_clearance", "max_grasp_error", "max_object_path_error", "min_X",
              "final_time", "wall_time"):
        row[k] = _num(m.get(k))
    return row


def _bool(v: Any) -> int | None:
    return None if v is None else int(bool(v))


def _num(v: Any) -> float | None:
    try:
        return None if v is None else float(v)
    except (TypeError, ValueError):
        return None


def _json_ready(v: Any) -> Any:
    """Non-finite floats -> None, numpy scalars/arrays -> Python (strict JSON)."""
    if isinstance(v, dict):
        return {str(k): _json_ready(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_ready(x) for x in v]
    if hasattr(v, "tolist"):
        return _json_ready(v.tolist())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ------------------------------------------------------------------------------------ store
class BatchStore:
    """The SQLite database of a batch: ``meta`` (key -> JSON), ``scenarios`` and ``runs``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.conn = sqlite3.connect(self.path, timeout=60.0)
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute("PRAGMA synchronous=FULL")
        cols = ", ".join(f"{n} {t}" for n, t in RUN_COLUMNS)
        with self.conn:
            self.conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self.conn.execute(
                "CREATE TABLE IF NOT EXISTS scenarios (scenario_id TEXT PRIMARY KEY, family TEXT, "
                "seed INTEGER, idx INTEGER, params TEXT, scenario TEXT)")
            self.conn.execute(
                f"CREATE TABLE IF NOT EXISTS runs ({cols}, PRIMARY KEY (scenario_id, strategy))")

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> BatchStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def get_meta(self, key: str) -> Any:
        row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def set_meta(self, key: str, value: Any) -> None:
        with self.conn:
            self.conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value)))

    def add_scenarios(self, scenarios: Iterable[GeneratedScenario]) -> None:
        """Store each scenario's TOML text; refuse one whose stored text differs (the generator
        changed since the batch began)."""
        known = dict(self.conn.execute("SELECT scenario_id, scenario FROM scenarios"))
        new = []
        for s in scenarios:
            text = json.dumps(s.data, sort_keys=True)
            if s.scenario_id in known:
                if known[s.scenario_id] != text:
                    raise ConfigurationError(
                        f"{self.path}: scenario {s.scenario_id} differs from the one stored by the "
                        "earlier batch (the generator changed); use a new --out directory")
                continue
            new.append((s.scenario_id, s.family, s.seed, s.index, json.dumps(s.params), text))
        with self.conn:
            self.conn.executemany("INSERT INTO scenarios VALUES (?, ?, ?, ?, ?, ?)", new)

    def done(self) -> set[tuple[str, str]]:
        """Keys (scenario_id, strategy) already stored."""
        return set(self.conn.execute("SELECT scenario_id, strategy FROM runs"))

    def forget_failed(self) -> int:
        """Delete the rows of runs that raised or timed out (to run them again); how many."""
        with self.conn:
            cur = self.conn.execute("DELETE FROM runs WHERE outcome IN ('error', 'timeout')")
        return cur.rowcount

    def record(self, row: dict[str, Any]) -> None:
        """Insert (or replace) one run's row in its own transaction."""
        names = [n for n, _ in RUN_COLUMNS]
        values = [row.get(n) for n in names]
        with self.conn:
            self.conn.execute(
                f"INSERT OR REPLACE INTO runs ({', '.join(names)}) VALUES "
                f"({', '.join('?' * len(names))})", values)

    def to_dataframe(self) -> Any:
        """The runs as a pandas DataFrame, one row per (scenario, strategy), scenario parameters
        as columns (see :func:`npd_mpc.report.load_runs`; needs the ``batch`` extra)."""
        from .report import runs_frame

        return runs_frame(self)

    def rows(self) -> list[dict[str, Any]]:
        """Every run row joined with its scenario's family parameters (``params`` decoded)."""
        cur = self.conn.execute(
            "SELECT r.*, s.params AS params FROM runs r LEFT JOIN scenarios s USING (scenario_id) "
            "ORDER BY r.scenario_id, r.strategy")
        names = [d[0] for d in cur.description]
        out = []
        for values in cur:
            row = dict(zip(names, values))
            row["params"] = json.loads(row["params"]) if row["params"] else {}
            out.append(row)
        return out


def library_versions() -> dict[str, str]:
    """Versions of Python, npd_mpc and the numerical libraries, for the meta table."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for name in ("npd_mpc", "numpy", "scipy", "casadi", "osqp", "python-fcl", "pydantic",
                 "dask", "distributed"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


# ------------------------------------------------------------------------------------ runner
@dataclass
class BatchSummary:
    """What one invocation of :func:`run_batch` did."""

    db: Path
    total: int  # runs in the batch
    skipped: int  # already stored before this invocation
    ran: int  # runs recorded now
    failures: int  # of those: outcome error, timeout or diverged
    wall_time: float  # [s]
    counts: dict[str, int] = field(default_factory=dict)  # outcome -> rows (whole batch)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["db"] = str(self.db)
        return d


def run_batch(cfg: BatchConfig, run_fn: RunFunction = default_run) -> BatchSummary:
    """Run (or resume) the batch ``cfg`` and store every row in ``<cfg.out>/batch.sqlite``."""
    t0 = time.perf_counter()
    scenarios, tasks = plan_tasks(cfg)
    with BatchStore(cfg.out / DB_NAME) as store:
        store.add_scenarios(scenarios)
        meta = {"args": cfg.identity(), "workers": cfg.workers, "scheduler": cfg.scheduler,
                "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        if store.get_meta("created") is None:
            store.set_meta("created", meta["started"])
        store.set_meta("batch", meta)
        store.set_meta("invocations", (store.get_meta("invocations") or []) + [meta])
        store.set_meta("versions", library_versions())
        store.set_meta("machine", {"processor": platform.processor() or platform.machine(),
                                   "cpu_count": os.cpu_count(), "system": platform.system()})
        if cfg.retry_failed:
            store.forget_failed()
        done = store.done()
        todo = [t for t in tasks if t.key not in done]
        skipped = len(tasks) - len(todo)
        failures = 0
        bar = _progress(cfg, len(tasks), skipped)

        def record(row: dict[str, Any]) -> None:
            nonlocal failures
            store.record(row)
            failures += row.get("outcome") != "ok"
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)

        try:
            if not todo:
                pass
            elif cfg.scheduler:
                _run_dask(cfg.scheduler, todo, run_fn, record)
            elif cfg.workers == 0:
                for t in todo:
                    record(execute_task(t, run_fn))
            else:
                _run_local(cfg.workers, todo, run_fn, record)
        finally:
            bar.close()
        counts = dict(store.conn.execute("SELECT outcome, COUNT(*) FROM runs GROUP BY outcome"))
        store.set_meta("finished", datetime.now(timezone.utc).isoformat(timespec="seconds"))
    return BatchSummary(cfg.out / DB_NAME, len(tasks), skipped, len(todo), failures,
                        time.perf_counter() - t0, counts)


def _progress(cfg: BatchConfig, total: int, initial: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="batch", unit="run", disable=not cfg.progress,
                dynamic_ncols=True, smoothing=0.05)


def _run_local(workers: int, todo: list[Task], run_fn: RunFunction,
               record: Callable[[dict[str, Any]], None]) -> None:
    """A spawned process pool with a bounded window of tasks in flight. A worker that dies takes
    the pool down: the runs then in flight are re-run one by one in a pool of their own, and the
    one that kills its worker again is recorded as an error; then the batch goes on."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    saved = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS")}
    os.environ.update({v: "1" for v in saved})  # inherited by the spawned workers
    pending = deque(todo)
    try:
        while pending:
            suspects = _drain(ProcessPoolExecutor(workers, mp_context=ctx), 2 * workers,
                              pending, run_fn, record)
            _quarantine(suspects, ctx, run_fn, record)
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def _drain(pool: ProcessPoolExecutor, window: int, pending: deque[Task], run_fn: RunFunction,
           record: Callable[[dict[str, Any]], None]) -> list[Task]:
    """Run ``pending`` on ``pool`` until done (returns []) or the pool breaks (returns the runs
    that were in flight)."""
    inflight: dict[Future, Task] = {}
    try:
        while pending or inflight:
            while pending and len(inflight) < window:
                # raises BrokenProcessPool if the pool broke since the last wait: the task
                # is taken off `pending` only once it is in flight, so it cannot be lost
                fut = pool.submit(execute_task, pending[0], run_fn)
                inflight[fut] = pending.popleft()
            finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
            for fut in finished:
                if isinstance(fut.exception(), BrokenProcessPool):
                    raise BrokenProcessPool
                record(fut.result())
                del inflight[fut]
        return []
    except BrokenProcessPool:
        suspects = []
        for fut, t in inflight.items():
            if fut.done() and fut.exception() is None:
                record(fut.result())
            else:
                suspects.append(t)
        return suspects
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _quarantine(suspects: list[Task], ctx: Any, run_fn: RunFunction,
                record: Callable[[dict[str, Any]], None]) -> None:
    """Re-run each suspect alone in a one-process pool; one that breaks it is recorded dead."""
    pool: ProcessPoolExecutor | None = None
    for t in suspects:
        pool = pool or ProcessPoolExecutor(1, mp_context=ctx)
        try:
            record(pool.submit(execute_task, t, run_fn).result())
        except BrokenProcessPool:
            record(_dead_row(t))
            pool.shutdown(wait=False)
            pool = None
    if pool is not None:
        pool.shutdown(wait=True)


def _dead_row(t: Task, reason: str = "the worker process died during this run (it did again when re-run alone)"
              ) -> dict[str, Any]:
    return {"scenario_id": t.scenario_id, "strategy": t.strategy, "family": t.family,
            "seed": t.seed, "idx": t.index, "outcome": "error", "metrics": "{}",
            "reason": reason.replace("\n", " ")[:2000],
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def _run_dask(address: str, todo: list[Task], run_fn: RunFunction,
              record: Callable[[dict[str, Any]], None]) -> None:
    """Submit the runs to the Dask cluster at ``address``; results come back to this process."""
    from .extras import require

    require("distributed", "batch", "npd-mpc batch --scheduler")
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as e:
        raise ConfigurationError(
            f"cannot reach the Dask scheduler at {address!r} ({e}); start one with "
            "`dask scheduler` and `dask worker ADDRESS`, or drop --scheduler for local workers"
        ) from None
    try:
        n = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))
        pending = list(reversed(todo))

        def submit(t: Task) -> Any:
            return client.submit(execute_task, t, run_fn, pure=False,
                                 key=f"npd-mpc-{t.scenario_id}-{t.strategy}-{time.time_ns()}")

        tasks: dict[str, Task] = {}

        def next_future() -> Any:
            t = pending.pop()
            fut = submit(t)
            tasks[fut.key] = t
            return fut

        ac = as_completed([next_future() for _ in range(min(len(pending), 2 * n))])
        for fut in ac:
            t = tasks.pop(fut.key)
            try:
                row = fut.result()
            except Exception as e:  # e.g. KilledWorker: the run took its worker down
                row = _dead_row(t, f"the Dask worker failed during this run: {type(e).__name__}: {e}")
            record(row)
            fut.release()
            if pending:
                ac.add(next_future())
    finally:
        client.close()
