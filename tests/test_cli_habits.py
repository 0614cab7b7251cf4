"""Habits of the ecosystem on the command line: --quiet / --verbose / --no-progress everywhere,
logging under the ``npd_mpc`` logger, progress bars only on a terminal, ``run --json``,
``feasibility``'s exit status, and ``scenarios --show`` with a comment per field."""

from __future__ import annotations

import argparse
import io
import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from npd_mpc.cli import build_parser, main
from npd_mpc.cli.common import progress_wanted
from npd_mpc.scenario import Scenario, load_scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_ENTRY = "import sys; from npd_mpc.cli import main; sys.exit(main())"  # as the console script


def _short(tmp_path: Path, **changes: object) -> Path:
    data = load_scenario("thesis-offset").model_dump(mode="json")
    data.update(name="short", duration=0.3, **changes)
    path = tmp_path / "short.toml"
    path.write_text(Scenario.model_validate(data).to_toml())
    return path


def test_every_sub_command_takes_quiet_verbose_and_no_progress() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"run", "feasibility", "plan", "batch", "report", "scenarios"}
    for name, p in sub.choices.items():
        opts = {o for a in p._actions for o in a.option_strings}
        assert {"-q", "--quiet", "-v", "--verbose", "--no-progress"} <= opts, name


def test_progress_bars_only_on_a_terminal() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    ns = argparse.Namespace(no_progress=False, quiet=False)
    assert progress_wanted(ns, Tty()) is True
    assert progress_wanted(ns, io.StringIO()) is False  # a log file or a pipe
    assert progress_wanted(argparse.Namespace(no_progress=True, quiet=False), Tty()) is False
    assert progress_wanted(argparse.Namespace(no_progress=False, quiet=True), Tty()) is False


def test_batch_in_a_pipe_writes_no_progress_bar(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-c", _ENTRY, "batch", "--family", "corridor", "--count", "2",
         "--strategies", "potential", "--duration", "0.2", "--workers", "2", "--out",
         str(tmp_path / "b")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "\r" not in res.stderr and "run/s" not in res.stderr and "it/s" not in res.stderr
    assert res.stderr == ""  # nothing at all on stderr by default (no leaked-semaphore warning)
    assert "2 runs now" in res.stdout


def test_run_json_prints_only_the_metrics(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o"
    assert main(["run", str(_short(tmp_path)), "--json", "--no-figures", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    m = json.loads(printed)  # the whole of stdout is one JSON document
    assert m == json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "short" and m["success"] is True


def test_quiet_prints_nothing_and_verbose_logs_to_stderr(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = str(_short(tmp_path))
    assert main(["run", scen, "--no-figures", "--out", str(tmp_path / "q"), "-q"]) == 0
    q = capsys.readouterr()
    assert q.out == "" and q.err == ""
    assert main(["run", scen, "--no-figures", "--out", str(tmp_path / "v"), "-v"]) == 0
    v = capsys.readouterr()
    assert "SUCCESS" in v.out
    assert "npd-mpc: INFO: wrote" in v.err and "metrics.json" in v.err
    logger = logging.getLogger("npd_mpc")  # the CLI's set-up ends with the command
    assert logger.level == logging.NOTSET and not logger.handlers
    assert main(["scenarios", "-q"]) == 0  # a listing asked for is still a listing
    assert "thesis-offset" in capsys.readouterr().out


def test_feasibility_exit_status_is_the_verdict(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["feasibility", "thesis-reconfiguration"]) == 0
    assert "feasible: yes" in capsys.readouterr().out
    blocked = load_scenario("thesis-offset").model_dump(mode="json")
    blocked["strategy"] = {"kind": "reconfiguration"}  # the object itself is in the way
    path = tmp_path / "blocked.toml"
    path.write_text(Scenario.model_validate(blocked).to_toml())
    assert main(["feasibility", str(path), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["feasible"] is False
    assert main(["feasibility", str(tmp_path / "missing.toml")]) == 2
    capsys.readouterr()
    res = subprocess.run([sys.executable, "-c", _ENTRY, "feasibility", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert "0 feasible, 1 infeasible, 2 bad input" in " ".join(res.stdout.split())


def test_scenarios_show_comments_every_field_and_reads_back(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("thesis-reconfiguration", "wall"):
        assert main(["scenarios", "--show", name]) == 0
        text = capsys.readouterr().out
        lines = text.splitlines()
        keys = [i for i, line in enumerate(lines) if " = " in line and not line.startswith("#")]
        assert keys
        for i in keys:  # a comment line right above every key
            assert lines[i - 1].startswith("# "), lines[i - 1: i + 1]
        assert "# Plant RK4 integration step [s]." in lines
        assert load_scenario(name) == Scenario.model_validate(tomllib.loads(text))
    assert any("Number of prediction stages H." in line for line in lines)  # the MPC's own
