"""The ``npd-mpc`` command line.

Each sub-command lives in its own module of this package and exposes
``add_parser(subparsers) -> None`` that registers it (with ``set_defaults(func=...)``); the
function receives the parsed ``argparse.Namespace`` and returns the exit status.

Every sub-command also takes ``-q/--quiet``, ``-v/--verbose`` and ``--no-progress``
(:mod:`.common`). Every error the package raises on purpose (:class:`npd_mpc.errors.NpdMpcError`)
and every ``OSError`` (a disk that is full or read-only, a path that cannot be made) is printed as
one line ``npd-mpc: error: ...`` with exit status 2 — never a traceback for a user mistake.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ..errors import NpdMpcError
from ..outputs import short_path
from .common import add_common_options, configure, unconfigure

#: Sub-command modules, in the order ``npd-mpc --help`` lists them.
COMMAND_MODULES = ("run", "feasibility", "plan", "batch", "report", "scenarios")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available sub-command registered."""
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="npd-mpc",
        description="Cooperative grasping and obstacle avoidance for teams of nonholonomic "
        "mobile manipulators (NPD, thesis strategies, MPC).",
    )
    parser.add_argument("--version", action="version", version=f"npd-mpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"{__name__}.{name}":
                continue  # not built yet
            raise
        mod.add_parser(sub)
    for command in sub.choices.values():
        add_common_options(command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``npd-mpc`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    configure(args)
    try:
        return int(args.func(args) or 0)
    except NpdMpcError as e:
        print(f"npd-mpc: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # the environment, not the code: full or read-only disk, missing path
        where = f"{short_path(e.filename)}: " if e.filename else ""
        print(f"npd-mpc: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("npd-mpc: interrupted", file=sys.stderr)
        return 130
    finally:
        unconfigure()


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split("\n"))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
