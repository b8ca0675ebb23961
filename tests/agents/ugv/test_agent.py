"""UGV beliefs: collapse on contact and on the UAV's sightings, aged by the UGV random walk to
the round start, spread out of range, relayed by gossip, nothing learnt that could not be; the
latency fold and the share's rate limit; VPM-T and VPM-O as defined. UGV plans: tp moves a round, followed cell by cell from the observed position,
through missed commands."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv import reference
from agents.ugv.agent import LatencyBelief, VPMAgent, _first_step, ugv_params
from agents.ugv.objective import Horizon
from agents.ugv.planner import PlannerMap, PlannerParams, plan_round, sample, simulate
from agents.ugv.reference import masks_by_cell
from comms.messages import Beacon, Detections, Envelope, LatencyShare, Observation
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario
from deploy.scenario.team import build_team, latency_params, make_agent, make_lockstep
from world.grid import DELTAS, apply_move, random_walk_moves


def small(planner="vpm", obstacles=4, **sets):
    overrides = [
        f'ugv.planner="{planner}"',
        "uav.enabled=false",
        "ticks=60",
        "map.rows=30",
        "map.cols=30",
        f"map.obstacles={obstacles}",
    ]
    overrides += [f"{k}={v}" for k, v in sets.items()]
    return load_scenario("paper-ugv", overrides)


def make(sc, index=0):
    team = build_team(sc)
    return team, VPMAgent(
        f"ugv-{index}",
        index,
        team.table,
        team.ugv_starts,
        ugv_params(sc.ugv, latency_params(sc)),
        np.random.default_rng(index),
    )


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
    spy = VPMAgent(
        "ugv-0",
        0,
        team.table,
        team.ugv_starts,
        ugv_params(small().ugv, latency_params(sc)),
        np.random.default_rng(0),
    )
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


def test_same_seed_same_latency_and_vpm_t_knows_every_true_position():
    for planner in ("vpm", "vpm-t", "vpm-o"):
        sc = small(planner, ticks=80)
        a = run_inprocess(sc, None, progress=False)
        b = run_inprocess(sc, None, progress=False)
        assert a["latency_per_tick"] == b["latency_per_tick"]
    # VPM-T's position belief is the truth, every teammate, every tick (the oracle's definition).
    team = build_team(small("vpm-t", **{"ugv.count": 3}))
    lock = make_lockstep(team)
    agents = {name: make_agent(team, name) for name in team.ugv_names}
    for _ in range(25):
        cmds = {name: agent.step(lock.observation(name)) for name, agent in agents.items()}
        truth = lock.world.ugv_positions
        for agent in agents.values():
            np.testing.assert_array_equal(
                agent.pm.cells(agent.particles.reshape(-1)),
                np.repeat(truth, agent.params.particles, axis=0),
            )
        lock.advance(cmds)


def test_loading_the_kernels_leaves_the_agent_and_its_map_as_they_were():
    """What a host's zygote does before it forks (deploy/runtime/zygote.py): the run goes on the
    same, and the planner map its children share is not written."""
    sc = small("vpm", ticks=40, **{"ugv.count": 3})
    runs = []
    for warm in (False, True):
        team = build_team(sc)
        lock = make_lockstep(team)
        agents = {name: make_agent(team, name) for name in team.ugv_names}
        free_rc = agents["ugv-0"].pm.free_rc.copy()
        moves = []
        for tick in range(sc.ticks):
            cmds = {name: agent.step(lock.observation(name)) for name, agent in agents.items()}
            if warm and tick == 0:
                for agent in agents.values():
                    agent.load_kernels()
            moves.append([cmds[name].moves for name in sorted(cmds)])
            lock.advance(cmds)
        np.testing.assert_array_equal(agents["ugv-0"].pm.free_rc, free_rc)
        runs.append(moves)
    assert runs[0] == runs[1]


def test_greedy_never_worse_than_staying_put():
    # The round's gain, recomputed by simulating the whole latency map tick by tick against the
    # simulations' teammate paths: it is the drop of that objective for the chosen path, and it
    # beats staying put's.
    sc = small()
    team = build_team(sc)
    pm = PlannerMap(team.table, 4.0)
    masks = masks_by_cell(pm)
    rng = np.random.default_rng(3)
    params = PlannerParams(tp=5, tq=15, simulations=4, rrt_nodes=30, rollout=False)  # the paper's
    for _ in range(3):
        belief = np.repeat(rng.integers(0, pm.n_free, (5, 1)), 10, axis=1)
        l0 = rng.random(pm.n_free)
        replay = np.random.default_rng()
        replay.bit_generator.state = rng.bit_generator.state
        result = plan_round(pm, 0, belief, l0, params, rng)
        xs = np.stack([sample(belief, replay) for _ in range(params.simulations)])
        horizon = Horizon.build(l0, params.tq, params.rate, params.l_max)
        positions, _ = simulate(pm, xs, 0, horizon, params, replay)
        teams = [list(positions[s, 1:]) for s in range(params.simulations)]

        def gain(path, teams=teams, l0=l0):
            return np.mean([reference._objective(pm, masks, team, l0, params)
                            - reference._objective(pm, masks, [*team, path], l0, params)
                            for team in teams])  # fmt: skip

        assert result.gain == pytest.approx(gain(result.path), rel=1e-9, abs=1e-9)
        assert gain(result.path) > gain(np.full(params.tq, belief[0, 0])) > 0.0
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
    agent = VPMAgent(
        "ugv-0",
        0,
        team.table,
        team.ugv_starts,
        ugv_params(sc.ugv, latency_params(sc)),
        np.random.default_rng(0),
        planner_map=pm,
    )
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
        reference += [
            code[(b[0] - a[0], b[1] - a[1])] for a, b in zip(cells[:-1], cells[1:], strict=True)
        ]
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
    free = np.array([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 0, 1], [0, 0, 0, 1]], dtype=bool)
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
    positions, _, plans = _drive(
        agent, occ, start, 30, lost=lambda t, move: t in lost, skipped=frozenset(skipped)
    )
    for t0, plan in plans.items():
        visited = _dedup(positions[t0 : t0 + tp + 1])
        planned = _dedup([positions[t0], *plan])
        assert visited == planned[: len(visited)]


# --- Beliefs from the radio, the latency fold, rounds of exactly tp moves ---


def _beacon_known(cmd) -> dict[int, tuple[int, int, int]]:
    (beacon,) = [e.body for e in cmd.outbox if isinstance(e.body, Beacon)]
    return {who: (r, c, t) for who, r, c, t in beacon.known}


def _three(gossip: bool = True):
    sc = small(obstacles=0, **{"ugv.count": 3, "ugv.start": "[[2, 2], [15, 15], [27, 27]]",
                               "ugv.tp": 5, "ugv.gossip": str(gossip).lower()})  # fmt: skip
    return make(sc)[1]


@pytest.mark.parametrize("gossip", [True, False])
def test_gossip_relays_known_positions_and_reanchors_on_them(gossip):
    agent = _three(gossip)
    agent.step(Observation("ugv-0", 0, (2, 2)))
    # ugv-1, heard at tick 2, relays a sighting of ugv-2 at (2, 27) at tick 1 and a stale one of
    # ugv-0 (about itself an agent knows better).
    relay = Beacon((3, 2), ((0, 9, 9, 1), (1, 3, 2, 1), (2, 2, 27, 1)))
    agent.step(Observation("ugv-0", 1, (2, 2)))
    cmd = agent.step(Observation("ugv-0", 2, (2, 2), (Envelope("ugv-1", 1, relay),)))
    if gossip:
        known = _beacon_known(cmd)
        assert known[1] == (3, 2, 1) and known[2] == (2, 27, 1)  # passed on
        assert known[0][2] == 5  # its own entry: where its plan has it at the next round start
        older = Beacon((4, 2), ((2, 20, 20, 0),))  # an older relay does not displace a newer one
        cmd = agent.step(Observation("ugv-0", 3, (2, 2), (Envelope("ugv-1", 2, older),)))
        known = _beacon_known(cmd)
        assert known[1] == (4, 2, 2) and known[2] == (2, 27, 1)
    else:
        assert cmd.outbox[0].body.known == ()
        agent.step(Observation("ugv-0", 3, (2, 2)))
    agent.step(Observation("ugv-0", 4, (2, 2)))
    # A round start: re-anchor on the relay, age it the 4 ticks since, then plan tp = 5 on.
    planned = _planned_particles(agent, Observation("ugv-0", 5, (2, 2)))
    cells = agent.pm.cells(planned[2])
    aged = np.abs(cells - (2, 27)).sum(axis=1)
    if gossip:  # a cloud within 4 moves of the relayed cell, not the point itself
        assert (aged <= 4).all() and len({tuple(c) for c in cells}) > 1
    cells = agent.pm.cells(agent.particles[2])
    near = np.abs(cells - (2, 27)).sum(axis=1) <= 4 + 5  # then tp simulated unit moves
    assert near.all() if gossip else not near.any()  # else within 10 moves of its start (27, 27)


def _planned_particles(agent: VPMAgent, obs: Observation) -> np.ndarray:
    """The position belief (table rows) that `agent.step(obs)` hands to Algorithm 1."""
    import agents.ugv.agent as module

    seen = []

    def spy(pm, index, particles, *args, **kwargs):
        seen.append(particles.copy())
        return plan_round(pm, index, particles, *args, **kwargs)

    real, module.plan_round = module.plan_round, spy
    try:
        agent.step(obs)
    finally:
        module.plan_round = real
    (particles,) = seen
    return particles


def _walked(occ: np.ndarray, cell: tuple[int, int], steps: int, rng) -> list[tuple[int, int]]:
    """Ten particles on `cell` after `steps` moves of the UGV random walk each, by apply_move."""
    out = []
    for moves in random_walk_moves(rng, (10, steps)).tolist():
        pos = cell
        for move in moves:
            pos = apply_move(occ, pos, move)
        out.append(pos)
    return out


def test_uav_detections_collapse_the_seen_teammates_particles_then_age_them():
    agent = _three()
    agent.step(Observation("ugv-0", 0, (2, 2)))
    seen = Detections(2, ((0, 9, 9), (1, 14, 16), (2, 20, 21)))
    cmd = agent.step(Observation("ugv-0", 3, (2, 2), (Envelope("uav", 2, seen),)))
    pm = agent.pm
    assert {tuple(c) for c in pm.cells(agent.particles[0])} == {(2, 2)}  # itself: the truth
    assert {tuple(c) for c in pm.cells(agent.particles[1])} == {(14, 16)}
    assert {tuple(c) for c in pm.cells(agent.particles[2])} == {(20, 21)}
    known = _beacon_known(cmd)
    assert known[1] == (14, 16, 2) and known[2] == (20, 21, 2)  # and relays them, as of tick 2
    agent.step(Observation("ugv-0", 4, (2, 2)))
    # The round start at tick 5 plans on where they may be now, 3 ticks after the sighting: each
    # particle walked 3 random-walk steps on its own, drawn from the agent's generator.
    replay = np.random.default_rng()
    replay.bit_generator.state = agent.rng.bit_generator.state
    occ = pm.table.occupancy
    want = {1: _walked(occ, (14, 16), 3, replay), 2: _walked(occ, (20, 21), 3, replay)}
    planned = _planned_particles(agent, Observation("ugv-0", 5, (2, 2)))
    for who, cells in want.items():
        assert [tuple(c) for c in pm.cells(planned[who]).tolist()] == cells
        assert len(set(cells)) > 1  # a cloud, not a point
    assert {tuple(c) for c in pm.cells(planned[0])} == {(2, 2)}


def test_a_beacon_is_a_tick_old_and_older_news_does_not_displace_it():
    agent = _three()
    agent.step(Observation("ugv-0", 0, (2, 2)))
    beacon = Envelope("ugv-1", 3, Beacon((12, 12)))  # where ugv-1 was at tick 3
    stale = Envelope("uav", 2, Detections(2, ((1, 18, 18),)))  # seen before the beacon was sent
    agent.step(Observation("ugv-0", 4, (2, 2), (beacon, stale)))
    assert {tuple(c) for c in agent.pm.cells(agent.particles[1])} == {(12, 12)}
    planned = _planned_particles(agent, Observation("ugv-0", 5, (2, 2)))
    dist = np.abs(agent.pm.cells(planned[1]) - (12, 12)).sum(axis=1)
    assert (dist <= 2).all() and dist.max() > 0  # aged two ticks, from tick 3 to 5


def test_expected_latency_is_folded_in_by_a_minimum_at_round_starts_only():
    agent, occ, start = _fresh()
    tp, rate = agent.params.planner_params.tp, agent.params.planner_params.rate
    agent.step(Observation("ugv-0", 0, start))
    expected = np.random.default_rng(1).random(agent.pm.n_free) * 0.3
    agent._expected = expected.copy()  # what round 0's simulations predict the teammates see
    vp, vi = agent.pm.sight.vis_ptr, agent.pm.sight.vis_idx
    me = agent.pm.row(start)
    for t in range(1, tp + 1):  # the robot is held at its start
        before = agent.latency.values.copy()
        agent.step(Observation("ugv-0", t, start))
        want = np.minimum(before + rate, 1.0)
        want[vi[vp[me] : vp[me + 1]]] = 0.0  # grow, then what it sees now
        if t == tp:
            want = np.minimum(want, expected)  # then the fold, after its own observations
        np.testing.assert_array_equal(agent.latency.values, want)


@pytest.mark.parametrize("tp", [4, 10])
def test_a_round_is_exactly_tp_moves_and_ends_where_the_beacon_said(tp):
    sc = small(**{"ugv.tp": tp})
    _, agent = make(sc)
    team = build_team(sc)
    occ, pos = team.occupancy, tuple(int(x) for x in team.ugv_starts[0])
    said = {}
    for t in range(3 * tp):
        cmd = agent.step(Observation("ugv-0", t, pos))
        if t % tp == 0:
            plan = [tuple(int(v) for v in c) for c in agent.telemetry().path]
            assert len(plan) == tp
            ends = {t + tp: plan[-1]}
        r, c, tick = _beacon_known(cmd)[0]
        assert ends.get(tick) == (r, c)  # every beacon of the round says the same end
        said[tick] = (r, c)
        (move,) = cmd.moves
        pos = apply_move(occ, pos, move)
        if (t + 1) % tp == 0:
            assert pos == said[t + 1]  # after tp moves, on the plan's last cell


def test_latency_share_goes_to_a_heard_partner_at_most_once_per_tp():
    assert _shares({"ugv-1": set(range(1, 26)), "ugv-2": {3, 12, 14, 23}}) == {
        "ugv-1": [1, 11, 21],
        "ugv-2": [3, 14],
    }


def _shares(heard: dict[str, set[int]], ticks: int = 26) -> dict[str, list[int]]:
    """The ticks at which a UGV held at its start sends its latency belief to each teammate,
    hearing each one's beacon on the given ticks."""
    agent, _, start = _fresh()
    sent: dict[str, list[int]] = {name: [] for name in heard}
    for t in range(ticks):
        inbox = tuple(Envelope(n, t - 1, Beacon((1, 1))) for n in sorted(heard) if t in heard[n])
        cmd = agent.step(Observation("ugv-0", t, start, inbox))
        for env in cmd.outbox:
            if isinstance(env.body, LatencyShare):
                np.testing.assert_array_equal(env.body.stamps, agent.latency.stamps)
                sent[env.to].append(t)
    return sent


@settings(max_examples=15, deadline=None)
@given(st.sets(st.integers(1, 29)), st.sets(st.integers(1, 29)))
def test_latency_share_rate_limit_holds_for_any_hearing(heard_1, heard_2):
    heard = {"ugv-1": heard_1, "ugv-2": heard_2}
    sent = _shares(heard, 30)
    for name, ticks in sent.items():
        assert set(ticks) <= heard[name]  # only to a partner heard that tick
        assert (np.diff(ticks) >= 10).all()  # at most once per tp
        for t in heard[name]:  # and whenever it has not had one in the last tp ticks
            assert t in ticks or any(t - 10 < s < t for s in ticks)


def test_vpm_o_plans_the_same_whatever_it_hears_of_teammates():
    def moves(hear: bool) -> list:
        sc = small("vpm-o", obstacles=0, **{"ugv.count": 3})
        _, agent = make(sc)
        team = build_team(sc)
        occ, pos, out = team.occupancy, tuple(int(x) for x in team.ugv_starts[0]), []
        for t in range(30):
            inbox = ()
            if hear:
                inbox = (
                    Envelope("ugv-1", t - 1, Beacon((t % 30, 5), ((2, 20, 20, t),))),
                    Envelope("uav", t - 1, Detections(t - 1, ((2, 25 - t % 20, 9),))),
                )
            cmd = agent.step(Observation("ugv-0", t, pos, inbox))
            out.append(cmd.moves)
            pos = apply_move(occ, pos, cmd.moves[0])
            assert agent.telemetry().particles.size == 0
        return out

    assert moves(hear=True) == moves(hear=False)
