"""The scenarios a closed-loop analysis script runs: files, batch IDs and setting overrides.

``--scenario FILE`` (repeatable), ``--id FAMILY-sSEED-NNNN`` (a generated scenario of
:mod:`npd_mpc.families`, as ``npd-mpc batch`` makes it) and ``--set NAME=VALUE`` (a strategy
setting for every scenario); every scenario runs with mpc-osqp. Without ``--scenario`` and
``--id``: ``scenarios/bench-standard.toml``."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from npd_mpc import families
from npd_mpc.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """``--scenario``, ``--id`` and ``--set`` on ``ap``."""
    ap.add_argument("--scenario", action="append", default=[],
                    help="scenario file (repeatable; default: scenarios/bench-standard.toml "
                    "when no --id is given either)")
    ap.add_argument("--id", action="append", default=[], metavar="FAMILY-sS-NNNN",
                    help="a generated scenario by its batch ID, e.g. corridor-s0-0011 "
                    "(repeatable)")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                    help="a strategy setting for every scenario, e.g. --set guided=false")


def from_id(sid: str) -> Scenario:
    """The generated scenario of a batch ID such as ``corridor-s0-0011``."""
    m = re.fullmatch(r"(?P<family>.+)-s(?P<seed>\d+)-(?P<index>\d+)", sid.strip())
    if m is None:
        raise SystemExit(f"--id {sid!r}: write FAMILY-sSEED-INDEX, e.g. corridor-s0-0011")
    return families.generate(m["family"], int(m["seed"]), int(m["index"])).scenario()


def scenarios(args: argparse.Namespace) -> list[Scenario]:
    """The mpc-osqp scenarios ``args`` name (raises :class:`npd_mpc.errors.NpdMpcError` for a
    broken file or setting, :class:`SystemExit` for a malformed ``--id`` or ``--set``)."""
    paths = args.scenario or ([] if args.id else [str(ROOT / "scenarios" / "bench-standard.toml")])
    try:
        over = dict(item.split("=", 1) for item in args.settings)
    except ValueError:
        raise SystemExit("--set: write NAME=VALUE, e.g. --set guided=false") from None
    out = [load_scenario(p) for p in paths] + [from_id(sid) for sid in args.id]
    return [s.with_strategy("mpc-osqp").with_settings(over) for s in out]
