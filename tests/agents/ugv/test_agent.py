"""UGV beliefs: collapse on contact, spread out of range, nothing learnt that could not be.
UGV plans: followed cell by cell from the observed position, through missed commands."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv.agent import LatencyBelief, VPMAgent, _first_step, ugv_params
from agents.ugv.planner import PlannerMap, PlannerParams, plan_round
from comms.messages import Beacon, Envelope, Observation
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario
from deploy.scenario.team import build_team, latency_params
from world.grid import DELTAS, apply_move


def small(planner="vpm", obstacles=4, **sets):
    overrides = [f'ugv.planner="{planner}"', "uav.enabled=false", "ticks=60",
                 "map.rows=30", "map.cols=30", f"map.obstacles={obstacles}"]
    overrides += [f"{k}={v}" for k, v in sets.items()]
    return load_scenario("paper-ugv", overrides)


def make(sc, index=0):
    team = build_team(sc)
    return team, VPMAgent(f"ugv-{index}", index, team.table, team.ugv_starts,
                          ugv_params(sc.ugv, latency_params(sc)), np.random.default_rng(index))


def test_particles_collapse_on_contact_and_spread_out_of_range():
    sc = small(obstacles=0, **{"ugv.count": 2, "ugv.start": "[[2, 2], [27, 27]]"})
    team, agent = make(sc)
    pm = agent.pm
    agent.step(Observation("ugv-0", 0, (2, 2)))  # plans: teammate's particles follow simulation
    spread = {tuple(c) for c in pm.cells(agent.particles[1])}
    for t in range(1, 10):
        agent.step(Observation("ugv-0", t, (2, 2)))
    agent.step(Observation("ugv-0", 10, (2, 2)))
    spread |= {tuple(c) for c in pm.cells(agent.particles[1])}
    assert len(spread) > 1  # out of range, the belief spreads over where it may have gone
    beacon = Envelope("ugv-1", 10, Beacon((20, 20)))
    agent.step(Observation("ugv-0", 11, (2, 2), (beacon,)))
    assert {tuple(c) for c in pm.cells(agent.particles[1])} == {(20, 20)}


def _spy_beliefs(walker_seed: int) -> list:
    """A VPM UGV held at (1, 1) while its teammate random-walks from (28, 28), out of range."""
    from agents.ugv.simple import RandomWalkUGV
    from comms.messages import Command
    from deploy.scenario.team import make_lockstep

    sc = small("random", obstacles=0, **{"ugv.count": 2, "ugv.start": "[[1, 1], [28, 28]]"})
    team = build_team(sc)
    lock = make_lockstep(team)
    spy = VPMAgent("ugv-0", 0, team.table, team.ugv_starts,
                   ugv_params(small().ugv, latency_params(sc)), np.random.default_rng(0))
    walker = RandomWalkUGV("ugv-1", team.occupancy, 1, np.random.default_rng(walker_seed))
    beliefs = []
    for _ in range(40):
        obs = lock.observation("ugv-0")
        spy_cmd = spy.step(obs)
        beliefs.append((spy.particles.copy(), spy.latency.values.copy()))
        held = Command("ugv-0", obs.tick, (0,), spy_cmd.outbox)  # the spy stays where it is
        lock.advance({"ugv-0": held, "ugv-1": walker.step(lock.observation("ugv-1"))})
    assert lock.stats.delivered == 0 and lock.stats.dropped_range > 0
    return beliefs, tuple(lock.world.ugv_positions[1])


def test_isolated_ugv_never_learns_a_teammate_position():
    # Whatever the teammate does out of range, the isolated UGV's beliefs are the same, tick by
    # tick: nothing it could not have known ever reaches it.
    (a, end_a), (b, end_b) = _spy_beliefs(1), _spy_beliefs(2)
    assert end_a != end_b  # the teammate really went different ways
    for (pa, la), (pb, lb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(la, lb)


def test_same_seed_same_latency_and_planners_order():
    results = {}
    for planner in ("vpm", "vpm-t", "vpm-o"):
        sc = small(planner, ticks=80)
        a = run_inprocess(sc, None, progress=False)
        b = run_inprocess(sc, None, progress=False)
        assert a["latency_per_tick"] == b["latency_per_tick"]
        results[planner] = a["avg_latency"]
    assert results["vpm-t"] < results["vpm-o"] and results["vpm"] < results["vpm-o"]


def test_greedy_never_worse_than_staying_put():
    sc = small()
    team = build_team(sc)
    pm = PlannerMap(team.table, 4.0)
    rng = np.random.default_rng(3)
    params = PlannerParams(tp=5, tq=15, simulations=4, rrt_nodes=30)
    belief = np.repeat(rng.integers(0, pm.n_free, (5, 1)), 10, axis=1)
    for _ in range(5):
        l0 = rng.random(pm.n_free)
        result = plan_round(pm, 0, belief, l0, params, rng)
        assert result.gain >= 0.0  # staying put is a candidate with gain >= 0... and is beaten
        assert result.expected_latency.shape == (pm.n_free,)
        assert result.particles.shape == (5, 10)


def test_latency_merge_takes_the_more_recent_observation():
    a, b = LatencyBelief(4, 1.0, 1.0, 0.1), LatencyBelief(4, 1.0, 1.0, 0.1)
    a.observe(np.array([0, 1]), 5)
    b.observe(np.array([1, 2]), 7)
    b.values[1] = 0.2
    assert a.merge(b.share()) == 2
    assert a.stamps.tolist() == [5, 7, 7, -1]
    assert a.values[1] == pytest.approx(0.2, abs=1 / 255) and a.values[0] == 0.0


# --- Plan following: the plan is a queue of cells, the observed position is the truth. ---

Cell = tuple[int, int]


def _drive(
    agent: VPMAgent,
    occupancy: np.ndarray,
    start: Cell,
    ticks: int,
    lost: Callable[[int, int], bool] = lambda t, move: False,
    skipped: frozenset[int] = frozenset(),
    teleport: dict[int, Cell] | None = None,
) -> tuple[list[Cell], list[int | None], dict[int, list[Cell]]]:
    """A world of one robot: positions[t] is where it is at the start of tick t (ticks + 1 of
    them), moves[t] the agent's command (None: skipped, no observation, so the robot stays), and
    plans[t] the planned cells of the round starting at t. `lost(t, move)` drops that command
    (the robot stays); `teleport` puts the robot elsewhere at the start of a tick."""
    tp = agent.params.planner_params.tp
    pos, positions, moves, plans = start, [], [], {}
    for t in range(ticks):
        pos = (teleport or {}).get(t, pos)
        positions.append(pos)
        if t in skipped:
            moves.append(None)
            continue
        cmd = agent.step(Observation(agent.name, t, pos))
        if t % tp == 0:
            plans[t] = [(int(r), int(c)) for r, c in agent.telemetry().path]
        move = cmd.moves[0] if cmd.moves else 0
        moves.append(move)
        if not lost(t, move):
            pos = apply_move(occupancy, pos, move)
    positions.append(pos)
    return positions, moves, plans


@cache
def _world(obstacles: int):
    sc = small(obstacles=obstacles)
    team, agent = make(sc)
    return sc, team, agent.pm


def _fresh(obstacles: int = 4) -> tuple[VPMAgent, np.ndarray, Cell]:
    """A new agent on a cached small map (the same seed, so the same plans every time)."""
    sc, team, pm = _world(obstacles)
    agent = VPMAgent("ugv-0", 0, team.table, team.ugv_starts,
                     ugv_params(sc.ugv, latency_params(sc)), np.random.default_rng(0),
                     planner_map=pm)
    start = tuple(int(x) for x in team.ugv_starts[0])
    return agent, team.occupancy, start


def _dedup(cells: list[Cell]) -> list[Cell]:
    return [c for i, c in enumerate(cells) if i == 0 or c != cells[i - 1]]


def test_clean_run_replays_the_planned_path_move_for_move():
    agent, occ, start = _fresh()
    tp = agent.params.planner_params.tp
    positions, moves, plans = _drive(agent, occ, start, 60)
    code = {(int(dr), int(dc)): m for m, (dr, dc) in enumerate(DELTAS)}
    reference = []
    for t0 in range(0, 60, tp):
        cells = [positions[t0], *plans[t0]]
        reference += [code[(b[0] - a[0], b[1] - a[1])] for a, b in zip(cells[:-1], cells[1:], strict=True)]
        assert positions[t0 + 1 : t0 + tp + 1] == plans[t0]
    assert moves == reference
    assert any(moves)  # it did patrol


def test_missed_command_is_retried_and_the_rest_lands_on_the_planned_cells():
    agent, occ, start = _fresh()
    tp = agent.params.planner_params.tp
    missed: list[int] = []

    def lost(t: int, move: int) -> bool:
        # The first real move (not a stay step) mid-round after the first round is lost.
        if not missed and t > tp and 2 <= t % tp <= tp - 3 and move != 0:
            missed.append(t)
            return True
        return False

    positions, _, plans = _drive(agent, occ, start, 60, lost=lost)
    (m,) = missed
    t0 = m - m % tp
    plan = plans[t0]
    k = m - t0  # the command of tick m aimed at plan[k]
    assert positions[t0 + 1 : m + 1] == plan[:k]
    assert positions[m + 1] == positions[m] != plan[k]  # the world never got it
    # From then on the robot visits exactly the planned cells, one tick late.
    assert positions[m + 2 : t0 + tp + 1] == plan[k : tp - 1]


def test_skipped_ticks_then_the_rest_of_the_plan_lands_on_the_planned_cells():
    agent, occ, start = _fresh()
    tp = agent.params.planner_params.tp
    skipped = frozenset({13, 14, 15})  # cut off from the network for three ticks of round 10
    positions, moves, plans = _drive(agent, occ, start, 40, skipped=skipped)
    plan = plans[10]
    assert positions[11:14] == plan[:3]
    assert moves[13:16] == [None, None, None] and positions[13:17] == [plan[2]] * 4
    assert positions[17 : 10 + tp + 1] == plan[3 : tp - 3]


def test_off_course_robot_walks_back_to_the_next_planned_cell():
    agent, occ, start = _fresh(obstacles=0)
    tp = agent.params.planner_params.tp
    clean, _, clean_plans = _drive(agent, occ, start, 20)
    head = clean_plans[10][3]  # where the robot is due at tick 14
    away = next(
        (head[0] + dr, head[1] + dc)
        for dr, dc in ((2, 2), (-2, -2), (2, -2), (-2, 2))
        if 0 <= head[0] + dr < occ.shape[0] and 0 <= head[1] + dc < occ.shape[1]
    )
    agent, occ, start = _fresh(obstacles=0)
    positions, _, plans = _drive(agent, occ, start, 20, teleport={14: away})
    assert plans[10] == clean_plans[10]
    plan = plans[10]
    # Each step closes the distance by one (a shortest path on an open map), then the plan goes on.
    dist = [abs(r - head[0]) + abs(c - head[1]) for r, c in positions[14:19]]
    assert dist == [4, 3, 2, 1, 0]
    assert positions[19 : 10 + tp + 1] == plan[4 : tp - 4]


def test_first_step_goes_around_walls_and_stays_when_cut_off():
    free = np.array(
        [[1, 1, 1, 1],
         [1, 0, 0, 1],
         [1, 1, 0, 1],
         [0, 0, 0, 1]], dtype=bool)
    grid = np.where(free, np.cumsum(free).reshape(free.shape) - 1, -1)
    # From (2, 0) to (2, 3): the wall at column 2 forces the way up through row 0.
    assert _first_step(grid, (2, 0), (2, 3)) == 1  # north
    assert _first_step(grid, (0, 3), (0, 3)) == 0
    grid[0, 2] = -1  # now (2, 3) is cut off from (2, 0)
    assert _first_step(grid, (2, 0), (2, 3)) == 0


@settings(max_examples=20, deadline=None)
@given(
    lost=st.sets(st.integers(0, 29), max_size=8),
    skipped=st.sets(st.integers(0, 29).filter(lambda t: t % 10), max_size=6),
)
def test_whatever_is_missed_a_round_visits_a_prefix_of_its_planned_cells(lost, skipped):
    agent, occ, start = _fresh()
    tp = agent.params.planner_params.tp
    positions, _, plans = _drive(agent, occ, start, 30, lost=lambda t, move: t in lost,
                                 skipped=frozenset(skipped))
    for t0, plan in plans.items():
        visited = _dedup(positions[t0 : t0 + tp + 1])
        planned = _dedup([positions[t0], *plan])
        assert visited == planned[: len(visited)]
