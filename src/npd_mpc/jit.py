"""CasADi functions compiled to C with the system's C compiler, cached on disk.

CasADi evaluates an SX function in its virtual machine, ~5 ns per instruction; the MPC's
linearisation (RK4 and its Jacobians at every stage, ~3000 instructions per stage for N = 3) and
the clearance kinematics spend most of their time there. :func:`compiled` generates the
function's C code (``casadi.CodeGenerator``), compiles it once with ``$CC``, ``gcc`` or ``cc``
(``-O1 -fPIC -shared``) into the cache folder and loads it with ``casadi.external``: the same
operations in the same order, so the outputs are bit-identical to the virtual machine's
(IEEE arithmetic, no fast-math), 4-5x faster to evaluate.

The library is named after a hash of the C source, the flags and the CasADi version, so a team
seen before (the same link lengths, N, horizon) loads in milliseconds in any process, and
workers that compile the same function at once cannot collide (each writes its own temporary
file and renames it into place). Cache folder: ``$NPD_MPC_CACHE``, else
``$XDG_CACHE_HOME/npd_mpc`` or ``~/.cache/npd_mpc``; it keeps the ``MAX_FILES`` most recent
libraries (about 70 kB each).

Compiling a new team's functions takes ~1.5 s of CPU, which a control loop earns back after a few
thousand steps (a few minutes at 0.1 s), a batch run of a few hundred steps never: inside
:func:`suspended` (every batch run) the virtual machine runs unless ``NPD_MPC_JIT=1`` asks for
compilation. ``NPD_MPC_JIT=0`` turns it off everywhere.

When no compiler works, :func:`compiled` returns the function unchanged (the virtual machine:
slower, the same numbers) and says why once, as a warning; :func:`status` tells which it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import casadi as ca

__all__ = ["cache_dir", "compiled", "enabled", "status", "suspended"]

FLAGS = ("-O1", "-fPIC", "-shared")
#: longest a compilation may take [s] before the virtual machine is used instead
TIMEOUT = 120.0
#: libraries the cache keeps (the least recently written go first)
MAX_FILES = 2000

_loaded: dict[str, ca.Function] = {}
_state = {"compiled": 0, "cached": 0, "failed": 0, "reason": ""}
_suspended = [0]


def enabled() -> bool:
    """Whether :func:`compiled` compiles: ``NPD_MPC_JIT`` = 0 / false / no / off: never;
    1 / true / yes / on: always; unset: except inside :func:`suspended`."""
    env = os.environ.get("NPD_MPC_JIT", "").strip().lower()
    if env in ("0", "false", "no", "off"):
        return False
    if env in ("1", "true", "yes", "on"):
        return True
    return not _suspended[0]


@contextlib.contextmanager
def suspended() -> Iterator[None]:
    """No compilation inside (unless ``NPD_MPC_JIT=1``): for runs too short to earn it back,
    such as a batch's."""
    _suspended[0] += 1
    try:
        yield
    finally:
        _suspended[0] -= 1


def _prune(folder: Path) -> None:
    """Keep the ``MAX_FILES`` most recently written libraries of ``folder``."""
    try:
        libs = sorted(folder.glob("*.so"), key=lambda p: p.stat().st_mtime)
        for old in libs[: max(len(libs) - MAX_FILES, 0)]:
            old.unlink(missing_ok=True)
    except OSError:  # another process pruned first, or a read-only folder: nothing to do
        pass


def cache_dir() -> Path:
    """The folder of the compiled libraries (created when needed)."""
    env = os.environ.get("NPD_MPC_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "npd_mpc"


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or (cc if os.path.isfile(cc) else None)
    return shutil.which("gcc") or shutil.which("cc")


def status() -> dict[str, object]:
    """Functions compiled / loaded from the cache / left to the virtual machine in this
    process, and why the last one was left (empty if none)."""
    return dict(_state)


def _fail(reason: str, fn: ca.Function) -> ca.Function:
    if not _state["failed"]:
        warnings.warn(
            f"npd_mpc: CasADi functions run in CasADi's virtual machine ({reason}); results are "
            "the same, the MPC step is slower. Install a C compiler (gcc) or set CC to one; "
            "NPD_MPC_JIT=0 silences this.",
            RuntimeWarning,
            stacklevel=3,
        )
    _state["failed"] = int(_state["failed"]) + 1  # type: ignore[call-overload]
    _state["reason"] = reason
    return fn


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to C and loaded (see the module docstring), or ``fn`` itself when
    compilation is off or fails."""
    if not enabled():
        return fn
    try:
        cg = ca.CodeGenerator(fn.name(), {"with_header": False})
        cg.add(fn)
        source = cg.dump()
    except Exception as e:  # a function CasADi cannot generate code for
        return _fail(f"no C code for {fn.name()}: {e}", fn)
    key = hashlib.sha256(
        "\0".join([source, " ".join(FLAGS), str(getattr(ca, "__version__", ""))]).encode()
    ).hexdigest()[:20]
    hit = _loaded.get(key)
    if hit is not None:
        return hit
    folder = cache_dir()
    lib = folder / f"{fn.name()}_{key}.so"
    if lib.is_file():
        try:
            out = ca.external(fn.name(), str(lib))
            _loaded[key] = out
            _state["cached"] = int(_state["cached"]) + 1  # type: ignore[call-overload]
            return out
        except Exception:  # a damaged file: compile again below
            pass
    cc = _compiler()
    if cc is None:
        return _fail("no C compiler found (gcc, cc or $CC)", fn)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = Path(tmp) / f"{fn.name()}.c"
            src.write_text(source)
            out_tmp = Path(tmp) / lib.name
            run = subprocess.run(
                [cc, *FLAGS, "-o", str(out_tmp), str(src), "-lm"],
                capture_output=True, text=True, timeout=TIMEOUT, check=False,
            )
            if run.returncode != 0:
                msg = (run.stderr or run.stdout).strip().splitlines()
                return _fail(f"{cc} failed: {msg[0] if msg else run.returncode}", fn)
            os.replace(out_tmp, lib)
        _prune(folder)
        out = ca.external(fn.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError) as e:
        return _fail(f"compiling {fn.name()} failed: {e}", fn)
    _loaded[key] = out
    _state["compiled"] = int(_state["compiled"]) + 1  # type: ignore[call-overload]
    return out
