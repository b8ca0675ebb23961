"""The radio link model: range, addressing, line of sight, seeded loss, log-distance path loss."""

from __future__ import annotations

import dataclasses
from unittest import mock

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from comms import radio
from comms.messages import Beacon, Envelope, encode
from comms.radio import LogDistance, Node, RadioParams, _Links, deliver, shadowing_db


def nodes():
    return [
        Node("a", (0, 0), 5.0),
        Node("b", (3, 4), 5.0),
        Node("c", (0, 6), 5.0),
        Node("uav", (20, 20), 40.0, aerial=True),
    ]


def beacon(sender, to=None):
    return Envelope(sender, 7, Beacon((0, 0)), to)


def test_disk_range_is_inclusive_and_uses_the_senders_range():
    d = deliver(nodes(), {"a": [beacon("a")], "uav": [beacon("uav")]}, 7)
    assert [e.sender for e in d.inboxes["b"]] == ["a", "uav"]  # distance exactly 5
    assert [e.sender for e in d.inboxes["c"]] == ["uav"]  # 6 > 5
    assert d.inboxes["a"][0].sender == "uav" and d.inboxes["uav"] == ()  # a's 5 cells fall short
    assert (d.stats.sent, d.stats.delivered, d.stats.dropped_range) == (6, 4, 2)
    assert ("a", "b") in d.links


def test_addressed_messages_reach_only_their_receiver():
    d = deliver(nodes(), {"a": [beacon("a", to="b"), beacon("a", to="ghost")]}, 7)
    assert len(d.inboxes["b"]) == 1 and d.inboxes["c"] == () and d.inboxes["uav"] == ()
    assert d.stats.dropped_other == 1


def test_line_of_sight_blocks_ground_links_only():
    params = RadioParams(line_of_sight=True)
    d = deliver(nodes(), {"a": [beacon("a")]}, 7, params, line_of_sight=lambda p, q: False)
    assert d.inboxes["b"] == () and len(d.inboxes["uav"]) == 0  # uav out of a's range anyway
    d = deliver(nodes(), {"uav": [beacon("uav")]}, 7, params, line_of_sight=lambda p, q: False)
    assert len(d.inboxes["a"]) == 1


def test_loss_is_seeded_per_link_and_tick_not_by_order():
    params = RadioParams(loss=0.5, seed=3)
    many = [Node(f"n{i}", (0, i % 3), 10.0) for i in range(12)]
    out = {n.name: [beacon(n.name)] for n in many}
    first = deliver(many, out, 7, params)
    again = deliver(many, dict(reversed(out.items())), 7, params)
    assert first.links == again.links
    assert 0 < first.stats.delivered < first.stats.sent
    other_tick = deliver(many, out, 8, params)
    assert other_tick.links != first.links


# --- log-distance path loss -----------------------------------------------------------------------


def test_received_power_at_exact_distances():
    ld = LogDistance(sigma_db=0.0)  # 27 dBm, L0 40 dB at 1 m, n 2.5, -90 dBm
    assert [ld.received_dbm(d, 2.5) for d in (1.0, 10.0, 100.0, 1000.0)] == [-13, -38, -63, -88]
    assert ld.received_dbm(0.0, 2.5) == ld.received_dbm(0.5, 2.5) == -13.0  # shorter counts as d0
    assert ld.path_loss_db(100.0, 4.0) == 120.0 and ld.path_loss_db(10.0, 2.5, 7.0) == 72.0
    assert ld.received_dbm(100.0, 2.5, shadowing_db=-5.0) == -58.0
    assert ld.reach_m(2.5) == 10**3.08  # 77 dB of budget at 25 dB a decade
    far = LogDistance(d0_m=2.0, l0_db=30.0)
    assert far.path_loss_db(20.0, 2.0) == 50.0


def test_with_sigma_zero_delivery_is_exactly_the_disk_where_the_budget_is_met():
    # 0 dBm out, 40 dB at 1 m, n 2, -60 dBm: the budget holds up to exactly 10 m.
    ld = LogDistance(tx_power_dbm=0.0, exponent=2.0, sigma_db=0.0, sensitivity_dbm=-60.0)
    for cell_m, radius in ((1.0, 10), (2.0, 5), (0.5, 20)):
        params = RadioParams(log_distance=dataclasses.replace(ld, cell_m=cell_m))
        cells = [(r, c) for r in range(radius + 3) for c in range(radius + 3) if (r, c) != (0, 0)]
        many = [Node("s", (0, 0), 0.0)] + [Node(f"n{r}-{c}", (r, c), 0.0) for r, c in cells]
        d = deliver(many, {"s": [beacon("s")]}, 7, params)  # comm_range 0: unused here
        heard = {n.position for n in many[1:] if d.inboxes[n.name]}
        assert heard == {(r, c) for r, c in cells if r * r + c * c <= radius * radius}
        assert (d.stats.delivered, d.stats.dropped_range) == (len(heard), len(cells) - len(heard))


def test_shadowing_is_seeded_per_link_and_tick_not_by_order():
    # 100 m a cell: the sender's neighbours lie around the 1202 m reach, where fades decide.
    params = RadioParams(seed=3, log_distance=LogDistance(cell_m=100.0))
    many = [Node(f"n{i}", (0, 2 * i), 0.0) for i in range(12)]
    out = {n.name: [beacon(n.name)] for n in many}
    first = deliver(many, out, 7, params)
    assert first.links == deliver(many, dict(reversed(out.items())), 7, params).links
    assert 0 < first.stats.delivered < first.stats.sent
    assert first.stats.dropped_range == first.stats.sent - first.stats.delivered
    assert deliver(many, out, 8, params).links != first.links
    # One draw per link and tick: every message on a link shares it, whatever else is sent.
    twice = {n.name: [beacon(n.name), beacon(n.name)] for n in many}
    assert sorted(set(deliver(many, twice, 7, params).links)) == sorted(first.links)
    x = shadowing_db(params, 7, 0, 5)
    assert x == np.random.default_rng([3, 7, 0, 5, 1]).normal(0.0, 10.0)
    ld = params.log_distance
    assert (("n0", "n5") in first.links) == (ld.received_dbm(1000.0, 2.5, x) >= -90.0)


def test_the_obstacle_variant_drops_a_link_through_a_wall_that_the_plain_one_keeps():
    # 100 m: -63 dBm in the open (n 2.5), -93 dBm through a wall (n 4), below -90.
    nodes = [Node("a", (0, 0), 0.0), Node("b", (0, 100), 0.0), Node("uav", (100, 0), 0.0, True)]
    plain = LogDistance(sigma_db=0.0)
    walled = dataclasses.replace(plain, blocked_exponent=4.0)
    calls = []

    def wall(p, q):
        calls.append((p, q))
        return False

    out = {"a": [beacon("a")]}
    kept = deliver(nodes, out, 7, RadioParams(log_distance=plain), wall)
    dropped = deliver(nodes, out, 7, RadioParams(log_distance=walled), wall)
    assert ("a", "b") in kept.links and ("a", "b") not in dropped.links
    assert ("a", "uav") in dropped.links  # the aerial robot is always in sight
    assert dropped.stats.dropped_range == 1 and dropped.stats.dropped_other == 0
    in_sight = deliver(nodes, out, 7, RadioParams(log_distance=walled), lambda p, q: True)
    assert ("a", "b") in in_sight.links
    near = [Node("a", (0, 0), 0.0), Node("b", (0, 20), 0.0)]  # met even at n 4: not looked at
    calls.clear()
    assert deliver(near, out, 7, RadioParams(log_distance=walled), wall).stats.delivered == 1
    assert calls == []


def _deliver_by_definition(nodes, outboxes, tick, params, line_of_sight=None):
    """Each message, each receiver, one by one: the definition `deliver` must keep."""
    links = _Links(tick, params, {n.name: i for i, n in enumerate(nodes)}, line_of_sight)
    inboxes = {n.name: [] for n in nodes}
    counts = {"sent": 0, "delivered": 0, "dropped_range": 0, "dropped_other": 0}
    pairs = []
    for sender in nodes:
        for env in outboxes.get(sender.name, ()):
            receivers = [n for n in nodes if n.name != sender.name]
            if env.to is not None:
                receivers = [n for n in receivers if n.name == env.to]
                if not receivers:
                    counts["sent"] += 1
                    counts["dropped_other"] += 1
                    continue
            too_big = len(encode(env)) > params.max_message_bytes
            for receiver in receivers:
                counts["sent"] += 1
                if not links.holds(sender, receiver):
                    counts["dropped_range"] += 1
                elif too_big or not links.survives(sender, receiver):
                    counts["dropped_other"] += 1
                else:
                    counts["delivered"] += 1
                    inboxes[receiver.name].append(env)
                    pairs.append((sender.name, receiver.name))
    return {k: tuple(v) for k, v in inboxes.items()}, counts, tuple(pairs)


@settings(max_examples=150, deadline=None)
@given(
    positions=st.lists(st.tuples(st.integers(0, 12), st.integers(0, 12)), min_size=1, max_size=7),
    ranges=st.lists(st.sampled_from([0.0, 2.5, 4.0, 5.0, 9.0]), min_size=7, max_size=7),
    sends=st.lists(
        st.tuples(st.integers(0, 6), st.one_of(st.none(), st.integers(0, 7)), st.booleans()),
        max_size=12,
    ),
    loss=st.sampled_from([0.0, 0.3]),
    model=st.sampled_from([None, "log_distance"]),
    table=st.booleans(),
)
def test_deliver_keeps_the_per_message_definition(positions, ranges, sends, loss, model, table):
    """`table`: the disk model's reach from its numpy table of all pairs, as from TABLE_NODES
    nodes on, or pair by pair in Python, as below it."""
    nodes = [Node(f"n{i}", p, ranges[i]) for i, p in enumerate(positions)]
    outboxes: dict[str, list[Envelope]] = {}
    for who, to, big in sends:
        sender = nodes[who % len(nodes)].name
        body = Beacon((0, 0), tuple((k, 1, 1, 1) for k in range(40 if big else 1)))
        outboxes.setdefault(sender, []).append(
            Envelope(sender, 3, body, None if to is None else f"n{to}")
        )
    ld = LogDistance(sigma_db=4.0, sensitivity_dbm=-45.0) if model else None  # bites at ~6 cells
    params = RadioParams(loss=loss, seed=5, max_message_bytes=300, log_distance=ld)
    with mock.patch.object(radio, "TABLE_NODES", 1 if table else 1000):
        got = deliver(nodes, outboxes, 3, params)
    inboxes, counts, pairs = _deliver_by_definition(nodes, outboxes, 3, params)
    assert got.inboxes == inboxes and got.links == pairs
    assert dataclasses.asdict(got.stats) == counts
