"""Output folders and file names: names taken from data are reduced to safe file names, and a
folder is checked to be writable before any work is done for it.

Every path the package derives from data (a scenario's ``name``, a scenario id) goes through
:func:`safe_file_name`, so nothing is written outside the chosen output folder; every output
folder goes through :func:`prepare_output_dir` before a run starts, so a mistake (a file in the
way, a read-only disk, a name too long) is a one-line :class:`~npd_mpc.errors.OutputError`
instead of a traceback after the work.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import unicodedata
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError

__all__ = ["MAX_NAME_BYTES", "prepare_output_dir", "safe_file_name", "short_path", "writing"]

#: Longest file name :func:`safe_file_name` returns, in UTF-8 bytes (file systems allow 255; the
#: margin leaves room for suffixes such as ``-reconfiguration`` or ``-plan-osqp``).
MAX_NAME_BYTES = 120
_UNSAFE = re.compile(r"[^\w.+-]+")  # \w: Unicode letters, digits and "_"
_WINDOWS_RESERVED = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(1, 10)),
                     *(f"LPT{i}" for i in range(1, 10))}


def safe_file_name(name: str, what: str = "name") -> str:
    """``name`` reduced to one safe path component.

    Path separators, ``..``, control characters, white space and other punctuation become ``-``;
    leading dots and dashes are dropped (no hidden files, no options); a name longer than
    :data:`MAX_NAME_BYTES` is cut and ends with 8 hex digits of its SHA-256, so different long
    names stay different. A name with nothing usable left raises
    :class:`~npd_mpc.errors.OutputError` (``what`` names it in the message).
    """
    text = unicodedata.normalize("NFC", str(name))
    safe = _UNSAFE.sub("-", text).strip("-")
    safe = re.sub(r"\.{2,}", ".", safe).lstrip(".-").rstrip(".")
    if not safe:
        raise OutputError(
            f"{what} {_shown(name)} has no letters or digits to make a file name from; "
            "rename it or give the output folder with --out DIR")
    if safe.split(".")[0].upper() in _WINDOWS_RESERVED:
        safe = "_" + safe
    if len(safe.encode("utf-8")) > MAX_NAME_BYTES:
        digest = hashlib.sha256(text.encode("utf-8")).hexdigest()[:8]
        cut = safe.encode("utf-8")[: MAX_NAME_BYTES - 9].decode("utf-8", "ignore").rstrip(".-")
        safe = f"{cut}-{digest}"
    return safe


def short_path(path: str | os.PathLike[str], limit: int = 240) -> str:
    """``path`` as text, shortened in the middle beyond ``limit`` characters (for messages)."""
    s = str(path)
    return s if len(s) <= limit else f"{s[: limit // 2]}...{s[-(limit // 2 - 3):]}"


def _shown(name: str, limit: int = 40) -> str:
    r = repr(str(name))
    return r if len(r) <= limit else r[: limit - 4] + "...'"


def prepare_output_dir(path: str | os.PathLike[str], option: str = "--out DIR") -> Path:
    """Create the folder ``path`` (and its parents) and check that a file can be written in it;
    returns it as a :class:`~pathlib.Path`. Raises :class:`~npd_mpc.errors.OutputError` (one line,
    naming ``option`` as the fix) when a file is in the way, the folder cannot be created, or it
    is not writable."""
    p = Path(path)
    shown = short_path(p)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{shown}: exists and is not a folder; choose another {option}")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{shown}: a part of this path is a file, not a folder; choose another "
                          f"{option}") from None
    except OSError as e:
        raise OutputError(f"{shown}: cannot create the folder ({_reason(e)}); choose another "
                          f"{option}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".npd-mpc-write-check-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{shown}: cannot write in this folder ({_reason(e)}); fix its "
                          f"permissions or choose another {option}") from None
    return p


@contextmanager
def writing(folder: str | os.PathLike[str]) -> Iterator[None]:
    """Turn an ``OSError`` raised while writing into ``folder`` (disk full, removed, read-only)
    into a one-line :class:`~npd_mpc.errors.OutputError` naming the file."""
    try:
        yield
    except OutputError:
        raise
    except OSError as e:
        where = short_path(e.filename) if e.filename else short_path(folder)
        raise OutputError(f"{where}: cannot write ({_reason(e)}); free space or fix the "
                          "permissions, then run again") from None


def _reason(e: OSError) -> str:
    return e.strerror or type(e).__name__
