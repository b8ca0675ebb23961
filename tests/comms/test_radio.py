"""The radio link model: range, addressing, line of sight and seeded loss."""

from __future__ import annotations

from comms.messages import Beacon, Envelope
from comms.radio import Node, RadioParams, deliver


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
