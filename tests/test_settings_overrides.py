"""``--set NAME=VALUE`` on ``run``, ``plan`` and ``batch``: a strategy setting overridden without
editing a scenario file; typed as TOML, validated as a ``[strategy]`` table, part of a batch's
identity and of the command line its report reconstructs."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from npd_mpc.batch import BatchConfig, BatchStore, plan_tasks, run_batch
from npd_mpc.cli import main
from npd_mpc.cli.common import parse_settings
from npd_mpc.errors import BatchError, ConfigurationError, ScenarioError
from npd_mpc.report import batch_command
from npd_mpc.scenario import load_scenario, scenario_from_dict
from npd_mpc.scenario.io import tomllib


def test_values_are_read_as_toml_and_a_bare_word_is_a_string() -> None:
    got = parse_settings(["step_max_iter=40", "osqp_eps = 1e-3", "guided=false",
                          "qp_solver=piqp", 'name="a b"', "weights=[1, 2.5]"])
    assert got == {"step_max_iter": 40, "osqp_eps": 1e-3, "guided": False, "qp_solver": "piqp",
                   "name": "a b", "weights": [1, 2.5]}
    assert type(got["step_max_iter"]) is int and type(got["osqp_eps"]) is float
    for bad in ("step_max_iter", "=3", "step_max_iter="):
        with pytest.raises(ConfigurationError, match="NAME=VALUE"):
            parse_settings([bad])


def test_a_scenario_takes_top_level_and_dotted_settings_validated() -> None:
    sc = load_scenario("bench-standard")
    assert sc.with_settings({}) is sc
    new = sc.with_settings({"step_max_iter": 40, "guidance.max_routes": 2})
    assert new.strategy.step_max_iter == 40 and new.strategy.guidance.max_routes == 2
    # the rest of the strategy and the scenario are the file's
    assert new.strategy.horizon == sc.strategy.horizon and new.obstacles == sc.obstacles
    assert sc.strategy.step_max_iter != 40  # the original is not changed
    with pytest.raises(ScenarioError, match="no setting 'step_maxiter'; did you mean step_max_iter"):
        sc.with_settings({"step_maxiter": 40})
    with pytest.raises(ScenarioError, match="greater than or equal to 10"):
        sc.with_settings({"step_max_iter": 4})
    with pytest.raises(ScenarioError, match="guidance.nope"):
        sc.with_settings({"guidance.nope": 1})
    with pytest.raises(ScenarioError, match="a value, not a table"):
        sc.with_settings({"step_max_iter.x": 1})


def test_run_applies_the_settings_and_records_them(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r"
    assert main(["run", "thesis-reconfiguration", "--set", "margin=0.0625", "--no-figures",
                 "--out", str(out)]) == 0
    ran = tomllib.loads((out / "scenario.toml").read_text())
    assert ran["strategy"]["kind"] == "reconfiguration" and ran["strategy"]["margin"] == 0.0625
    assert load_scenario("thesis-reconfiguration").strategy.margin != 0.0625
    capsys.readouterr()
    # a setting the strategy does not have: one line, exit 2, nothing run
    assert main(["run", "thesis-reconfiguration", "--set", "horizon=5",
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "strategy reconfiguration has no setting 'horizon'" in err[0]
    assert not (tmp_path / "x").exists()


def test_batch_tasks_get_the_settings_of_their_strategy_only() -> None:
    cfg = BatchConfig(families="small-hole", count=2, seed=3, strategies="mpc-osqp,potential",
                      workers=0, settings={"step_max_iter": 40, "margin": 0.07})
    _, tasks = plan_tasks(cfg)
    _, plain = plan_tasks(BatchConfig(families="small-hole", count=2, seed=3,
                                      strategies="mpc-osqp,potential", workers=0))
    for t, p in zip(tasks, plain):
        st = scenario_from_dict(t.data, t.scenario_id).with_strategy(t.strategy).strategy
        assert st.margin == 0.07
        if t.strategy == "mpc-osqp":
            assert st.step_max_iter == 40
        # only the strategy table changes
        assert {k: v for k, v in t.data.items() if k != "strategy"} == {
            k: v for k, v in p.data.items() if k != "strategy"}
    assert cfg.identity()["settings"] == {"margin": 0.07, "step_max_iter": 40}
    assert "settings" not in BatchConfig(families="small-hole", count=2, seed=3).identity()
    with pytest.raises(ConfigurationError, match="none of the strategies potential has"):
        BatchConfig(families="small-hole", count=2, seed=3, strategies="potential",
                    settings={"step_max_iter": 40})
    with pytest.raises(ScenarioError, match="greater than or equal to 10"):
        BatchConfig(families="small-hole", count=2, seed=3, strategies="mpc-osqp",
                    settings={"step_max_iter": 4})


def test_batch_settings_are_its_identity_and_its_report_command(tmp_path: Path) -> None:
    """guided = false reaches the runs (no guidance plan, the route 'free'; the default guided
    MPC plans once and follows the route 'line' here); a resume without the
    setting refuses, naming it; the report's command line reads back to the same settings."""
    out = tmp_path / "b"
    common = dict(families="small-hole", count=1, seed=3, strategies="mpc-osqp", out=out,
                  workers=0, duration=1.0, progress=False)
    run_batch(BatchConfig(**common, settings={"guided": False, "osqp_eps": 1e-3}))
    store = BatchStore(out / "batch.sqlite")
    try:
        row = store.rows()[0]
        inv = store.invocations()[-1]
    finally:
        store.close()
    m = json.loads(row["metrics"])
    assert row["outcome"] == "ok"
    assert m["guidance_time_ms"]["plans"] == 0 and m["mpc_route"]["final"] == "free"
    with pytest.raises(BatchError, match=r"--set guided=False,osqp_eps=0.001 \(stored\) vs "
                                         r"\(none\) \(now\)"):
        run_batch(BatchConfig(**common))
    words = shlex.split(batch_command(inv))
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    assert parse_settings(sets) == {"guided": False, "osqp_eps": 1e-3}
