"""The public API: names, light imports, DataFrames, compare, plot axes, missing extras, and the
snapshots' view of a large world."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

import npd_mpc as npd  # noqa: E402
from npd_mpc.cli import main  # noqa: E402
from npd_mpc.errors import ConfigurationError, ScenarioError  # noqa: E402
from npd_mpc.extras import require  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def short(name: str, duration: float = 3.0) -> npd.Scenario:
    sc = npd.load_scenario(name)
    return npd.Scenario.model_validate(sc.model_dump() | {"duration": duration})


def test_every_public_name_resolves_and_is_documented() -> None:
    doc = npd.__doc__ or ""
    for name in npd.__all__:
        assert getattr(npd, name) is not None, name
    for name in ("load_scenario", "run_scenario", "plan_scenario", "build_controller",
                 "feasibility_test", "compare", "MeshObstacle"):
        assert f":func:`{name}`" in doc or f":class:`{name}`" in doc, name
    with pytest.raises(AttributeError):
        npd.no_such_name  # noqa: B018


def test_import_is_light() -> None:
    code = ("import sys, npd_mpc; heavy = [m for m in ('pandas', 'pyarrow', 'dask', 'distributed',"
            " 'matplotlib', 'trimesh', 'fcl', 'pydantic') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_simulation_result_to_dataframe() -> None:
    out = npd.run_scenario(short("thesis-reconfiguration"))
    res = out.result
    df = res.to_dataframe()
    n = res.team.n_robots
    assert len(df) == len(res.t)
    assert list(df.columns[:6]) == ["t", "x1", "y1", "phi1", "alpha1", "beta1"]
    np.testing.assert_array_equal(df[f"beta{n}"].to_numpy(), res.q[:, 5 * n - 1])
    np.testing.assert_array_equal(df[f"ut{n}"].to_numpy(), res.u[:, -1])
    np.testing.assert_array_equal(df["grasp_error"].to_numpy(), res.grasp_error)
    np.testing.assert_array_equal(df["X2"].to_numpy(), res.X[:, 1])
    assert "clearance" in df.columns
    row = out.to_dataframe()
    assert len(row) == 1 and row["success"].iloc[0] == out.metrics["success"]
    assert row["min_clearance"].iloc[0] == out.metrics["min_clearance"]


def test_compare_one_row_per_run() -> None:
    df = npd.compare([short("thesis-offset"), "thesis-potential"], "offset,potential",
                     duration=2.0)
    assert isinstance(df, pd.DataFrame) and len(df) == 4
    assert list(zip(df.scenario, df.strategy)) == [
        ("thesis-offset", "offset"), ("thesis-offset", "potential"),
        ("thesis-potential", "offset"), ("thesis-potential", "potential")]
    assert {"success", "min_clearance", "max_grasp_error", "final_time"} <= set(df.columns)
    assert (df.final_time <= 2.0 + 1e-9).all()
    with pytest.raises(ScenarioError, match="unknown strategy kind 'ofset'"):
        npd.compare("thesis-offset", ["ofset"])
    with pytest.raises(ScenarioError, match="duration"):
        npd.compare("thesis-offset", ["offset"], duration=-1.0)  # validated, not copied


def test_batch_store_to_dataframe(tmp_path: Path) -> None:
    from test_batch import standin_run

    from npd_mpc.batch import DB_NAME, BatchConfig, BatchStore, run_batch

    run_batch(BatchConfig(families="corridor", count=2, seed=1, strategies=("offset",),
                          out=tmp_path, workers=0, progress=False), standin_run)
    with BatchStore(tmp_path / DB_NAME) as store:
        df = store.to_dataframe()
    assert len(df) == 2 and {"scenario_id", "success", "corridor_width"} <= set(df.columns)


def test_plot_functions_draw_on_the_given_axes(tmp_path: Path) -> None:
    from npd_mpc import plots

    sc = short("thesis-reconfiguration")
    out = npd.run_scenario(sc)
    world = sc.build_world()
    fig, (a, b) = plt.subplots(2, 1)
    assert plots.plot_snapshots(out.result, sc, world, count=3, ax=a) is a
    assert a.patches and a.get_legend() is not None and not b.patches
    fig5, axes = plt.subplots(5, 1)
    assert plots.plot_timeseries(out.result, sc, world, axes=list(axes)) == list(axes)
    assert all(ax.get_lines() for ax in axes)
    with pytest.raises(ValueError, match="5 panels"):
        plots.plot_timeseries(out.result, sc, world, axes=list(axes)[:2])
    path = plots.snapshots(out.result, sc, world, tmp_path / "s.png", ax=b)
    assert path.stat().st_size > 1000 and b.patches
    plt.close("all")


def test_snapshots_zoom_to_the_team_in_a_large_world() -> None:
    """The 30 m wall: the view stays within the team's neighbourhood (plus 1 m), and the wall
    next to the team is in it."""
    from npd_mpc import plots

    sc = short("wall", 2.0).with_strategy("offset")
    out = npd.run_scenario(sc)
    fig, ax = plt.subplots()
    plots.plot_snapshots(out.result, sc, sc.build_world(), ax=ax)
    (y0, y1), x1 = ax.get_ylim(), ax.get_xlim()[1]
    assert y1 - y0 < 6.0  # not the wall's 30 m
    wall = sc.obstacles[0]
    assert x1 >= wall.center[0] - wall.size[0] / 2  # the wall face the team drives at is shown
    plt.close(fig)


def test_a_missing_extra_is_one_line_naming_it(monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path, capsys: pytest.CaptureFixture
                                               ) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas -> ImportError
    with pytest.raises(ConfigurationError) as e:
        require("pandas", "batch", "npd_mpc.compare()")
    assert str(e.value) == "npd_mpc.compare() needs the 'batch' extra: pip install 'npd_mpc[batch]'"
    monkeypatch.delitem(sys.modules, "npd_mpc.report", raising=False)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("npd-mpc: error: npd-mpc report needs the 'batch' extra: "
                   "pip install 'npd_mpc[batch]'")
    monkeypatch.setitem(sys.modules, "trimesh", None)
    from npd_mpc.geometry import mesh

    mesh._read_mesh.cache_clear()
    sc = npd.load_scenario("mesh-rock")  # listing and loading work without the extra
    with pytest.raises(ConfigurationError, match=r"needs the 'mesh' extra: pip install "
                       r"'npd_mpc\[mesh\]'"):
        sc.build_world()
    mesh._read_mesh.cache_clear()


def test_no_issue_numbers_in_the_source() -> None:
    pattern = re.compile(r"issues? ?#?\d+|\(#\d{1,3}\)|#\d{1,3}\b", re.I)
    hits = [f"{p.relative_to(ROOT)}:{k + 1}" for p in (ROOT / "src").rglob("*.py")
            for k, line in enumerate(p.read_text().splitlines()) if pattern.search(line)]
    assert not hits, hits
