"""UGV beliefs: collapse on contact, spread out of range, nothing learnt that could not be."""

from __future__ import annotations

import numpy as np
import pytest

from agents.ugv.agent import LatencyBelief, VPMAgent, ugv_params
from agents.ugv.planner import PlannerMap, PlannerParams, plan_round
from comms.messages import Beacon, Envelope, Observation
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario
from deploy.scenario.team import build_team, latency_params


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
