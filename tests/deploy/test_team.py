"""deploy/scenario/team.py: the map and the starts a scenario gives, the same in every process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.scenario.config import ScenarioError, load_scenario, with_changes
from deploy.scenario.team import build_map, start_positions
from world.maps import MapError

MINIMAL = 'name = "x"\n'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.toml"
    path.write_text(text)
    return path


def test_build_map_is_deterministic_per_seed():
    a = build_map(load_scenario("paper-ugv"))
    b = build_map(load_scenario("paper-ugv"))
    c = build_map(load_scenario("paper-ugv", ["seed=1"]))
    assert a.dtype == bool and a.shape == (50, 50)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_build_map_reads_a_file_relative_to_the_scenario(tmp_path):
    grid = np.zeros((6, 7), dtype=bool)
    grid[2, 3] = True
    (tmp_path / "maps").mkdir()
    np.save(tmp_path / "maps" / "m.npy", grid)
    sc = load_scenario(write(tmp_path, MINIMAL + '[map]\nfile = "maps/m.npy"\n'))
    assert np.array_equal(build_map(sc), grid)


def test_missing_map_file_raises_map_error_naming_it(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + '[map]\nfile = "none.map"\n'))
    with pytest.raises(MapError, match="none.map"):
        build_map(sc)


def test_impossible_random_map_names_the_scenario(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + "[map]\nrows = 5\ncols = 5\nobstacles = 30\n"))
    with pytest.raises(MapError, match=r"^x.toml: map: "):
        build_map(sc)


def test_random_starts_are_free_distinct_and_deterministic():
    sc = load_scenario("paper-ugv", ["ugv.count=40"])
    occupancy = build_map(sc)
    ugvs, uav = start_positions(sc, occupancy)
    assert ugvs.shape == (40, 2) and ugvs.dtype == np.int64
    assert not occupancy[ugvs[:, 0], ugvs[:, 1]].any()
    assert len({tuple(p) for p in ugvs}) == 40
    again, uav_again = start_positions(sc, occupancy)
    assert np.array_equal(ugvs, again) and uav == uav_again
    assert isinstance(uav, tuple) and 0 <= uav[0] < 50 and 0 <= uav[1] < 50
    other, _ = start_positions(with_changes(sc, {"seed": 5}), occupancy)
    assert not np.array_equal(ugvs, other)


def test_ugv_starts_do_not_depend_on_the_uav():
    sc = load_scenario("paper-ugv")
    occupancy = build_map(sc)
    with_uav, _ = start_positions(sc, occupancy)
    without, uav = start_positions(with_changes(sc, {"uav.enabled": False}), occupancy)
    assert uav is None and np.array_equal(with_uav, without)


def test_given_starts_are_used():
    sc = load_scenario("paper-ugv", ["ugv.count=1", "uav.start=[7, 8]"])
    occupancy = build_map(sc)
    free = tuple(int(v) for v in np.argwhere(~occupancy)[0])
    sc = with_changes(sc, {"ugv.start": [list(free)]})
    ugvs, uav = start_positions(sc, occupancy)
    assert ugvs.tolist() == [list(free)] and uav == (7, 8)


def test_blocked_or_outside_start_is_rejected():
    sc = load_scenario("paper-ugv", ["ugv.count=1"])
    occupancy = build_map(sc)
    blocked = [int(v) for v in np.argwhere(occupancy)[0]]
    with pytest.raises(ScenarioError, match=r"^paper-ugv.toml: ugv.start\[0\]: .*\(blocked\)"):
        start_positions(with_changes(sc, {"ugv.start": [blocked]}), occupancy)
    with pytest.raises(ScenarioError, match=r"ugv.start\[0\]: .*\(outside the map\)"):
        start_positions(with_changes(sc, {"ugv.start": [[50, 0]]}), occupancy)
    with pytest.raises(ScenarioError, match=r"uav.start: expected a cell of the 50x50 map"):
        start_positions(with_changes(sc, {"uav.start": [0, 50]}), occupancy)


def test_more_ugvs_than_free_cells(tmp_path):
    sc = load_scenario(
        write(tmp_path, MINIMAL + "[map]\nrows=2\ncols=2\nobstacles=0\nobstacle_side=[1, 1]\n")
    )
    sc = with_changes(sc, {"ugv.count": 5})
    with pytest.raises(ScenarioError, match=r"ugv.count: expected at most the map's 4 free cells"):
        start_positions(sc, build_map(sc))


def test_no_ugvs(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + "[ugv]\ncount = 0\n"))
    ugvs, _ = start_positions(sc, build_map(sc))
    assert ugvs.shape == (0, 2)


def test_the_planner_keys_default_to_the_planners_own_defaults_and_reach_it():
    from agents.ugv.agent import UGVParams
    from agents.ugv.planner import PlannerParams
    from deploy.scenario.team import build_team, make_agent

    sc = load_scenario("paper-ugv", ["map.rows=20", "map.cols=20", "map.obstacles=2"])
    planner, defaults = make_agent(build_team(sc), "ugv-0").params, PlannerParams()
    for key in ("tp", "tq", "simulations", "rrt_nodes", "rrt_edge", "rollout", "prune"):
        assert getattr(planner.planner_params, key) == getattr(defaults, key), key
    assert (planner.particles, planner.gossip) == (UGVParams.particles, UGVParams.gossip)
    off = with_changes(sc, {"ugv.prune": False, "ugv.rollout": False})
    params = make_agent(build_team(off), "ugv-0").params.planner_params
    assert params.prune is False and params.rollout is False


def test_the_world_and_the_planners_walk_one_sight_and_leave_it_as_built():
    """The visibility lists are built once per team (0.13-0.2 s at 250x250) and shared: the
    latency field and every VPM planner only read them, which a short run checks."""
    from comms.messages import Command, decode, encode
    from deploy.scenario.team import build_team, make_agent, make_lockstep
    from world.sight import Sight

    sc = load_scenario("paper-ugv", ["ticks=12", "ugv.count=3", "uav.enabled=false"])
    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in lock.names}
    shared = team.shared["sight"]
    assert lock.world.latency.sight is shared
    assert all(a.pm.sight is shared for a in agents.values())
    for _ in range(sc.ticks):
        lock.advance({n: decode(encode(agents[n].step(lock.observation(n))), Command)
                      for n in lock.names})  # fmt: skip
    built = Sight(team.table)
    assert all(np.array_equal(a, b) for a, b in zip(shared.arrays, built.arrays, strict=True))
