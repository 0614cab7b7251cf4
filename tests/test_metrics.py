"""Success means arrival (issue 12, item 6): one definition for every strategy, the ``stalled``
status, the arrival tolerance of the scenario's ``[command]``, and the controller's own reason
when it ends a run."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from npd_mpc.batch import BatchConfig, run_batch
from npd_mpc.cli import main
from npd_mpc.errors import ScenarioError
from npd_mpc.metrics import GRASP_TOLERANCE, judge_run, run_metrics
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario, scenario_from_dict
from npd_mpc.simulate import ConstantInput, Controller, simulate
from npd_mpc.team import Team

THESIS_Q0 = np.array([-1.5622, 0.2469, 0.0, 0.6, -1.0, -1.9952, -0.5031, 0.0, 0.6, -1.0,
                      -1.1292, -0.5031, 0.0, 0.6, -1.0])


def _team() -> Team:
    return Team([(1.0, 0.8)] * 3)


def _drive(speed: float, duration: float = 5.0):
    """u_x = speed for ``duration``: the object moves speed * duration along +x (exact modes)."""
    return simulate(_team(), THESIS_Q0, ConstantInput(np.r_[speed, np.zeros(7)]), duration)


def test_wall_potential_is_stalled_short_of_its_travel(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """The potential field stops in front of the wall (box face at x = 2.8 m; the object starts
    at x = -1.56 m): it cannot make 8 m of travel, so the run fails as ``stalled``."""
    code = main(["run", "wall", "--strategy", "potential", "--out", str(tmp_path / "w"),
                 "--no-figures"])
    out = capsys.readouterr().out
    assert code == 1
    assert "wall / potential: FAILED (stalled: 6.5 m short of the commanded 8 m travel" in out
    m = json.loads((tmp_path / "w" / "metrics.json").read_text())
    assert m["success"] is False and m["status"] == "stalled" and not m["collided"]
    assert m["simulator_status"] == "completed"
    a = m["arrival"]
    assert a["required"] == pytest.approx(8.0) and a["tolerance"] == pytest.approx(1.6)  # 20 %
    # the object's centroid cannot pass the wall's face minus the object radius
    assert -1.0 < a["progress"] < 2.8 - 0.45 + 1.5622
    assert 8.0 - a["progress"] == pytest.approx(6.5, abs=0.05)


def test_arrival_tolerance_comes_from_the_command_table() -> None:
    data = load_scenario("wall").model_dump(mode="json")
    data["command"]["arrival_tolerance"] = 7.0  # [m]: 1.5 m of progress is then enough
    m = run_scenario(Scenario.model_validate(data), "potential", figures=False).metrics
    assert m["success"] is True and m["arrival"]["tolerance"] == 7.0
    data["command"]["arrival_tolerance"] = -1.0
    with pytest.raises(ScenarioError, match=r"command\.arrival_tolerance"):
        scenario_from_dict(data)


def test_velocity_command_arrives_within_the_tolerance() -> None:
    res = _drive(1.0)  # 5 m along +x, exactly
    v = judge_run(res, [1.0, 0.0], 5.0)
    assert v.success and v.status == "completed" and v.progress == pytest.approx(5.0, abs=1e-9)
    # commanded 1 m/s but the controller drove 0.5 m/s: 2.5 m short of 5 m (default tol 1 m)
    slow = _drive(0.5)
    v = judge_run(slow, [1.0, 0.0], 5.0)
    assert not v.success and v.status == "stalled" and v.tolerance == pytest.approx(1.0)
    assert v.reason.startswith("2.5 m short of the commanded 5 m travel")
    assert judge_run(slow, [1.0, 0.0], 5.0, arrival_tolerance=2.6).success
    assert judge_run(_drive(0.81), [1.0, 0.0], 5.0).success  # 0.95 m short: within 1 m
    # progress is along the commanded direction: 5 m along +x is 0 m along +y
    assert judge_run(res, [0.0, 1.0], 5.0).status == "stalled"


def test_goal_command_needs_the_final_distance_within_the_tolerance() -> None:
    res = _drive(1.0)
    pc0 = res.object_path()[0]
    assert judge_run(res, [1.0, 0.0], 5.0, goal=pc0 + [5.0, 0.05]).success  # 5 cm < 0.1 m
    v = judge_run(res, [1.0, 0.0], 5.0, goal=pc0 + [6.0, 0.0])
    assert v.status == "stalled" and "ended 1.00 m from the goal" in v.reason
    assert judge_run(res, [1.0, 0.0], 5.0, goal=pc0 + [6.0, 0.0], arrival_tolerance=1.01).success


def test_grasp_error_above_the_tolerance_fails_the_run() -> None:
    res = _drive(1.0)
    ge = res.grasp_error.copy()
    ge[100] = 10 * GRASP_TOLERANCE
    v = judge_run(dataclasses.replace(res, grasp_error=ge), [1.0, 0.0], 5.0)
    assert not v.success and v.status == "grasp_lost" and "t = 1.000 s" in v.reason


class _StopsEarly(Controller):
    name = "stopper"

    def __call__(self, t: float, q: np.ndarray) -> np.ndarray:
        if t >= 1.0 - 1e-9:
            self.done, self.done_reason = True, "path blocked (stand-in)"
        return np.r_[1.0, np.zeros(7)]


def test_a_controller_that_ends_the_run_gives_its_reason() -> None:
    res = simulate(_team(), THESIS_Q0, _StopsEarly(), 5.0)
    assert res.status == "stopped" and res.final_time == pytest.approx(1.05)
    assert res.reason == "controller stopper finished at t = 1.050 s: path blocked (stand-in)"
    m = run_metrics(res, "x", "stopper", [1.0, 0.0], 5.0)
    assert m["status"] == "stalled" and m["simulator_status"] == "stopped"
    assert m["reason"].endswith("; controller stopper finished at t = 1.050 s: path blocked "
                                "(stand-in)")
    # ending early after arriving is a success
    goal = res.object_path()[-1]
    assert run_metrics(res, "x", "stopper", [1.0, 0.0], 5.0, goal=goal)["success"] is True


def test_mpc_safe_stop_prints_the_controllers_reason(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    assert main(["run", "wall", "--out", str(tmp_path / "m"), "--no-figures"]) == 1
    first = capsys.readouterr().out.splitlines()[1]
    assert first.startswith("wall / mpc: FAILED (stalled: ")
    assert "finished at t = " in first and ": path blocked: " in first


def _stalled_run(scenario: Any, strategy: str) -> dict[str, Any]:
    stalled = strategy == "potential"
    return {"scenario": scenario.name, "strategy": strategy, "success": not stalled,
            "collided": False, "status": "stalled" if stalled else "completed",
            "reason": "1.0 m short of the commanded 8 m travel" if stalled else "",
            "min_clearance": 0.2, "max_grasp_error": 1e-12, "max_object_path_error": 0.0,
            "min_X": 0.5, "final_time": scenario.duration, "wall_time": 0.001}


def test_batch_report_counts_stalled_runs(tmp_path: Path) -> None:
    run_batch(BatchConfig(families="all", count=4, seed=2, strategies=("potential", "offset"),
                          out=tmp_path, workers=0, progress=False), _stalled_run)
    assert main(["report", str(tmp_path), "--no-figures"]) == 0
    text = (tmp_path / "summary.md").read_text()
    table = text[text.index("Why unsuccessful runs failed"):]
    assert "stalled = ran without contact but did not arrive" in table
    header, _, row = [ln for ln in table.splitlines() if ln.startswith("|")][:3]
    assert "stalled" in header and row.startswith("| potential") and "| 4 |" in row
