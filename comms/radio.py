"""The radio: a pure link model from positions and outboxes at tick t to inboxes delivered at t+1.

A message from robot a reaches robot b when b is within a's communication range (a disk, by
default), and, with `line_of_sight`, when neither is a ground robot hidden from the other by an
obstacle (an aerial robot is always in sight), and it survives random loss. Loss is drawn from a
generator seeded by (seed, tick, sender, receiver), one draw per link per tick, so delivery does not depend on the order in
which anything is computed: the in-process and distributed runs drop exactly the same messages.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from comms.messages import DEFAULT_MAX_BYTES, Envelope, encode

LineOfSight = Callable[[tuple[int, int], tuple[int, int]], bool]


@dataclass(frozen=True)
class Node:
    """A robot as the radio sees it."""

    name: str
    position: tuple[int, int]
    comm_range: float
    aerial: bool = False


@dataclass(frozen=True)
class RadioParams:
    line_of_sight: bool = False
    loss: float = 0.0
    seed: int = 0
    max_message_bytes: int = DEFAULT_MAX_BYTES


@dataclass
class RadioStats:
    sent: int = 0  # (message, intended receiver) pairs
    delivered: int = 0
    dropped_range: int = 0
    dropped_other: int = 0  # lost, out of sight, oversized, or addressed to no such robot

    def add(self, other: RadioStats) -> None:
        for name in ("sent", "delivered", "dropped_range", "dropped_other"):
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass(frozen=True)
class Delivery:
    inboxes: dict[str, tuple[Envelope, ...]]
    stats: RadioStats
    links: tuple[tuple[str, str], ...] = field(default=())  # (sender, receiver) delivered


def in_range(a: Node, b: Node) -> bool:
    """b hears a: the distance between their cell centres is at most a's range."""
    dr, dc = a.position[0] - b.position[0], a.position[1] - b.position[1]
    return dr * dr + dc * dc <= a.comm_range * a.comm_range


def deliver(
    nodes: Sequence[Node],
    outboxes: Mapping[str, Sequence[Envelope]],
    tick: int,
    params: RadioParams = RadioParams(),
    line_of_sight: LineOfSight | None = None,
) -> Delivery:
    """Route every outbox message sent at `tick` to the robots that hear it.

    Receivers' inboxes keep a deterministic order: by sender order in `nodes`, then outbox order.
    """
    index = {n.name: i for i, n in enumerate(nodes)}
    inboxes: dict[str, list[Envelope]] = {n.name: [] for n in nodes}
    stats = RadioStats()
    links: list[tuple[str, str]] = []
    for sender in nodes:
        for env in outboxes.get(sender.name, ()):
            receivers = [n for n in nodes if n.name != sender.name]
            if env.to is not None:
                receivers = [n for n in receivers if n.name == env.to]
                if not receivers:
                    stats.sent += 1
                    stats.dropped_other += 1
                    continue
            too_big = len(encode(env)) > params.max_message_bytes
            for receiver in receivers:
                stats.sent += 1
                if not in_range(sender, receiver):
                    stats.dropped_range += 1
                elif too_big or not _survives(sender, receiver, tick, params, index, line_of_sight):
                    stats.dropped_other += 1
                else:
                    stats.delivered += 1
                    inboxes[receiver.name].append(env)
                    links.append((sender.name, receiver.name))
    return Delivery({k: tuple(v) for k, v in inboxes.items()}, stats, tuple(links))


def _survives(
    sender: Node,
    receiver: Node,
    tick: int,
    params: RadioParams,
    index: Mapping[str, int],
    line_of_sight: LineOfSight | None,
) -> bool:
    if params.line_of_sight and not (sender.aerial or receiver.aerial):
        if line_of_sight is None:
            raise ValueError("line_of_sight=True needs a line-of-sight function")
        if not line_of_sight(sender.position, receiver.position):
            return False
    if params.loss > 0:
        rng = np.random.default_rng([params.seed, tick, index[sender.name], index[receiver.name]])
        if rng.random() < params.loss:
            return False
    return True
