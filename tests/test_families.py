"""Seeded scenario families: determinism, valid teams, obstacles of the family's kind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from npd_mpc.cli import main
from npd_mpc.errors import ConfigurationError
from npd_mpc.families import (
    FAMILIES,
    LOW_TOP,
    MIN_X,
    PLATFORM_GAP,
    PLATFORM_RADIUS,
    generate,
    generate_batch,
    parse_families,
    write_scenarios,
)
from npd_mpc.scenario import load_scenario

SAMPLE = generate_batch("all", 48, seed=3)  # 12 per family


def test_same_triple_same_scenario_and_others_differ() -> None:
    for fam in FAMILIES:
        a, b = generate(fam, 7, 5), generate(fam, 7, 5)
        assert a.data == b.data and a.params == b.params
        assert generate(fam, 7, 6).data != a.data
        assert generate(fam, 8, 5).data != a.data
    # a larger count extends a smaller one (round-robin over families, per-family indices)
    small = generate_batch("corridor,clutter", 4, seed=2)
    large = generate_batch("corridor,clutter", 9, seed=2)
    assert [s.data for s in small] == [s.data for s in large[:4]]
    assert [s.scenario_id for s in large[:4]] == [
        "corridor-s2-0000", "clutter-s2-0000", "corridor-s2-0001", "clutter-s2-0001"]


@pytest.mark.parametrize("gen", SAMPLE, ids=lambda g: g.scenario_id)
def test_generated_team_is_valid_and_clear_of_obstacles(gen) -> None:  # noqa: ANN001
    sc = gen.scenario()
    team = sc.build_team()
    q = sc.q0_array()
    n = team.n_robots
    assert 2 <= n <= 6
    X = team.arm_body(q)[:, 0]
    assert np.all(X >= MIN_X - 1e-6)  # comfortably away from the X = 0 singularity
    heading = gen.params["heading"]
    phis = q[2::5]
    assert np.allclose(phis, heading, atol=1e-6)  # platforms face the travel direction
    v = sc.command_velocity()
    assert math.atan2(v[1], v[0]) == pytest.approx(heading, abs=1e-4)
    plat = team.platforms(q)
    for i in range(n):
        for j in range(i + 1, n):
            # q0 is rounded to 1e-6 m
            assert np.linalg.norm(plat[i] - plat[j]) > 2 * PLATFORM_RADIUS + PLATFORM_GAP - 1e-5
    world = sc.build_world(team)
    assert world.min_clearance(q, 0.0) > 0.0  # nothing touches at t = 0


def test_family_obstacles_have_their_kind() -> None:
    by = {f: [g for g in SAMPLE if g.family == f] for f in FAMILIES}
    for g in by["small-hole"]:  # low: below the arms, hit only by platforms
        assert all(o["height"] <= LOW_TOP and o["shape"] == "cylinder" for o in g.data["obstacles"])
    for g in by["large-obstacle"]:  # tall: above the object's top
        assert all(o["height"] > g.data["team"]["object_top"] for o in g.data["obstacles"])
    for g in by["corridor"]:  # two walls, a passage narrower than the footprint
        assert len(g.data["obstacles"]) == 2
        assert g.params["corridor_width"] < g.params["footprint_width"]
    moving = sum(g.params["n_moving"] for g in by["clutter"])
    shapes = {o["shape"] for g in by["clutter"] for o in g.data["obstacles"]}
    assert moving > 0 and shapes == {"cylinder", "box", "polygon"}


def test_families_vary_team_size_links_and_direction() -> None:
    sizes = {g.params["n_robots"] for g in SAMPLE}
    assert sizes == {2, 3, 4, 5, 6}
    headings = np.array([g.params["heading"] for g in SAMPLE])
    # every quadrant of travel direction is represented
    assert len({int((h + math.pi) // (math.pi / 2)) for h in headings}) == 4
    links = np.concatenate([np.asarray(g.data["team"]["link_lengths"]) for g in SAMPLE])
    assert links[:, 0].std() > 0.05 and links[:, 1].std() > 0.05


def test_scenarios_written_as_ordinary_files_load_back(tmp_path) -> None:  # noqa: ANN001
    gens = generate_batch("all", 4, seed=0, duration=2.0)
    paths = write_scenarios(gens, tmp_path)
    assert [p.name for p in paths] == [f"{g.scenario_id}.toml" for g in gens]
    for g, p in zip(gens, paths):
        sc = load_scenario(p)
        assert sc == g.scenario() and sc.duration == 2.0


def test_cli_writes_scenarios_and_rejects_unknown_family(tmp_path, capsys) -> None:  # noqa: ANN001
    assert main(["batch", "--family", "corridor", "--count", "3", "--write-scenarios",
                 str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"corridor-s0-000{i}.toml" for i in range(3)]
    capsys.readouterr()
    assert main(["batch", "--family", "bogus", "--count", "3", "--write-scenarios",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("npd-mpc: error: unknown scenario family 'bogus'") and "\n" not in err
    with pytest.raises(ConfigurationError, match="choose from all"):
        parse_families("small-hole,nope")
