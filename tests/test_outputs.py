"""Nothing is written outside the output folder, and a folder that cannot be written is a
one-line error before any work: names from data, ``--out``, ``run``, ``plan``, ``--write-scenarios``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from npd_mpc.cli import main
from npd_mpc.errors import OutputError
from npd_mpc.outputs import MAX_NAME_BYTES, prepare_output_dir, safe_file_name
from npd_mpc.scenario import Scenario, load_scenario

EVIL_NAMES = [
    "/tmp/x/absname",
    "../../../tmp/x/escaped",
    "a/../../b",
    "C:\\windows\\system32",
    "tab\tand\nnewline",
    "-rf --no-preserve-root",
    ".hidden",
    "x" * 5000,
    "é" * 3000,  # 2 bytes each in UTF-8
    "CON",
]


@pytest.mark.parametrize("name", EVIL_NAMES, ids=lambda n: repr(n[:20]))
def test_safe_file_name_is_one_harmless_component(name: str, tmp_path: Path) -> None:
    safe = safe_file_name(name)
    assert safe and "/" not in safe and "\\" not in safe and os.sep not in safe
    assert safe not in (".", "..") and not safe.startswith((".", "-"))
    assert all(c.isprintable() and not c.isspace() for c in safe)
    assert len(safe.encode("utf-8")) <= MAX_NAME_BYTES
    assert safe.upper() != "CON"
    target = (tmp_path / safe).resolve()  # stays inside, and the file system accepts it
    assert target.parent == tmp_path.resolve()
    target.write_text("ok")


def test_safe_file_name_keeps_plain_names_and_separates_long_ones() -> None:
    for plain in ("thesis-reconfiguration", "corridor-0-0007", "wall_2.5", "Mauer-ä"):
        assert safe_file_name(plain) == plain
    a, b = "y" * 300 + "a", "y" * 300 + "b"
    assert safe_file_name(a) != safe_file_name(b)  # the cut names end with a hash of the full one
    for nothing in ("..", "../..//", "...", " \t"):
        with pytest.raises(OutputError, match="no letters or digits"):
            safe_file_name(nothing)


def _write(tmp_path: Path, name: str, **changes: Any) -> Path:
    data = load_scenario("thesis-offset").model_dump(mode="json")
    data.update(name=name, duration=0.2, **changes)
    path = tmp_path / "evil.toml"
    path.write_text(Scenario.model_validate(data).to_toml())
    return path


def _files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("name", ["/tmp/npd-mpc-test-x/absname", "../../../npd-mpc-escaped",
                                  "x" * 5000])
def test_run_default_output_stays_in_out(name: str, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "a" / "b" / "c" / "work"
    work.mkdir(parents=True)
    scen = _write(tmp_path, name)
    monkeypatch.chdir(work)
    before = _files_under(tmp_path)
    assert main(["run", str(scen), "--no-figures"]) == 0
    capsys.readouterr()
    new = _files_under(tmp_path) - before
    assert new and all((work / "out") in p.parents for p in new), sorted(map(str, new))
    (folder,) = {p.parent for p in new}
    assert folder.parent == work / "out"  # one folder directly under out/
    assert not Path("/tmp/npd-mpc-test-x").exists()


def test_plan_default_output_stays_in_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """The folder ``plan`` derives from the name (the MPC plan itself is replaced by a stand-in
    that records where it was asked to write)."""
    import npd_mpc.mpc.plan as plan_mod

    seen: list[Path] = []

    class Done:
        files: dict[str, Path] = {}
        ok = True

        def summary_lines(self) -> list[str]:
            return ["stand-in"]

    def fake_plan(sc: Any, solver: Any, out: Path, **kw: Any) -> Done:
        seen.append(Path(out))
        return Done()

    monkeypatch.setattr(plan_mod, "plan_scenario", fake_plan)
    work = tmp_path / "w"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["plan", str(_write(tmp_path, "../../escaped/" + "p" * 400))]) == 0
    capsys.readouterr()
    (out,) = seen
    assert out.parent == Path("out") and out.is_dir()
    assert len(out.name.encode()) <= 255 and "/" not in out.name


def test_write_scenarios_stays_in_its_folder(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "scen"
    assert main(["batch", "--family", "corridor", "--count", "2", "--write-scenarios",
                 str(d)]) == 0
    capsys.readouterr()
    assert sorted(p.parent for p in _files_under(tmp_path)) == [d, d]


def test_out_naming_a_file_is_one_line_before_simulating(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import npd_mpc.run as run_mod

    def no_simulation(*a: Any, **k: Any) -> None:
        raise AssertionError("simulated before checking the output folder")

    monkeypatch.setattr(run_mod, "simulate", no_simulation)
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for out in (afile, afile / "sub"):
        assert main(["run", "thesis-offset", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("npd-mpc: error: ") and "afile" in err[0], err
    assert afile.read_text() == "keep me"
    assert main(["run", "thesis-offset", "--out", str(tmp_path / ("n" * 5000))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "too long" in err[0].lower() and len(err[0]) < 400, err


def test_prepare_output_dir_refuses_a_read_only_folder(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders; tests/test_batch_reliability.py "
                    "covers a read-only mount")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="cannot write in this folder"):
            prepare_output_dir(ro)
    finally:
        ro.chmod(0o755)
