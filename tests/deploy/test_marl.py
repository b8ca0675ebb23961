"""deploy/marl.py: the UGV team env passes PettingZoo's checkers, and what it observes and
rewards is checked against the model's definitions, computed here from the map and the moves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from deploy.marl import DEFAULT_OVERRIDES, DEFAULT_SCENARIO, env, parallel_env
from deploy.output.recorder import UGV_COLOUR
from deploy.scenario.config import ScenarioError, load_scenario
from deploy.scenario.team import build_map, start_positions
from world.grid import DELTAS, EAST, NORTH, STAY, WEST
from world.latency import LatencyParams, average_latency, initial_latency, step_latency
from world.visibility import visible_mask

SMALL = (
    "ticks=25",
    "map.rows=14",
    "map.cols=14",
    "map.obstacles=3",
    "map.obstacle_side=[2, 4]",
    "ugv.count=3",
)
# Our agents are named as everywhere in the project (ugv-0), not as PettingZoo suggests (ugv_0).
NAMING = "ignore:We recommend agents to be named"


def small(*extra: str, **kwargs):
    return parallel_env(overrides=[*SMALL, *extra], **kwargs)


def on_map(tmp_path: Path, grid: np.ndarray, starts, *extra: str, **kwargs):
    """The env on a map of our own, with the UGVs on the given cells."""
    path = tmp_path / "m.npy"
    np.save(path, grid)
    cells = "[" + ", ".join(f"[{r}, {c}]" for r, c in starts) + "]"
    overrides = [f"map.file={path}", f"ugv.count={len(starts)}", f"ugv.start={cells}", "ticks=10"]
    return parallel_env(overrides=[*overrides, *extra], **kwargs)


def stay(e) -> dict[str, int]:
    return dict.fromkeys(e.agents, STAY)


# --- PettingZoo's judges ----------------------------------------------------------------------


def test_parallel_api():
    parallel_api_test(small(), num_cycles=30)


def test_parallel_api_with_the_uav():
    parallel_api_test(small("uav.enabled=true"), num_cycles=30)


@pytest.mark.parametrize("extra", [(), ("radio.loss=0.5", "uav.enabled=true")])
def test_parallel_seed(extra):
    parallel_seed_test(lambda: small(*extra))


@pytest.mark.filterwarnings(NAMING)
def test_aec_api():
    api_test(env(overrides=SMALL), num_cycles=30)


# --- construction and seeds ---------------------------------------------------------------------


def test_default_is_paper_ugv_without_the_uav():
    e = parallel_env()
    assert e.scenario == load_scenario(DEFAULT_SCENARIO, DEFAULT_OVERRIDES)
    assert not e.scenario.uav.enabled and e.possible_agents == [f"ugv-{i}" for i in range(5)]
    assert set(e.observation_space("ugv-0")) == {
        "position",
        "heard",
        "teammates",
        "latency",
        "occupancy",
    }


def test_overrides_as_a_mapping_and_for_a_scenario():
    sc = load_scenario(DEFAULT_SCENARIO, [*DEFAULT_OVERRIDES, *SMALL])
    assert parallel_env(scenario=sc, overrides={"ticks": 7}).scenario.ticks == 7
    assert parallel_env(scenario="paper-ugv", overrides=["ticks=7"]).scenario.uav.enabled


def test_bad_construction_is_an_error():
    with pytest.raises(TypeError):
        parallel_env(max_cycles=10)  # unknown keyword arguments are never ignored
    with pytest.raises(TypeError, match="mapping"):
        parallel_env(scenario=load_scenario("paper-ugv"), overrides=["ticks=7"])
    with pytest.raises(ScenarioError, match="ugv.speed"):
        small("ugv.speed=2")
    with pytest.raises(ScenarioError, match="ugv.count"):
        small("ugv.count=0")
    with pytest.raises(ScenarioError, match="nosuchkey"):
        small("ugv.nosuchkey=1")
    with pytest.raises(ValueError, match="render_mode"):
        small(render_mode="human")


def test_reset_seed_runs_the_scenario_at_that_seed():
    e = small()
    obs, _ = e.reset(seed=3)
    sc = load_scenario(DEFAULT_SCENARIO, [*DEFAULT_OVERRIDES, *SMALL, "seed=3"])
    occupancy = build_map(sc)
    starts, _ = start_positions(sc, occupancy)
    assert np.array_equal(obs["ugv-0"]["occupancy"], occupancy)
    assert [tuple(obs[a]["position"]) for a in e.agents] == [tuple(p) for p in starts]
    # Before any seed, the scenario's own seed (0); later resets draw from the generator.
    first, _ = small().reset()
    assert np.array_equal(first["ugv-0"]["occupancy"], build_map(e.scenario))
    a, b = small(), small()
    seeded = a.reset(seed=5)[0]["ugv-0"]["occupancy"]
    b.reset(seed=5)
    after_a, after_b = a.reset()[0], b.reset()[0]
    assert np.array_equal(after_a["ugv-0"]["occupancy"], after_b["ugv-0"]["occupancy"])
    assert [after_a[x]["position"].tolist() for x in a.agents] == [
        after_b[x]["position"].tolist() for x in b.agents
    ]
    assert not np.array_equal(after_a["ugv-0"]["occupancy"], seeded)  # another seed's map


# --- moves --------------------------------------------------------------------------------------


def test_stay_keeps_the_cell_and_a_move_follows_its_delta(tmp_path):
    e = on_map(tmp_path, np.zeros((8, 8), bool), [(3, 3), (5, 5)])
    e.reset()
    obs, *_ = e.step({"ugv-0": STAY, "ugv-1": WEST})
    assert tuple(obs["ugv-0"]["position"]) == (3, 3)
    assert tuple(obs["ugv-1"]["position"]) == tuple(np.array([5, 5]) + DELTAS[WEST])


def test_a_move_into_an_obstacle_or_off_the_map_is_a_stay(tmp_path):
    grid = np.zeros((8, 8), bool)
    grid[3, 4] = True
    e = on_map(tmp_path, grid, [(3, 3), (0, 0)])
    e.reset()
    obs, *_ = e.step({"ugv-0": EAST, "ugv-1": NORTH})
    assert tuple(obs["ugv-0"]["position"]) == (3, 3)
    assert tuple(obs["ugv-1"]["position"]) == (0, 0)
    assert e.lockstep.world.blocked_moves == 2  # and counted, as the world counts them


def test_a_bad_action_is_an_error(tmp_path):
    e = on_map(tmp_path, np.zeros((8, 8), bool), [(3, 3)])
    e.reset()
    with pytest.raises(ValueError, match="0..4"):
        e.step({"ugv-0": 5})
    with pytest.raises(ValueError, match="one action for each"):
        e.step({})
    assert e.lockstep.tick == 0  # nothing moved


# --- the radio ----------------------------------------------------------------------------------


def test_beacons_are_heard_the_next_tick_in_comm_range_only(tmp_path):
    # comm_range 5: (0, 0) and (0, 5) are in range, (0, 6) is not.
    e = on_map(tmp_path, np.zeros((8, 12), bool), [(0, 0), (0, 5), (7, 11)])
    obs, _ = e.reset()
    assert not any(obs[a]["heard"].any() for a in e.agents)  # nothing was sent before tick 0
    obs, *_ = e.step({"ugv-0": STAY, "ugv-1": EAST, "ugv-2": STAY})
    assert obs["ugv-0"]["heard"].tolist() == [0, 1, 0]
    assert obs["ugv-1"]["heard"].tolist() == [1, 0, 0]
    assert obs["ugv-2"]["heard"].tolist() == [0, 0, 0]
    # A beacon reports where its sender was when it sent it, the tick before.
    assert obs["ugv-0"]["teammates"].tolist() == [[-1, -1], [0, 5], [-1, -1]]
    assert obs["ugv-1"]["teammates"].tolist() == [[0, 0], [-1, -1], [-1, -1]]
    assert obs["ugv-2"]["teammates"].tolist() == [[-1, -1]] * 3
    obs, *_ = e.step(stay(e))  # ugv-1 is now at (0, 6): out of range when it sent
    assert not obs["ugv-0"]["heard"].any() and not obs["ugv-1"]["heard"].any()


def test_line_of_sight_radio_is_blocked_by_an_obstacle(tmp_path):
    grid = np.zeros((8, 8), bool)
    grid[0, 2] = True
    for model, heard in (("disk", 1), ("los", 0)):
        e = on_map(tmp_path, grid, [(0, 0), (0, 4)], f'radio.model="{model}"')
        e.reset()
        obs, *_ = e.step(stay(e))
        assert obs["ugv-0"]["heard"][1] == heard


def test_the_uav_relays_its_sightings(tmp_path):
    starts = [(2, 2), (9, 9)]
    e = on_map(tmp_path, np.zeros((12, 12), bool), starts, "uav.enabled=true", "uav.start=[0, 0]")
    obs, _ = e.reset()
    assert not obs["ugv-0"]["uav_seen"].any() and obs["ugv-0"]["uav_heard"][0] == 0
    obs, *_ = e.step(stay(e))
    for a in e.agents:  # the FOV (30) covers the map, the UAV's radio (15) reaches everyone
        assert obs[a]["uav_seen"].tolist() == [1, 1]
        assert obs[a]["uav_sightings"].tolist() == [list(p) for p in starts]
        assert obs[a]["uav_heard"][0] == 1 and obs[a]["uav"].tolist() == [0, 0]


# --- latency: the reward and the belief ---------------------------------------------------------


def _seen(occupancy, positions, radius) -> np.ndarray:
    return np.logical_or.reduce([visible_mask(occupancy, tuple(p), radius) for p in positions])


def test_reward_is_minus_the_average_latency_of_the_tick():
    e = small("latency.rate=0.07")  # saturates within the run: the cap is exercised too
    obs, _ = e.reset(seed=1)
    sc, occupancy = e.scenario, obs["ugv-0"]["occupancy"].astype(bool)
    params = LatencyParams(sc.latency.l_max, sc.latency.initial_latency, sc.latency.rate)
    positions = [obs[a]["position"] for a in e.agents]
    latency = initial_latency(occupancy, params)
    latency[_seen(occupancy, positions, sc.ugv.vis_range)] = 0.0
    rng = np.random.default_rng(1)
    while e.agents:
        obs, rewards, *_ = e.step({a: int(rng.integers(len(DELTAS))) for a in e.agents})
        positions = [obs[a]["position"] for a in obs]
        latency = step_latency(
            latency, _seen(occupancy, positions, sc.ugv.vis_range), occupancy, params
        )
        expected = -average_latency(latency, occupancy)
        assert len(set(rewards.values())) == 1  # the team's reward, the same for everyone
        assert rewards["ugv-0"] == pytest.approx(expected, rel=1e-12)


def test_a_lone_ugvs_belief_is_the_truth():
    e = small("ugv.count=1", "latency.initial=0.5")
    obs, _ = e.reset(seed=2)
    rng = np.random.default_rng(2)
    while True:
        truth = e.lockstep.world.latency.values.astype(np.float32)
        assert np.array_equal(obs["ugv-0"]["latency"], truth)
        if not e.agents:
            break
        obs, *_ = e.step({"ugv-0": int(rng.integers(len(DELTAS)))})


def test_a_teammates_belief_misses_only_what_others_saw():
    e = small("latency.rate=0.07")
    obs, _ = e.reset(seed=4)
    rng = np.random.default_rng(4)
    vis_range = e.scenario.ugv.vis_range
    while e.agents:
        obs, *_ = e.step({a: int(rng.integers(len(DELTAS))) for a in e.agents})
        truth = e.lockstep.world.latency.values
        occupancy = obs["ugv-0"]["occupancy"].astype(bool)
        for a in obs:
            belief = obs[a]["latency"]
            assert (belief >= truth.astype(np.float32)).all()  # no one sees more than the world
            assert not belief[visible_mask(occupancy, tuple(obs[a]["position"]), vis_range)].any()
            assert not belief[occupancy].any()


def test_observations_are_fresh_arrays():
    e = small()
    first, _ = e.reset(seed=0)
    kept = first["ugv-0"]["latency"].copy()
    e.step(stay(e))
    assert np.array_equal(first["ugv-0"]["latency"], kept)


# --- episode end and rendering --------------------------------------------------------------------


def test_truncation_after_the_scenarios_ticks(tmp_path):
    e = on_map(tmp_path, np.zeros((8, 8), bool), [(3, 3), (5, 5)])
    e.reset()
    for tick in range(1, 11):
        _, _, terminations, truncations, _ = e.step(stay(e))
        assert set(truncations.values()) == {tick == 10} and not any(terminations.values())
    assert e.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        e.step({})


def test_rgb_array_shows_the_truth_and_the_ugvs(tmp_path):
    grid = np.zeros((8, 8), bool)
    grid[3, 4] = True
    e = on_map(tmp_path, grid, [(3, 3)], render_mode="rgb_array")
    e.reset()
    img = e.render()
    assert img.shape == (8, 8, 3) and img.dtype == np.uint8
    assert tuple(img[3, 3]) == UGV_COLOUR and tuple(img[3, 4]) == (200, 30, 30)
    assert tuple(img[0, 7]) == (0, 0, 0)  # unseen, at l_max: black
    assert on_map(tmp_path, grid, [(3, 3)]).render() is None
