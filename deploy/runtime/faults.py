"""Network faults as data: a schedule of partitions and host kills, counted in world ticks.

`--partition h2:100:60` cuts h2 off at tick 100 and heals it 60 ticks later; `--kill-host h3:150:40`
SIGKILLs every process of h3 at tick 150 and starts its `vpm host` again 40 ticks later. The
schedule is parsed and checked here, and carried out by one object (FaultRunner) that is told each
tick the world reports; what it really did, at the tick it saw, goes into summary.json's `faults`.
A fault never touches the radio model: it only makes processes late or absent.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass


class FaultError(ValueError):
    """A fault that cannot be carried out; the message names the option and the value."""


@dataclass(frozen=True)
class Partition:
    host: str
    at: int  # tick the host's link goes down
    ticks: int  # how many ticks later it comes back

    kind = "partition"


@dataclass(frozen=True)
class KillHost:
    host: str
    at: int  # tick every process of the host is killed
    restart_after: int  # ticks until it is started again (`vpm host`; h0: `vpm run --resume`)

    kind = "kill-host"


Fault = Partition | KillHost


def _triple(text: str, option: str, names: tuple[str, str, str]) -> tuple[str, int, int]:
    parts = text.split(":")
    if len(parts) != 3 or not parts[0] or not all(p.isdigit() for p in parts[1:]):
        raise FaultError(
            f"{option} {text!r}: expected {':'.join(names)}, e.g. h2:100:60 (ticks are integers)"
        )
    return parts[0], int(parts[1]), int(parts[2])


def parse_partition(text: str) -> Partition:
    host, at, ticks = _triple(text, "--partition", ("HOST", "FROM", "TICKS"))
    if ticks < 1:
        raise FaultError(f"--partition {text!r}: TICKS must be at least 1")
    return Partition(host, at, ticks)


def parse_kill(text: str) -> KillHost:
    host, at, after = _triple(text, "--kill-host", ("HOST", "AT", "RESTART_AFTER"))
    if after < 1:
        raise FaultError(f"--kill-host {text!r}: RESTART_AFTER must be at least 1")
    return KillHost(host, at, after)


def check_faults(faults: Sequence[Fault], hosts: Sequence[str], ticks: int) -> None:
    """Every fault names an emulated host and falls inside the run."""
    for f in faults:
        option = f"--{f.kind}"
        if f.host not in hosts:
            raise FaultError(f"{option}: no host {f.host!r} (the hosts are {', '.join(hosts)})")
        if f.at >= ticks:
            raise FaultError(f"{option} {f.host}:{f.at}: tick {f.at} is past the run's {ticks}")


@dataclass(frozen=True)
class Action:
    tick: int
    what: str  # "cut", "heal", "kill", "restart"
    fault: Fault


def schedule(faults: Sequence[Fault]) -> list[Action]:
    """Every action of every fault, in tick order (a heal or restart before a cut at one tick)."""
    actions = []
    for f in faults:
        if isinstance(f, Partition):
            actions += [Action(f.at, "cut", f), Action(f.at + f.ticks, "heal", f)]
        else:
            actions += [Action(f.at, "kill", f), Action(f.at + f.restart_after, "restart", f)]
    order = {"heal": 0, "restart": 1, "cut": 2, "kill": 3}
    return sorted(actions, key=lambda a: (a.tick, order[a.what]))


@dataclass(frozen=True)
class Operations:
    """What carrying out faults needs from the emulation."""

    set_link: Callable[[str, bool], None]
    kill_host: Callable[[str], object]
    start_host: Callable[[str], None]
    say: Callable[[str], None] = lambda text: None


class FaultRunner:
    """Carries out a schedule as the world's ticks go by, and records what it did."""

    def __init__(self, faults: Sequence[Fault], ops: Operations) -> None:
        self.pending = schedule(faults)
        self.ops = ops
        self.done: list[dict] = []  # summary.json's `faults`
        self._open: dict[Fault, dict] = {}

    def on_tick(self, tick: int) -> None:
        """Carry out every action due at or before `tick` (the world's latest reported tick)."""
        while self.pending and self.pending[0].tick <= tick:
            self._carry_out(self.pending.pop(0), tick)

    def _carry_out(self, action: Action, tick: int) -> None:
        f = action.fault
        if action.what == "cut":
            self.ops.set_link(f.host, False)
            self.ops.say(f"tick {tick}: cut {f.host} off the network for {f.ticks} ticks")
        elif action.what == "kill":
            self.ops.kill_host(f.host)
            self.ops.say(f"tick {tick}: killed every process of {f.host}")
        elif action.what == "heal":
            self.ops.set_link(f.host, True)
            self.ops.say(f"tick {tick}: {f.host} is back on the network")
        else:
            self.ops.start_host(f.host)
            self.ops.say(f"tick {tick}: started {f.host} again")
        if action.what in ("cut", "kill"):
            record = {"kind": f.kind, "host": f.host, "tick": tick, "ticks": None}
            self._open[f] = record
            self.done.append(record)
        else:
            record = self._open.pop(f)
            record["ticks"] = tick - record["tick"]

    def ends_pending(self) -> bool:
        """Whether a fault in force waits for its end (a heal or a restart)."""
        return any(a.what in ("heal", "restart") and a.fault in self._open for a in self.pending)

    def end_next(self, tick: int) -> None:
        """End the next fault in force now, at `tick`: the world's clock is waiting for it."""
        for action in self.pending:
            if action.what in ("heal", "restart") and action.fault in self._open:
                record = self._open[action.fault]
                self.pending.remove(action)
                self._carry_out(action, tick)
                record["ended_by"] = "the world's clock waiting for it"
                return

    def finish(self, tick: int) -> None:
        """The run is over: undo what is still in force (heal links, restart nothing), and note
        faults whose end the run did not reach."""
        for action in self.pending:
            if action.what == "heal":
                self.ops.set_link(action.fault.host, True)
            record = self._open.pop(action.fault, None)
            if record is not None:
                record["ticks"] = tick - record["tick"]
                record["ended_by"] = "end of run"
        self.pending = []
