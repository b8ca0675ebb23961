"""The world's side of a tick: commands accepted or counted, the radio, the moves and the report."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.messages import Beacon, Command, Envelope
from comms.radio import RadioParams
from world.grid import DELTAS, EAST, NORTH, SOUTH, STAY, WEST
from world.latency import LatencyParams
from world.lockstep import Lockstep
from world.sim import World, WorldParams
from world.visibility import VisibilityTable


def make_lockstep(occ, starts, uav=None, ugv_range=3.0, uav_range=0.0, **kw) -> Lockstep:
    params = WorldParams(**kw)
    world = World(VisibilityTable.build(occ, params.vis_range), params, np.array(starts), uav)
    names = [f"ugv{i}" for i in range(len(starts))]
    return Lockstep(
        world, names, ugv_range, "uav" if uav is not None else None, uav_range, RadioParams()
    )


def radio(report) -> tuple[int, int, int, int]:
    """The report's radio totals: sent, delivered, dropped for range, dropped otherwise."""
    return report.sent, report.delivered, report.dropped_range, report.dropped_other


def beacon(name: str, tick: int, position, to: str | None = None) -> Envelope:
    return Envelope(name, tick, Beacon(tuple(position)), to)


def test_names_must_match_the_world():
    occ = np.zeros((3, 3), dtype=bool)
    params = WorldParams(vis_range=1)
    world = World(VisibilityTable.build(occ, 1.0), params, np.array([[0, 0], [2, 2]]))
    with pytest.raises(ValueError, match="1 UGV names for 2 UGVs"):
        Lockstep(world, ["ugv0"], 3.0)
    with pytest.raises(ValueError, match="a UAV name is needed exactly"):
        Lockstep(world, ["ugv0", "ugv1"], 3.0, uav_name="uav")


def test_a_tick_by_hand():
    occ = np.zeros((1, 6), dtype=bool)
    ls = make_lockstep(occ, [[0, 0], [0, 3]], vis_range=1, latency=LatencyParams(rate=0.25))
    assert ls.names == ["ugv0", "ugv1"] and ls.tick == 0
    assert ls.observation("ugv1").position == (0, 3) and ls.observation("ugv1").inbox == ()
    hello = beacon("ugv0", 0, (0, 0))
    report = ls.advance(
        {"ugv0": Command("ugv0", 0, (EAST,), (hello,)), "ugv1": Command("ugv1", 0, (EAST,))}
    )
    assert report.tick == 1 and ls.tick == 1
    assert report.ugv_positions.tolist() == [[0, 1], [0, 4]]
    assert report.ugv_positions.dtype == np.int32 and report.uav_position is None
    # Delivered using positions at tick 0 (distance 3, range 3), read at tick 1.
    assert report.links == (("ugv0", "ugv1"),)
    assert radio(report) == (1, 1, 0, 0)
    assert ls.observation("ugv1").inbox == (hello,) and ls.observation("ugv0").inbox == ()
    # Seen at tick 0: cells 0, 1 (ugv0), 2, 3, 4 (ugv1); at tick 1: 0..5. All 0 now.
    assert report.latency_q.tolist() == [[0, 0, 0, 0, 0, 0]] and report.avg_latency == 0.0
    assert (report.deadline_misses, report.rejected_bad) == (0, 0)
    report = ls.advance({"ugv0": Command("ugv0", 1, (WEST,)), "ugv1": Command("ugv1", 1, (WEST,))})
    # ugv0 sees 0, 1; ugv1 sees 2, 3, 4: cell 5 has grown once.
    assert report.latency_q.tolist() == [[0, 0, 0, 0, 0, 64]]  # round(0.25 * 255)
    assert report.avg_latency == pytest.approx(0.25 / 6)
    assert ls.observation("ugv1").inbox == ()  # the inbox holds one tick's deliveries only


def test_missing_commands_stay_and_count_per_agent():
    occ = np.zeros((3, 3), dtype=bool)
    ls = make_lockstep(occ, [[1, 1], [0, 0]], vis_range=1)
    ls.advance({"ugv0": None})
    ls.advance({"ugv1": Command("ugv1", 1, (SOUTH,))})
    report = ls.advance({})
    assert ls.world.ugv_positions.tolist() == [[1, 1], [1, 0]]
    assert ls.misses == {"ugv0": 3, "ugv1": 2} and ls.deadline_misses == 5
    assert report.deadline_misses == 5 and report.rejected_bad == 0


@pytest.mark.parametrize(
    ("command", "why"),
    [
        (Command("ugv1", 0, (SOUTH,)), "another agent's"),
        (Command("ugv0", 1, (SOUTH,)), "another tick's"),
        (Command("ugv0", 0, (SOUTH, SOUTH)), "faster than ugv_speed"),
    ],
)
def test_a_bad_command_is_rejected_and_the_robot_stays(command, why):
    ls = make_lockstep(np.zeros((3, 3), dtype=bool), [[0, 0]], vis_range=1)
    report = ls.advance({"ugv0": command})
    assert ls.world.ugv_positions.tolist() == [[0, 0]], why
    assert (report.rejected_bad, report.deadline_misses, report.sent) == (1, 0, 0)


def test_forged_or_stale_envelopes_are_dropped_the_moves_kept():
    ls = make_lockstep(np.zeros((1, 4), dtype=bool), [[0, 0], [0, 1]], vis_range=1)
    outbox = (beacon("ugv1", 0, (0, 1)), beacon("ugv0", 5, (0, 0)), beacon("ugv0", 0, (0, 0)))
    report = ls.advance({"ugv0": Command("ugv0", 0, (STAY,), outbox), "ugv1": None})
    assert report.rejected_bad == 2 and report.sent == 1 and report.delivered == 1
    assert ls.observation("ugv1").inbox == (outbox[2],)


def test_out_of_range_and_unknown_receivers():
    ls = make_lockstep(np.zeros((1, 8), dtype=bool), [[0, 0], [0, 7]], vis_range=1)
    outbox = (beacon("ugv0", 0, (0, 0)), beacon("ugv0", 0, (0, 0), to="nobody"))
    report = ls.advance({"ugv0": Command("ugv0", 0, (), outbox), "ugv1": Command("ugv1", 0)})
    assert radio(report) == (2, 0, 1, 1)
    assert report.links == ()


def test_the_uav_flies_sees_and_relays():
    occ = np.zeros((20, 20), dtype=bool)
    ls = make_lockstep(occ, [[0, 0]], uav=(5, 5), uav_range=10.0, vis_range=1, uav_fov=4)
    assert ls.names == ["ugv0", "uav"] and ls.position("uav") == (5, 5)
    assert ls.observation("uav").detections == () and ls.observation("ugv0").detections == ()
    report = ls.advance({"ugv0": Command("ugv0", 0, (SOUTH,)), "uav": Command("uav", 0, (NORTH,))})
    assert report.uav_position == (0, 5)  # uav_speed 6 north from row 5 stops at the edge
    assert ls.observation("uav").detections == ()  # FOV 4 around (0, 5) misses (1, 0)
    report = ls.advance({"ugv0": Command("ugv0", 1), "uav": Command("uav", 1, (WEST,))})
    assert report.uav_position == (0, 0)
    assert ls.observation("uav").detections == ((0, 1, 0),)
    report = ls.advance({"ugv0": Command("ugv0", 2), "uav": Command("uav", 2, (EAST, EAST))})
    assert report.rejected_bad == 1 and report.uav_position == (0, 0)  # one move a tick at most
    report = ls.advance({"ugv0": Command("ugv0", 3), "uav": None})
    assert ls.misses == {"ugv0": 0, "uav": 1} and report.uav_position == (0, 0)


def test_oracle_positions_reach_the_ugvs_only():
    occ = np.zeros((5, 5), dtype=bool)
    params = WorldParams(vis_range=1)
    world = World(VisibilityTable.build(occ, 1.0), params, np.array([[0, 0], [4, 4]]), (2, 2))
    ls = Lockstep(world, ["a", "b"], 1.0, "uav", 1.0, oracle_positions=True)
    assert ls.observation("b").teammates == ((0, 0, 0), (1, 4, 4))
    assert ls.observation("uav").teammates == ()
    plain = Lockstep(world, ["a", "b"], 1.0, "uav", 1.0)
    assert plain.observation("a").teammates == ()


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    speed=st.integers(1, 2),
    ticks=st.integers(1, 12),
)
def test_random_commands_keep_the_invariants(seed, speed, ticks):
    rng = np.random.default_rng(seed)
    occ = rng.random((6, 7)) < 0.3
    free = np.argwhere(~occ)
    if len(free) < 2:
        return
    starts = free[rng.choice(len(free), 2, replace=False)]
    ls = make_lockstep(occ, starts, ugv_range=4.0, vis_range=2, ugv_speed=speed)
    counters = np.zeros(7, dtype=np.int64)
    for t in range(ticks):
        before = ls.world.ugv_positions.copy()
        commands, expected = {}, before.copy()
        for i, name in enumerate(ls.names):
            kind = rng.integers(0, 5)
            moves = tuple(int(m) for m in rng.integers(0, 5, rng.integers(0, speed + 2)))
            out = (beacon(name, t, before[i]),)
            if kind == 0:
                commands[name] = None
                continue
            commands[name] = Command(name, t + (kind == 1), moves, out)
            if kind == 1 or len(moves) > speed:
                continue  # rejected: the robot stays
            pos = tuple(before[i])
            for m in moves:
                nxt = (pos[0] + DELTAS[m][0], pos[1] + DELTAS[m][1])
                inside = 0 <= nxt[0] < occ.shape[0] and 0 <= nxt[1] < occ.shape[1]
                pos = nxt if inside and not occ[nxt] else pos  # a blocked move means stay
            expected[i] = pos
        report = ls.advance(commands)
        assert report.tick == t + 1
        assert report.ugv_positions.tolist() == expected.tolist()
        assert not occ[report.ugv_positions[:, 0], report.ugv_positions[:, 1]].any()
        now = np.array(
            [*radio(report), report.deadline_misses, report.rejected_bad, sum(ls.misses.values())]
        )
        assert (now >= counters).all()
        assert report.sent == report.delivered + report.dropped_range + report.dropped_other
        assert report.deadline_misses == now[6]
        counters = now
