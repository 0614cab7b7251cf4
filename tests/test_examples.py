"""The scripts in examples/ and the README's Python blocks run (small durations and counts)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


def example(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_compare_strategies(capsys: pytest.CaptureFixture) -> None:
    rc = example("compare_strategies").main(
        ["--scenarios", "thesis-offset,thesis-reconfiguration", "--strategies",
         "offset,reconfiguration", "--duration", "3"])
    out = capsys.readouterr().out
    assert rc == 0
    assert out.count("thesis-offset ") >= 2 and "successes" in out


def test_offline_plan(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = example("offline_plan").main(["--duration", "2", "--out", str(tmp_path)])
    assert rc == 0 and "ok: True" in capsys.readouterr().out
    assert (tmp_path / "plan.csv").is_file() and (tmp_path / "plan.json").is_file()


def test_batch_and_report(tmp_path: Path) -> None:
    rc = example("batch_and_report").main(
        ["--out", str(tmp_path), "--count", "2", "--strategies", "offset,auto", "--duration", "3"])
    assert rc == 0
    runs = pd.read_csv(tmp_path / "runs.csv")
    assert len(runs) == 4 and set(runs.strategy) == {"offset", "auto"}
    assert "auto_choice" in runs.columns
    assert len(list((tmp_path / "figures").glob("*.png"))) == 4


def test_custom_world(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    fig = tmp_path / "custom.png"
    rc = example("custom_world").main(["--duration", "3", "--figure", str(fig)])
    out = capsys.readouterr().out
    assert rc == 0 and fig.stat().st_size > 5000
    assert "closest obstacle: 2 (MeshObstacle)" in out and "offset: completed" in out


def readme_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_python_blocks() -> None:
    assert len(readme_blocks()) >= 2


@pytest.mark.parametrize("k", range(len(readme_blocks())))
def test_readme_python_block_runs(k: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # blocks may write files (trajectory.csv)
    exec(compile(readme_blocks()[k], f"README.md python block {k}", "exec"), {})
