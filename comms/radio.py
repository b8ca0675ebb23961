"""The radio: a pure link model from positions and outboxes at tick t to inboxes delivered at t+1.

A message from robot a reaches robot b when the link between them holds, and it survives random
loss. Which links hold is the model (docs/radio.md):

- a disk (the default): b is within a's communication range; with `line_of_sight`, also neither
  is a ground robot hidden from the other by an obstacle (an aerial robot is always in sight);
- log-distance path loss (`log_distance`): the received power P_tx - PL(d), with
  PL(d) = L0 + 10 n log10(d / d0) + X and log-normal shadowing X ~ N(0, sigma) dB, meets the
  receiver's sensitivity; with a blocked exponent, a ground link out of sight uses that n instead.

Every random draw (loss, shadowing) comes from a generator seeded by (seed, tick, sender,
receiver), one draw per link per tick, so delivery does not depend on the order in which
anything is computed: the in-process and distributed runs drop exactly the same messages.
`dropped_range` counts the links that do not hold (out of range, or the link budget not met),
`dropped_other` everything else (lost, out of sight under the disk, oversized, addressed to no
such robot).
"""

from __future__ import annotations

import math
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
class LogDistance:
    """Log-distance path loss with log-normal shadowing; defaults are gz-sim RFComms' (and DARPA
    SubT's) range model: 27 dBm out, 40 dB lost at 1 m, exponent 2.5, sigma 10 dB, -90 dBm."""

    tx_power_dbm: float = 27.0
    l0_db: float = 40.0  # path loss at d0
    d0_m: float = 1.0  # reference distance; a shorter link counts as d0
    exponent: float = 2.5  # n
    sigma_db: float = 10.0  # shadowing's standard deviation
    sensitivity_dbm: float = -90.0  # the least received power that is heard
    cell_m: float = 1.0  # metres per cell: distances between cell centres are scaled by it
    blocked_exponent: float | None = None  # set: a ground link out of sight uses this n

    def path_loss_db(self, distance_m: float, exponent: float, shadowing_db: float = 0.0) -> float:
        """PL(d) = L0 + 10 n log10(d / d0) + X, with d at least d0."""
        ratio = max(distance_m, self.d0_m) / self.d0_m
        return self.l0_db + 10.0 * exponent * math.log10(ratio) + shadowing_db

    def received_dbm(self, distance_m: float, exponent: float, shadowing_db: float = 0.0) -> float:
        """P_tx - PL(d): the power a receiver `distance_m` away gets."""
        return self.tx_power_dbm - self.path_loss_db(distance_m, exponent, shadowing_db)

    def reach_m(self, exponent: float) -> float:
        """Without shadowing, the distance up to which the link budget is met."""
        budget = self.tx_power_dbm - self.l0_db - self.sensitivity_dbm
        return self.d0_m * 10.0 ** (budget / (10.0 * exponent)) if budget >= 0 else 0.0


@dataclass(frozen=True)
class RadioParams:
    line_of_sight: bool = False  # the disk's: a ground link out of sight is dropped
    loss: float = 0.0
    seed: int = 0
    max_message_bytes: int = DEFAULT_MAX_BYTES
    log_distance: LogDistance | None = None  # set: links hold by the link budget, not the disk


@dataclass
class RadioStats:
    sent: int = 0  # (message, intended receiver) pairs
    delivered: int = 0
    dropped_range: int = 0  # the link does not hold: out of range, or the link budget not met
    dropped_other: int = 0  # lost, out of sight (disk), oversized, or addressed to no such robot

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


def shadowing_db(params: RadioParams, tick: int, sender: int, receiver: int) -> float:
    """X ~ N(0, sigma) dB of the link sender -> receiver (indices in the node list) at `tick`."""
    ld = params.log_distance
    if ld is None or ld.sigma_db == 0:
        return 0.0
    # A stream of its own (the trailing 1), so loss draws stay what they were without shadowing.
    rng = np.random.default_rng([params.seed, tick, sender, receiver, 1])
    return float(rng.normal(0.0, ld.sigma_db))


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
    nodes = list(nodes)
    index = {n.name: i for i, n in enumerate(nodes)}
    inboxes: dict[str, list[Envelope]] = {n.name: [] for n in nodes}
    stats = RadioStats()
    links: list[tuple[str, str]] = []
    link = _Links(tick, params, index, line_of_sight)
    for i, sender in enumerate(nodes):
        outbox = outboxes.get(sender.name, ())
        if not outbox:
            continue
        others = nodes[:i] + nodes[i + 1 :]  # (names are unique: `index`)
        in_reach: list[Node] | None = None  # of a broadcast: the others it reaches, in order
        for env in outbox:
            if env.to is None:
                receivers = others
                if in_reach is None:
                    in_reach = link.reach(nodes, i)
                hearing = in_reach
            else:
                receivers = [n for n in others if n.name == env.to]
                if not receivers:
                    stats.sent += 1
                    stats.dropped_other += 1
                    continue
                hearing = [n for n in receivers if link.holds(sender, n)]
            stats.sent += len(receivers)
            stats.dropped_range += len(receivers) - len(hearing)
            if not hearing:
                continue  # no need to know its size: nobody in reach
            too_big = len(encode(env)) > params.max_message_bytes
            for receiver in hearing:
                if too_big or not link.survives(sender, receiver):
                    stats.dropped_other += 1
                else:
                    stats.delivered += 1
                    inboxes[receiver.name].append(env)
                    links.append((sender.name, receiver.name))
    return Delivery({k: tuple(v) for k, v in inboxes.items()}, stats, tuple(links))


TABLE_NODES = 16  # from this many nodes on, a tick's reach is one numpy table (_Links.reach)


class _Links:
    """One tick's links, each decided once (every message on a link shares its fate)."""

    def __init__(
        self,
        tick: int,
        params: RadioParams,
        index: Mapping[str, int],
        line_of_sight: LineOfSight | None,
    ) -> None:
        self.tick, self.params, self.index, self._sight_fn = tick, params, index, line_of_sight
        self._holds: dict[tuple[str, str], bool] = {}
        self._survives: dict[tuple[str, str], bool] = {}
        self._sight: dict[frozenset[tuple[int, int]], bool] = {}
        self._within: np.ndarray | None = None  # under the disk model: [i, j], i reaches j

    def reach(self, nodes: Sequence[Node], i: int) -> list[Node]:
        """The nodes but `nodes[i]` for which `holds(nodes[i], node)`, in order. Under the disk
        model, from TABLE_NODES nodes on, they are read from one table of every pair's
        `in_range`, made at the tick's first broadcast: a tick of 40 UGVs asks 1560 pairs, and
        the world's tick took 1.32-1.52 ms against 1.64-1.81 ms asking them one by one in
        Python (which is quicker for a paper team of 6). Distances are integers, compared
        exactly with the range squared as a double, as `in_range` does."""
        sender = nodes[i]
        if self.params.log_distance is not None:
            return [n for j, n in enumerate(nodes) if j != i and self.holds(sender, n)]
        if len(nodes) < TABLE_NODES:
            (r, c), reach2 = sender.position, sender.comm_range * sender.comm_range
            return [
                n
                for j, n in enumerate(nodes)
                if j != i
                and (r - n.position[0]) * (r - n.position[0])
                + (c - n.position[1]) * (c - n.position[1])
                <= reach2
            ]
        if self._within is None:
            cells = np.array([n.position for n in nodes], dtype=np.int64).reshape(-1, 2)
            ranges = np.array([n.comm_range for n in nodes], dtype=np.float64)
            d2 = np.square(cells[:, None, :] - cells[None, :, :]).sum(axis=2)
            self._within = d2 <= np.square(ranges)[:, None]
            np.fill_diagonal(self._within, False)
        return [nodes[j] for j in np.flatnonzero(self._within[i]).tolist()]

    def holds(self, sender: Node, receiver: Node) -> bool:
        """In range (disk) or the link budget met (log-distance)."""
        key = (sender.name, receiver.name)
        if key not in self._holds:
            ld = self.params.log_distance
            if ld is None:
                self._holds[key] = in_range(sender, receiver)
            else:
                self._holds[key] = self._budget_met(ld, sender, receiver)
        return self._holds[key]

    def survives(self, sender: Node, receiver: Node) -> bool:
        """In sight (under the disk with line_of_sight) and not lost."""
        key = (sender.name, receiver.name)
        if key not in self._survives:
            p = self.params
            ok = not (p.line_of_sight and _ground(sender, receiver)) or self._in_sight(
                sender, receiver
            )
            if ok and p.loss > 0:
                i, j = self.index[sender.name], self.index[receiver.name]
                ok = np.random.default_rng([p.seed, self.tick, i, j]).random() >= p.loss
            self._survives[key] = ok
        return self._survives[key]

    def _budget_met(self, ld: LogDistance, sender: Node, receiver: Node) -> bool:
        dr = sender.position[0] - receiver.position[0]
        dc = sender.position[1] - receiver.position[1]
        distance_m = math.hypot(dr, dc) * ld.cell_m
        i, j = self.index[sender.name], self.index[receiver.name]
        x = shadowing_db(self.params, self.tick, i, j)
        if ld.received_dbm(distance_m, ld.exponent, x) < ld.sensitivity_dbm:
            return False
        if ld.blocked_exponent is None or not _ground(sender, receiver):
            return True
        if ld.received_dbm(distance_m, ld.blocked_exponent, x) >= ld.sensitivity_dbm:
            return True  # met even through a wall: no need to look
        return self._in_sight(sender, receiver)

    def _in_sight(self, sender: Node, receiver: Node) -> bool:
        if self._sight_fn is None:
            raise ValueError("a line-of-sight radio model needs a line-of-sight function")
        key = frozenset((sender.position, receiver.position))
        if key not in self._sight:
            self._sight[key] = self._sight_fn(sender.position, receiver.position)
        return self._sight[key]


def _ground(a: Node, b: Node) -> bool:
    return not (a.aerial or b.aerial)
