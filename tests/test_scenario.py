"""Scenario files: schema, built-ins, round trip, rotation, and the corpus of broken files."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npd_mpc.cli import main
from npd_mpc.errors import ScenarioError
from npd_mpc.scenario import (
    STRATEGY_KINDS,
    Scenario,
    list_builtin_scenarios,
    load_scenario,
    rotate_scenario,
)

ROOT = Path(__file__).resolve().parents[1]
_ENTRY = "import sys; from npd_mpc.cli import main; sys.exit(main())"  # as the console script
BROKEN = sorted((Path(__file__).parent / "broken_scenarios").glob("*.toml"))

ISSUE_EXAMPLE = """\
name = "thesis-reconfiguration"
duration = 14.0
dt = 0.01
control_period = 0.05
[team]
link_lengths = [[1.0, 0.8], [1.0, 0.8], [1.0, 0.8]]
q0 = [[-1.5622, 0.2469, 0.0, 0.6, -1.0],
      [-1.9952, -0.5031, 0.0, 0.6, -1.0],
      [-1.1292, -0.5031, 0.0, 0.6, -1.0]]
platform_radius = 0.35
platform_height = 0.3
arm_height = 0.6
link_radius = 0.05
object_radius = 0.45
object_bottom = 0.5
object_top = 0.8
[command]
velocity = [1.0, 0.0]
[[obstacles]]
shape = "cylinder"
center = [8.0, 0.25]
radius = 0.2
height = 0.1
[strategy]
kind = "reconfiguration"
gamma = 2.0
eps1 = 1e-3
eps2 = 1e-2
mu = 0.3
margin = 0.05
"""


def _minimal(kind: str) -> dict:
    return {
        "name": "m", "duration": 1.0,
        "team": {"link_lengths": [[1.0, 0.8], [1.0, 0.8]],
                 "q0": [[0, 0, 0, 0.6, -1.0], [0, 1.5, 0, 0.6, -1.0]]},
        "command": {"velocity": [1.0, 0.0]},
        "strategy": {"kind": kind},
    }


def test_issue_example_loads_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "example.toml"
    path.write_text(ISSUE_EXAMPLE)
    sc = load_scenario(path)
    assert sc.n_robots == 3
    assert sc.q0_array().shape == (15,)
    assert sc.strategy.kind == "reconfiguration" and sc.strategy.eps1 == 1e-3
    assert sc.obstacles[0].radius == 0.2 and sc.obstacles[0].height == 0.1
    np.testing.assert_array_equal(sc.command_velocity(), [1.0, 0.0])
    # the shipped built-in is the same scenario (plus comments)
    assert load_scenario("thesis-reconfiguration") == sc


def test_builtins_listed_load_and_round_trip(tmp_path: Path) -> None:
    names = list_builtin_scenarios()
    assert {"thesis-reconfiguration", "thesis-potential", "thesis-offset", "thesis-swing"} <= set(
        names)
    for name in names:
        sc = load_scenario(name)
        path = tmp_path / f"{name}.toml"
        path.write_text(sc.to_toml())
        assert load_scenario(path) == sc, name
        world = sc.build_world()
        assert len(world.obstacles) == len(sc.obstacles)
        assert sc.team_geometry().robots[0].platform_radius == sc.team.platform_radius


def test_top_level_scenarios_match_the_packaged_ones() -> None:
    packaged = {p.name: p.read_bytes()
                for p in (ROOT / "src" / "npd_mpc" / "scenarios").glob("*.toml")}
    top = {p.name: p.read_bytes() for p in (ROOT / "scenarios").glob("*.toml")}
    assert packaged == top, "keep scenarios/ and src/npd_mpc/scenarios/ identical (copy the files)"


@pytest.mark.parametrize("kind", STRATEGY_KINDS)
def test_a_strategy_table_with_only_kind_is_valid(kind: str) -> None:
    sc = Scenario.model_validate(_minimal(kind))
    assert sc.strategy.kind == kind


def test_with_strategy_uses_the_new_kinds_defaults_and_keeps_margin() -> None:
    data = _minimal("reconfiguration")
    data["strategy"] = {"kind": "reconfiguration", "margin": 0.2, "gamma": 5.0}
    sc = Scenario.model_validate(data)
    pot = sc.with_strategy("potential")
    assert pot.strategy.kind == "potential" and pot.strategy.margin == 0.2
    assert pot.strategy.influence == 1.0
    assert sc.with_strategy("reconfiguration") is sc
    auto = sc.with_strategy("auto")
    assert auto.strategy.gamma == 5.0 and auto.strategy.margin == 0.2
    assert auto.strategy.fallback == "offset"
    assert sc.with_strategy("mpc").strategy.margin == 0.2
    with pytest.raises(ScenarioError, match="unknown strategy kind"):
        sc.with_strategy("fly")


def test_rotate_scenario_turns_positions_headings_and_obstacles() -> None:
    sc = load_scenario("thesis-reconfiguration")
    rot = rotate_scenario(sc, math.pi / 2)
    np.testing.assert_allclose(rot.command_velocity(), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rot.obstacles[0].center, [-0.25, 8.0], atol=1e-12)
    q, qr = sc.q0_array().reshape(3, 5), rot.q0_array().reshape(3, 5)
    np.testing.assert_allclose(qr[:, 0], -q[:, 1], atol=1e-12)
    np.testing.assert_allclose(qr[:, 1], q[:, 0], atol=1e-12)
    np.testing.assert_allclose(qr[:, 2], q[:, 2] + math.pi / 2, atol=1e-12)
    np.testing.assert_array_equal(qr[:, 3:], q[:, 3:])


def test_unknown_name_lists_the_builtins() -> None:
    with pytest.raises(ScenarioError, match="thesis-reconfiguration"):
        load_scenario("no-such-scenario")


def _expected(path: Path) -> str:
    first = path.read_text().splitlines()[0]
    assert first.startswith("# expect: "), f"{path.name}: first line must be '# expect: FIELD'"
    return first[len("# expect: "):]


@pytest.mark.parametrize("path", BROKEN, ids=[p.stem for p in BROKEN])
def test_broken_file_gives_one_line_naming_file_and_field(
        path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["run", str(path), "--out", "unused-never-written"])
    err = capsys.readouterr().err
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("npd-mpc: error: ")
    assert path.name in lines[0]
    assert _expected(path) in lines[0], lines[0]
    assert not Path("unused-never-written").exists()


def test_broken_corpus_covers_the_issue_cases() -> None:
    stems = {p.stem for p in BROKEN}
    for case in ("syntax_error", "missing_duration", "wrong_type_duration", "negative_radius",
                 "q0_row_of_four", "q0_rows_mismatch", "unknown_strategy", "unknown_field_typo"):
        assert case in stems


def test_real_cli_subprocess_exit_status_and_single_line() -> None:
    path = Path(__file__).parent / "broken_scenarios" / "q0_row_of_four.toml"
    proc = subprocess.run([sys.executable, "-c", _ENTRY, "feasibility", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "team.q0[1]" in proc.stderr and "Traceback" not in proc.stderr


def test_every_feature_round_trips_through_toml(tmp_path: Path) -> None:
    data = _minimal("auto")
    data["team"]["robots"] = [{"platform_shape": "box", "platform_size": [0.6, 0.4]},
                              {"link_radius": 0.04}]
    data["team"]["object_shape"] = "box"
    data["command"].update(goal=[10.0, 1.0], waypoints=[[2.0, 0.0], [5.0, 1.0]])
    data["obstacles"] = [
        {"shape": "cylinder", "center": [5.0, 0.5], "radius": 0.3, "height": 0.1,
         "velocity": [0.0, -0.2]},
        {"shape": "box", "center": [8.0, -1.0], "size": [1.0, 0.5], "yaw": 0.3, "height": 2.0,
         "bottom": 0.4},
        {"shape": "polygon", "vertices": [[10, 0], [11, 0], [10.5, 1]], "height": 1.0},
    ]
    data["strategy"] = {"kind": "auto", "fallback": "potential", "gamma": 3.5, "eps1": 1e-5}
    sc = Scenario.model_validate(data)
    path = tmp_path / "all.toml"
    path.write_text(sc.to_toml())
    back = load_scenario(path)
    assert back == sc
    geo = back.team_geometry()
    assert geo.robots[0].platform_shape == "box" and geo.robots[1].link_radius == 0.04
    assert geo.robots[1].platform_radius == 0.35  # not overridden: the team's value
    world = back.build_world()
    assert len(world.obstacles) == 3 and world.obstacles[0].velocity == (0.0, -0.2)
    rot = rotate_scenario(back, 0.5)
    assert rot.obstacles[1].yaw == pytest.approx(0.8)
    np.testing.assert_allclose(rot.obstacles[2].vertices[0],
                               [10 * math.cos(0.5), 10 * math.sin(0.5)], atol=1e-12)
    np.testing.assert_allclose(rot.obstacles[0].velocity,
                               [0.2 * math.sin(0.5), -0.2 * math.cos(0.5)], atol=1e-12)


def test_every_settings_update_is_validated() -> None:
    """pydantic's model_copy(update=...) and assignment skip validation; ours do not."""
    from pydantic import ValidationError

    sc = load_scenario("thesis-reconfiguration")
    mpc = sc.with_strategy("mpc").strategy
    for bad in ({"horizon": -5}, {"horizon": True}, {"step": float("nan")}, {"horizn": 5}):
        with pytest.raises(ValidationError):
            mpc.model_copy(update=bad)
    with pytest.raises(ValidationError):
        mpc.horizon = -5
    with pytest.raises(ValidationError):
        sc.model_copy(update={"strategy": {"kind": "mpc", "horizon": -5}})
    with pytest.raises(ValidationError):
        sc.model_copy(update={"duration": True})
    assert sc.model_copy(update={"strategy": sc.strategy}) == sc  # a valid update passes
    ok = mpc.model_copy(update={"horizon": 7})
    assert ok.horizon == 7 and ok.step == mpc.step and "horizon" in ok.model_fields_set
    assert sc.model_copy(update={"duration": 3}).duration == 3.0  # integers are numbers


def test_step_and_memory_limits_can_be_changed(monkeypatch: pytest.MonkeyPatch) -> None:
    data = _minimal("potential")
    data.update(duration=100.0, dt=1e-4, control_period=1e-3)  # 1e6 plant steps
    assert Scenario.model_validate(data).dt == 1e-4
    monkeypatch.setenv("NPD_MPC_MAX_STEPS", "1e5")
    with pytest.raises(ValueError, match=r"1e\+06 plant steps, more than the limit of 100000"):
        Scenario.model_validate(data)
    monkeypatch.setenv("NPD_MPC_MAX_STEPS", "1e7")
    monkeypatch.setenv("NPD_MPC_MAX_MEMORY_MB", "50")
    with pytest.raises(ValueError, match=r"about 120 MB, more than the limit of 50 MB"):
        Scenario.model_validate(data)  # (6 N + 3) * 8 bytes * 1e6 steps, N = 2
    monkeypatch.setenv("NPD_MPC_MAX_MEMORY_MB", "-1")
    with pytest.raises(ValueError, match="NPD_MPC_MAX_MEMORY_MB='-1' must be a number > 0"):
        Scenario.model_validate(data)


def test_numbers_in_messages_are_numbers() -> None:
    from npd_mpc.scenario import scenario_from_dict

    data = _minimal("potential")
    data["duration"] = np.float64(-8.0)
    data["team"]["link_lengths"][0] = [np.float64(2e7), 0.8]
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(data, "gen")
    msg = str(e.value)
    assert "np.float64" not in msg and "got -8" in msg and "2e+07" not in msg
    data["duration"] = 1.0
    with pytest.raises(ScenarioError, match=r"link_lengths\[0\]\[0\].*got 2e\+07$"):
        scenario_from_dict(data, "gen")
