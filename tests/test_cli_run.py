"""``npd-mpc run`` / ``scenarios`` end to end: files, metrics, CSV layout, default output dir."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from npd_mpc.cli import main
from npd_mpc.scenario import load_scenario

METRIC_KEYS = {"scenario", "strategy", "success", "collided", "min_clearance", "max_grasp_error",
               "max_object_path_error", "min_X", "final_time", "wall_time", "feasibility"}


def test_run_writes_metrics_trajectory_and_figures(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rec"
    assert main(["run", "thesis-reconfiguration", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "SUCCESS" in printed
    assert len(printed.strip().splitlines()) == 4  # where things went + 3-line summary
    for name in ("metrics.json", "trajectory.csv", "snapshots.png", "timeseries.png"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(m)
    assert m["scenario"] == "thesis-reconfiguration" and m["strategy"] == "reconfiguration"
    assert m["success"] is True and m["collided"] is False
    assert m["final_time"] == pytest.approx(14.0, abs=0.011)
    with (out / "trajectory.csv").open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:6] == ["t", "x1", "y1", "phi1", "alpha1", "beta1"]
    assert header[-8:] == ["ux", "uy", "ur1", "ur2", "ur3", "ut1", "ut2", "ut3"]
    assert len(header) == 1 + 15 + 8
    assert len(rows) - 1 == pytest.approx(14.0 / 0.05 + 1, abs=1)  # one row per control period
    assert float(rows[1][header.index("ux")]) == 1.0
    assert (out / "scenario.toml").read_text() == load_scenario("thesis-reconfiguration").to_toml()


def test_strategy_override_default_out_dir_and_animation(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    data = load_scenario("thesis-offset").model_dump(mode="json")
    data["duration"] = 0.3  # 31 frames: the GIF writer costs ~0.1 s per frame
    data["name"] = "short"
    from npd_mpc.scenario import Scenario

    (tmp_path / "short.toml").write_text(Scenario.model_validate(data).to_toml())
    assert main(["run", "short.toml", "--strategy", "potential", "--animate"]) == 0
    out = tmp_path / "out" / "short-potential"
    m = json.loads((out / "metrics.json").read_text())
    assert m["strategy"] == "potential"
    assert (out / "animation.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    capsys.readouterr()


def test_failed_run_exits_1_and_records_why(tmp_path: Path) -> None:
    data = load_scenario("thesis-offset").model_dump(mode="json")
    data["strategy"] = {"kind": "reconfiguration"}  # the object itself is in the way
    from npd_mpc.scenario import Scenario

    path = tmp_path / "blocked.toml"
    path.write_text(Scenario.model_validate(data).to_toml())
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-figures"]) == 1
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["status"] == "infeasible" and m["success"] is False


def test_scenarios_lists_the_builtins(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("thesis-reconfiguration", "thesis-potential", "thesis-offset", "thesis-swing"):
        assert name in out
    assert main(["scenarios", "--show", "thesis-swing"]) == 0
    assert 'name = "thesis-swing"' in capsys.readouterr().out


def test_unknown_strategy_override_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "thesis-reconfiguration", "--strategy", "hover"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--strategy hover" in err[0] and "reconfiguration" in err[0]
