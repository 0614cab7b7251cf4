"""What every sub-command shares: ``--quiet`` / ``--verbose`` / ``--no-progress``, the logging
set-up of the package logger ``npd_mpc``, and printing that ``--quiet`` silences.

Output conventions: a command's *result* (a table, a summary, ``--json``) goes to stdout; log
messages and progress bars go to stderr. Progress bars are drawn only when stderr is a terminal
(never into a log file or a pipe) and never with ``--no-progress`` or ``--quiet``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

#: The package logger every module logs under (``logging.getLogger(__name__)`` in a module).
LOGGER = "npd_mpc"
_handler: logging.Handler | None = None


def add_common_options(parser: argparse.ArgumentParser) -> None:
    """Register ``-q/--quiet``, ``-v/--verbose`` and ``--no-progress`` on a sub-command."""
    g = parser.add_argument_group("output")
    g.add_argument("-q", "--quiet", action="store_true",
                   help="print only errors (the exit status tells the outcome); no progress bars")
    g.add_argument("-v", "--verbose", action="count", default=0,
                   help="log what is being done to stderr (-vv: debugging detail)")
    g.add_argument("--no-progress", action="store_true",
                   help="no progress bars (they are drawn only when stderr is a terminal)")


def add_settings_option(parser: argparse.ArgumentParser, what: str) -> None:
    """Register ``--set NAME=VALUE`` (repeatable): a strategy setting overridden for ``what``."""
    parser.add_argument(
        "--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
        help=f"set a strategy setting for {what}, e.g. --set step_max_iter=40 --set "
        "qp_solver=piqp (repeatable; VALUE as in TOML, a bare word is a string; a dotted NAME "
        "reaches a nested table such as guidance.max_routes)")


def parse_settings(items: list[str] | None) -> dict[str, Any]:
    """``["NAME=VALUE", ...]`` -> {name: value}, each VALUE read as a TOML value (``40``,
    ``1e-3``, ``true``, ``[1, 2]``, ``"text"``), a bare word as a string."""
    from ..errors import ConfigurationError
    from ..scenario.io import tomllib

    out: dict[str, Any] = {}
    for item in items or []:
        name, eq, text = item.partition("=")
        name, text = name.strip(), text.strip()
        if not eq or not name or not text:
            raise ConfigurationError(f"--set {item!r}: write NAME=VALUE, e.g. --set step_max_iter=40")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        out[name] = value
    return out


def configure(args: argparse.Namespace) -> None:
    """Set the package logger's level and stderr handler from ``args`` (until :func:`unconfigure`)
    and set ``args.progress``."""
    global _handler
    quiet = bool(getattr(args, "quiet", False))
    verbose = int(getattr(args, "verbose", 0) or 0)
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    unconfigure()
    _handler = logging.StreamHandler(sys.stderr)  # the stderr of this call (tests swap it)
    _handler.setFormatter(logging.Formatter(
        "npd-mpc: %(levelname)s: %(message)s" if verbose < 2
        else "npd-mpc: %(levelname)s: %(name)s: %(message)s"))
    logger = logging.getLogger(LOGGER)
    logger.addHandler(_handler)
    logger.setLevel(level)
    args.progress = progress_wanted(args)


def unconfigure() -> None:
    """Undo :func:`configure` (the package logger as a library leaves it)."""
    global _handler
    logger = logging.getLogger(LOGGER)
    if _handler is not None:
        logger.removeHandler(_handler)
        _handler = None
    logger.setLevel(logging.NOTSET)


def progress_wanted(args: argparse.Namespace, stream: Any = None) -> bool:
    """Progress bars only on a terminal, and never with ``--no-progress`` or ``--quiet``."""
    if getattr(args, "no_progress", False) or getattr(args, "quiet", False):
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced streams
        return False


def echo(args: argparse.Namespace, *lines: str) -> None:
    """Print ``lines`` to stdout unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        for line in lines:
            print(line)
