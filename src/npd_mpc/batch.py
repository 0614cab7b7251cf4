"""Batch evaluation: every strategy on every scenario of seeded families, resumable.

A batch is a list of :class:`Task` (one per (scenario, strategy)) run by process workers — a local
pebble :class:`~pebble.ProcessPool` (spawned processes, single-threaded BLAS) or an existing Dask
distributed cluster (``scheduler``). Only the calling process writes results: one row per
(scenario, strategy) into the SQLite database ``<out>/batch.sqlite`` (WAL mode), each in its own
transaction as the run finishes.

Guarantees (each is tested, see README "Reliability"):

- **No loss, no duplicates, resume.** A batch killed at any moment (``kill -9`` included) and
  started again with the same arguments skips the rows already stored and runs the others.
- **Same batch.** A folder holds one batch: starting it again with other ``--family``, ``--count``,
  ``--seed``, ``--strategies``, ``--duration`` or ``--time-limit`` is refused with one line saying
  what differs, unless ``--extend`` asks to add scenarios or strategies (same seed, families,
  duration and time limit). Every invocation is recorded in the meta table ``invocations`` (a list
  of ``{"id", "part", "args", "extend", "retry_failed", "workers", "scheduler", "started",
  "finished", "ran"}``; ``part`` is the id of the first invocation with the same ``args``, so
  resumptions share a part and each extension starts one) and every row in ``runs.invocation``
  (the ``id`` of the invocation that ran it).
- **One batch per folder at a time.** ``<out>/batch.lock`` is held with an OS lock
  (``fcntl.flock``) while a batch runs; a second one refuses with one line naming the holder's PID.
  The OS drops the lock when its holder dies, ``kill -9`` included (the file itself stays).
- **Bounded runs.** A run that raises, exceeds the per-run wall-time limit, or diverges is recorded
  with its reason (``outcome`` = ``error`` / ``timeout`` / ``diverged``) and the batch goes on.
  The limit is enforced in two stages: a watchdog thread in the worker raises in the run at its
  next Python bytecode; a run stuck inside one C call (OSQP, IPOPT) is stopped by the local pool,
  which kills its worker process :data:`HARD_LIMIT_GRACE` later and records a timeout. (In this
  process, ``workers=0``, and on a Dask cluster only the first stage exists.)
- **A killed worker is recorded.** A run whose worker process dies is run once more; if its worker
  dies again, the run is recorded as an ``error`` saying so.
- **No orphans.** Local workers end when the batch process dies, ``kill -9`` included
  (``PR_SET_PDEATHSIG`` on Linux, and a thread polling the parent's PID everywhere).
- **One-line errors.** A folder that cannot be written, a disk that fills up or a store that is
  not a batch store stop the batch with a one-line :class:`~npd_mpc.errors.NpdMpcError`; the rows
  already stored are kept.
"""

from __future__ import annotations

import ctypes
import errno
import json
import logging
import math
import os
import platform
import signal
import sqlite3
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures import TimeoutError as FutureTimeoutError
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import BatchError, ConfigurationError, OutputError, ScenarioError
from .families import GeneratedScenario, generate_batch, parse_families
from .outputs import prepare_output_dir, short_path

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import Scenario

log = logging.getLogger(__name__)

#: A run function: (validated scenario, strategy kind) -> JSON-ready metrics dict (see
#: :func:`default_run`). It must be importable by name (module-level) to reach worker processes.
RunFunction = Callable[["Scenario", str], dict[str, Any]]

#: The strategies a batch runs when none are named.
DEFAULT_STRATEGIES = ("auto", "potential", "offset", "reconfiguration", "mpc-osqp", "mpc-ipopt")
#: Per-run wall-time limit [s] unless told otherwise.
DEFAULT_TIME_LIMIT = 300.0  # [s]
#: A local worker still in a run this long after the run's limit [s] (at least; 10 % of the limit
#: for long limits) is killed: the run is stuck in a C call the watchdog cannot interrupt.
HARD_LIMIT_GRACE = 2.0  # [s]
DB_NAME = "batch.sqlite"
LOCK_NAME = "batch.lock"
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
    ("invocation", "INTEGER"),  # id of the entry of meta "invocations" that ran it
)
#: Columns that vary between identical runs (wall-clock timings).
TIMING_COLUMNS = ("wall_time", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "finished_at")
#: Columns that say when and by which invocation a row was made (not what the run did).
BOOKKEEPING_COLUMNS = (*TIMING_COLUMNS, "invocation")
#: The arguments that make a batch what it is, with their command-line names.
IDENTITY_OPTIONS = {"families": "--family", "count": "--count", "seed": "--seed",
                    "strategies": "--strategies", "duration": "--duration",
                    "time_limit": "--time-limit", "settings": "--set"}
#: Of those, the ones ``--extend`` may not change (they decide every run's result).
FIXED_BY_EXTEND = ("families", "seed", "duration", "time_limit", "settings")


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
    extend: bool = False  # allow other count / strategies than the folder's batch
    #: strategy settings overridden in every run (name -> value, ``npd-mpc batch --set``); each
    #: applies to the strategies that have it
    settings: Mapping[str, Any] = field(default_factory=dict)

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
        if self.time_limit is not None and not (self.time_limit > 0
                                                and math.isfinite(self.time_limit)):
            raise ConfigurationError(f"--time-limit must be a finite number > 0 s, got "
                                     f"{self.time_limit:g}")
        if self.duration is not None and not (self.duration > 0 and math.isfinite(self.duration)):
            raise ConfigurationError(f"--duration must be a finite number > 0 s, got "
                                     f"{self.duration:g}")
        object.__setattr__(self, "settings", dict(sorted(dict(self.settings).items())))
        check_settings(self.settings, self.strategies)

    def identity(self) -> dict[str, Any]:
        """The arguments that decide the results (stored in the database's meta table)."""
        out = {"families": list(self.families), "count": self.count, "seed": self.seed,
               "strategies": list(self.strategies), "duration": self.duration,
               "time_limit": self.time_limit}
        if self.settings:  # absent when none: the identity of batches made before --set
            out["settings"] = dict(self.settings)
        return out


def check_settings(settings: Mapping[str, Any], strategies: Sequence[str]) -> None:
    """Raise :class:`~npd_mpc.errors.ConfigurationError` unless every setting belongs to one of
    ``strategies`` at least and is valid for each of them that has it."""
    from .scenario.io import _strategy_from_dict, apply_settings, settings_for

    for name in settings:
        if not any(settings_for(k, {name: None}) for k in strategies):
            raise ConfigurationError(
                f"--set {name}: none of the strategies {', '.join(strategies)} has a setting "
                f"{name.split('.')[0]!r}")
    for kind in strategies:
        mine = settings_for(kind, settings)
        if mine:
            apply_settings(_strategy_from_dict({"kind": kind}, "--set"), mine, "--set")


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
    _check_schema(scenarios)
    tasks = [Task(s.scenario_id, s.family, s.seed, s.index, k, _task_data(s, k, cfg.settings),
                  cfg.time_limit)
             for s in scenarios for k in cfg.strategies]
    return scenarios, tasks


def _task_data(s: GeneratedScenario, kind: str, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario data a run of ``kind`` gets: the generated scenario's, or with the settings
    that ``kind`` has, its strategy set to ``kind`` with them (the scenarios table keeps the
    generated data)."""
    from .scenario import scenario_from_dict
    from .scenario.io import settings_for

    mine = settings_for(kind, settings)
    if not mine:
        return s.data
    sc = scenario_from_dict(s.data, s.scenario_id).with_strategy(kind).with_settings(mine)
    return {**s.data, "strategy": sc.strategy.model_dump(mode="json", exclude_none=True)}


def _check_schema(scenarios: Sequence[GeneratedScenario]) -> None:
    """Refuse, before any run, scenarios the workers would reject (e.g. a ``--duration`` whose
    plant steps exceed the limit): one line naming the first one (schema only, ~0.1 ms each)."""
    from pydantic import ValidationError

    from .scenario import Scenario, scenario_from_dict

    for s in scenarios:
        try:
            Scenario.model_validate(s.data)
        except ValidationError:
            try:
                scenario_from_dict(s.data, s.scenario_id)  # the one-line message
            except ScenarioError as e:
                raise ConfigurationError(f"{e} (a generated scenario; check --duration)") from None
            raise  # pragma: no cover - both validate the same schema


# ------------------------------------------------------------------------------------ worker
def default_run(scenario: Scenario, strategy: str) -> dict[str, Any]:
    """Run ``strategy`` on ``scenario`` with :func:`npd_mpc.run.run_scenario` (no files written);
    the metrics plus the simulation ``status`` and ``reason``, and the feasibility test's report
    for the ``reconfiguration`` kind when the run did not evaluate it."""
    from . import jit
    from .run import run_scenario

    with jit.suspended():  # a batch run is too short to earn a compilation back (npd_mpc.jit)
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


def watch_parent(parent_pid: int, interval: float = 0.25) -> None:
    """End this process as soon as its parent ``parent_pid`` dies (``kill -9`` included).

    On Linux the kernel sends SIGKILL on the parent's death (``prctl(PR_SET_PDEATHSIG)``, which
    works even while this process is stuck in a C call); everywhere, a daemon thread polls
    ``os.getppid()`` every ``interval`` seconds and exits when it changes (the process was
    re-parented)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no libc symbol: the thread serves
            pass
    if os.getppid() != parent_pid:  # the parent died before the watch was set
        os._exit(1)

    def poll() -> None:
        while True:
            time.sleep(interval)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=poll, name="npd-mpc-parent-watch", daemon=True).start()


def _worker_init(parent_pid: int, run_fn: RunFunction) -> None:
    """Initializer of a local pool worker: end with the batch, die at once when the pool stops
    it (SIGTERM's default action, also inside a C call), one BLAS thread, and the run function's
    imports done before the first run's time limit starts."""
    watch_parent(parent_pid)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _single_threaded()
    # tqdm (the simulator's progress bar, disabled here) would create a multiprocessing lock in
    # the worker: a semaphore that a killed worker leaves behind. A thread lock serves.
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())
    from . import scenario  # noqa: F401  (each run validates its scenario first)

    if run_fn is default_run:
        from . import run  # noqa: F401  (casadi, the strategies, the simulator)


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
_TABLES = ("meta", "scenarios", "runs")


class BatchStore:
    """The SQLite database of a batch: ``meta`` (key -> JSON), ``scenarios`` and ``runs``.

    ``read_only`` opens an existing store without ever writing to it (SQLite ``mode=ro``), as the
    report does. A file that is not a batch store (corrupt, or another program's SQLite file) is
    refused with a one-line :class:`~npd_mpc.errors.BatchError` and left unchanged.
    """

    def __init__(self, path: str | Path, *, read_only: bool = False) -> None:
        self.path = Path(path)
        self.read_only = read_only
        shown = short_path(self.path)
        if read_only and not self.path.is_file():
            raise BatchError(f"{shown}: no batch store here; give the --out folder of an "
                             "`npd-mpc batch` run")
        try:
            if read_only:
                uri = self.path.resolve().as_uri() + "?mode=ro"
                self.conn = sqlite3.connect(uri, uri=True, timeout=60.0)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.conn = sqlite3.connect(self.path, timeout=60.0)
            tables = {r[0] for r in self.conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as e:
            raise BatchError(f"{shown}: not a batch store ({e}); give the --out folder of an "
                             "`npd-mpc batch` run, or move this file away") from None
        missing = [t for t in _TABLES if t not in tables]
        if (tables and missing) or (read_only and missing):
            self.conn.close()
            raise BatchError(
                f"{shown}: not a batch store of npd-mpc (no {missing[0]!r} table"
                + (f"; it holds {', '.join(sorted(tables))}" if tables else "")
                + "); give the --out folder of an `npd-mpc batch` run, or move this file away")
        if not read_only:
            self._create()

    def _create(self) -> None:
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
            have = {r[1] for r in self.conn.execute("PRAGMA table_info(runs)")}
            for name, typ in RUN_COLUMNS:  # a store made by an older version
                if name not in have:
                    self.conn.execute(f"ALTER TABLE runs ADD COLUMN {name} {typ}")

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

    def invocations(self) -> list[dict[str, Any]]:
        """The meta table's ``invocations``, each with its ``id`` (1-based) and ``part`` (the id
        of the first invocation with the same ``args``), also for stores of older versions."""
        out: list[dict[str, Any]] = []
        for i, inv in enumerate(self.get_meta("invocations") or [], start=1):
            inv = {"id": i, **inv}
            if "part" not in inv:
                inv["part"] = next((o["id"] for o in out if o.get("args") == inv.get("args")), i)
            out.append(inv)
        return out

    def begin_invocation(self, cfg: BatchConfig) -> int:
        """Check that ``cfg`` is this store's batch (or, with ``cfg.extend``, extends it), record
        the invocation in the meta table and return its id. Raises
        :class:`~npd_mpc.errors.BatchError` (one line: what differs) otherwise."""
        invs = self.invocations()
        args = cfg.identity()
        check_same_batch(invs, args, cfg.extend, self.path.parent)
        inv_id = len(invs) + 1
        part = next((i["id"] for i in invs if i.get("args") == args), inv_id)
        now = _now()
        inv = {"id": inv_id, "part": part, "args": args, "extend": cfg.extend and part == inv_id
               and bool(invs), "retry_failed": cfg.retry_failed, "workers": cfg.workers,
               "scheduler": cfg.scheduler, "started": now}
        if self.get_meta("created") is None:
            self.set_meta("created", now)
        self.set_meta("batch", inv)
        self.set_meta("invocations", [*invs, inv])
        self.set_meta("versions", library_versions())
        self.set_meta("machine", {"processor": platform.processor() or platform.machine(),
                                  "cpu_count": os.cpu_count(), "system": platform.system()})
        return inv_id

    def end_invocation(self, inv_id: int, ran: int) -> None:
        """Record when invocation ``inv_id`` finished and how many runs it stored."""
        invs = self.invocations()
        now = _now()
        for inv in invs:
            if inv["id"] == inv_id:
                inv.update(finished=now, ran=ran)
                self.set_meta("batch", inv)
        self.set_meta("invocations", invs)
        self.set_meta("finished", now)

    def add_scenarios(self, scenarios: Iterable[GeneratedScenario]) -> None:
        """Store each scenario's TOML text; refuse one whose stored text differs (the generator
        changed since the batch began)."""
        known = dict(self.conn.execute("SELECT scenario_id, scenario FROM scenarios"))
        new = []
        for s in scenarios:
            text = json.dumps(s.data, sort_keys=True)
            if s.scenario_id in known:
                if known[s.scenario_id] != text:
                    raise BatchError(
                        f"{short_path(self.path)}: scenario {s.scenario_id} differs from the one "
                        "stored by the earlier batch (the generator changed); use a new --out "
                        "folder")
                continue
            new.append((s.scenario_id, s.family, s.seed, s.index, json.dumps(s.params), text))
        with self.conn:
            self.conn.executemany("INSERT INTO scenarios VALUES (?, ?, ?, ?, ?, ?)", new)

    def done(self) -> set[tuple[str, str]]:
        """Keys (scenario_id, strategy) already stored."""
        return set(self.conn.execute("SELECT scenario_id, strategy FROM runs"))

    def count(self) -> int:
        """Rows stored."""
        return int(self.conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0])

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


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _option_value(key: str, v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    if isinstance(v, Mapping):
        return ",".join(f"{k}={x}" for k, x in v.items()) or "(none)"
    if v is None:
        return {"duration": "(the scenarios' own)", "time_limit": "(none)"}.get(key, "(none)")
    if isinstance(v, float):
        return format(v, "g")
    return str(v)


def _differences(stored: dict[str, Any], now: dict[str, Any], keys: Iterable[str]) -> str:
    parts = [f"{IDENTITY_OPTIONS.get(k, k)} {_option_value(k, stored.get(k))} (stored) vs "
             f"{_option_value(k, now.get(k))} (now)" for k in keys if stored.get(k) != now.get(k)]
    return ", ".join(parts)


def check_same_batch(invocations: Sequence[dict[str, Any]], args: dict[str, Any], extend: bool,
                     folder: Path) -> None:
    """Raise :class:`~npd_mpc.errors.BatchError` unless ``args`` (a :meth:`BatchConfig.identity`)
    may run into the folder whose earlier invocations are ``invocations``: the arguments of one
    of them (a resume), or with ``extend`` the same families, seed, duration and time limit."""
    known = [i["args"] for i in invocations if i.get("args")]
    if not known:
        return
    shown = short_path(folder)
    if extend:
        diff = _differences(known[0], args, FIXED_BY_EXTEND)
        if diff:
            raise BatchError(
                f"{shown}: --extend adds scenarios or strategies to the same batch, but {diff}; "
                "these decide every run's result: choose another --out")
        return
    if args in known:
        return
    diff = _differences(known[-1], args, IDENTITY_OPTIONS)
    raise BatchError(
        f"{shown} holds another batch: {diff}; start it again with the stored arguments to "
        "resume, add --extend to add scenarios or strategies to it, or choose another --out")


class BatchLock:
    """An exclusive OS lock on ``<folder>/batch.lock`` while a batch runs in ``folder``.

    ``fcntl.flock`` (``msvcrt.locking`` on Windows): the operating system drops it when the
    holder's process ends in any way, ``kill -9`` included, so a stale lock cannot block a
    resume. The file holds the holder's PID (for the message); it is not removed afterwards (its
    presence means nothing, only the lock does).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise :class:`~npd_mpc.errors.BatchError` naming the holder."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            _try_lock(fd)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK, errno.EDEADLK):
                raise
            raise BatchError(
                f"{short_path(self.folder)} is in use by another npd-mpc batch (PID "
                f"{self.holder()}); wait for it to end (or stop it), or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def holder(self, wait: float = 0.5) -> str:
        """The PID written by the lock's holder ("unknown" if it has not written it yet)."""
        deadline = time.monotonic() + wait
        while True:
            try:
                text = self.path.read_text().strip()
            except OSError:
                text = ""
            if text.isdigit() or time.monotonic() > deadline:
                return text if text.isdigit() else "unknown"
            time.sleep(0.02)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None

    def __enter__(self) -> BatchLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _try_lock(fd: int) -> None:
    if sys.platform == "win32":  # pragma: no cover
        import msvcrt

        msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    else:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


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


def run_batch(cfg: BatchConfig, run_fn: RunFunction | None = None) -> BatchSummary:
    """Run (or resume, or with ``cfg.extend`` extend) the batch ``cfg`` and store every row in
    ``<cfg.out>/batch.sqlite``; ``run_fn`` defaults to :func:`default_run`.

    Raises :class:`~npd_mpc.errors.BatchError` (another batch holds the folder, the folder holds
    another batch, the store is not a batch store, the worker pool broke) or
    :class:`~npd_mpc.errors.OutputError` (the folder or the store cannot be written) with one
    line; the rows already stored are kept in every case.
    """
    fn: RunFunction = run_fn if run_fn is not None else default_run
    t0 = time.perf_counter()
    scenarios, tasks = plan_tasks(cfg)
    out = prepare_output_dir(cfg.out)
    db = out / DB_NAME
    with BatchLock(out), _store_errors(db), BatchStore(db) as store:
        inv_id = store.begin_invocation(cfg)
        store.add_scenarios(scenarios)
        if cfg.retry_failed:
            store.forget_failed()
        done = store.done()
        todo = [t for t in tasks if t.key not in done]
        skipped = len(tasks) - len(todo)
        log.info("batch %s: %d runs, %d already stored, %d to run (invocation %d)",
                 out, len(tasks), skipped, len(todo), inv_id)
        failures = 0
        ran = 0
        bar = _progress(cfg, len(tasks), skipped)

        def record(row: dict[str, Any]) -> None:
            nonlocal failures, ran
            row["invocation"] = inv_id
            store.record(row)
            ran += 1
            failures += row.get("outcome") != "ok"
            if row.get("outcome") != "ok":
                log.info("%s / %s: %s (%s)", row["scenario_id"], row["strategy"],
                         row.get("outcome"), row.get("reason"))
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)

        try:
            if not todo:
                pass
            elif cfg.scheduler:
                _run_dask(cfg.scheduler, todo, fn, record)
            elif cfg.workers == 0:
                for t in todo:
                    record(execute_task(t, fn))
            else:
                _run_local(cfg.workers, todo, fn, record)
        finally:
            bar.close()
        counts = dict(store.conn.execute("SELECT outcome, COUNT(*) FROM runs GROUP BY outcome"))
        store.end_invocation(inv_id, ran)
    return BatchSummary(db, len(tasks), skipped, len(todo), failures,
                        time.perf_counter() - t0, counts)


@contextmanager
def _store_errors(db: Path) -> Iterator[None]:
    """SQLite errors while the batch writes (disk full, read-only, I/O) -> one line."""
    try:
        yield
    except sqlite3.Error as e:
        raise OutputError(
            f"{short_path(db)}: cannot write the batch store ({e}); the runs stored so far are "
            "kept: free space or fix the permissions, then start the batch again with the same "
            "arguments to resume") from None


def _progress(cfg: BatchConfig, total: int, initial: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="batch", unit="run", disable=not cfg.progress,
                dynamic_ncols=True, smoothing=0.05)


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """One BLAS/OpenMP thread in the processes started inside (restored afterwards)."""
    saved = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS")}
    os.environ.update({v: "1" for v in saved})
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def hard_limit(time_limit: float | None) -> float | None:
    """When the local pool kills a worker still in a run [s]: the limit plus
    max(:data:`HARD_LIMIT_GRACE`, 10 % of it) (the watchdog gets the first chance)."""
    return None if time_limit is None else time_limit + max(HARD_LIMIT_GRACE, 0.1 * time_limit)


def _run_local(workers: int, todo: list[Task], run_fn: RunFunction,
               record: Callable[[dict[str, Any]], None]) -> None:
    """A pebble process pool (spawned workers that end with this process) with a bounded window
    of runs in flight. A run still going at :func:`hard_limit` has its worker killed and is
    recorded as a timeout; a run whose worker dies is run once more, and recorded as an error if
    its worker dies again. The pool replaces lost workers and the batch goes on."""
    import multiprocessing

    try:
        from pebble import ProcessExpired, ProcessPool
    except ImportError:
        raise BatchError("local batch workers need the pebble package: pip install "
                         "'npd_mpc[batch]' (or run in this process with --workers 0)") from None
    ctx = multiprocessing.get_context("spawn")
    window = 2 * workers
    pending: deque[tuple[Task, int]] = deque((t, 0) for t in todo)  # (task, worker deaths)
    with _single_threaded_children():
        pool = ProcessPool(max_workers=workers, context=ctx, initializer=_worker_init,
                           initargs=(os.getpid(), run_fn))
        inflight: dict[Future[Any], tuple[Task, int]] = {}
        try:
            while pending or inflight:
                while pending and len(inflight) < window:
                    t, deaths = pending[0]
                    scheduled = pool.schedule(execute_task, args=(t, run_fn),
                                              timeout=hard_limit(t.time_limit))
                    inflight[scheduled] = pending.popleft()  # off `pending` once in flight
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    t, deaths = inflight.pop(fut)
                    try:
                        row = fut.result()
                    except (FutureTimeoutError, TimeoutError):
                        row = _failed_row(t, "timeout", (
                            f"exceeded the per-run limit of {t.time_limit:g} s; stuck in a call "
                            "that Python cannot interrupt, its worker process was killed"))
                    except ProcessExpired as e:
                        if deaths == 0:
                            log.info("%s / %s: its worker died (exit code %s); running it again",
                                     t.scenario_id, t.strategy, e.exitcode)
                            pending.append((t, 1))
                            continue
                        row = _failed_row(t, "error", (
                            f"the worker process died during this run (exit code {e.exitcode}; "
                            "it did again when re-run)"))
                    except BrokenProcessPool as e:
                        raise BatchError(
                            f"the local worker pool broke ({e}); the runs stored so far are kept: "
                            "start the batch again with the same arguments to resume, or run in "
                            "this process with --workers 0") from None
                    except Exception as e:  # e.g. a result that cannot be sent back
                        row = _failed_row(t, "error", f"{type(e).__name__}: {e}")
                    record(row)
        finally:
            pool.stop()
            pool.join(timeout=30)


def _failed_row(t: Task, outcome: str, reason: str) -> dict[str, Any]:
    return {"scenario_id": t.scenario_id, "strategy": t.strategy, "family": t.family,
            "seed": t.seed, "idx": t.index, "outcome": outcome, "metrics": "{}",
            "reason": reason.replace("\n", " ")[:2000], "finished_at": _now()}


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
                row = _failed_row(t, "error", f"the Dask worker failed during this run: "
                                             f"{type(e).__name__}: {e}")
            record(row)
            fut.release()
            if pending:
                ac.add(next_future())
    finally:
        client.close()
