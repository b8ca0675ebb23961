"""Agent checkpoints: a restored agent continues exactly as the one that was killed."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from agents.process import AGENT_OUTPUT, run_agent
from comms.messages import Command, Observation, encode
from deploy.runtime import checkpoint
from deploy.runtime.checkpoint import (
    CheckpointStore,
    ReplayError,
    StepStore,
    WorldStore,
    agent_references,
    world_references,
)
from deploy.scenario.config import load_scenario
from deploy.scenario.team import build_team, make_agent, make_lockstep
from world.server import ServerStats, advance


def _team(*sets: str):
    return build_team(load_scenario("paper-ugv", ['uav.policy="ppo"', *sets]))


def _shared(team) -> tuple:
    return agent_references(team)


def _drive(agents: dict, lock, ticks: range) -> list:
    """Step the whole team in lockstep; returns the commands."""
    out = []
    for _ in ticks:
        commands = {n: a.step(lock.observation(n)) for n, a in agents.items()}
        lock.advance(commands)
        out.append(commands)
    return out


def _save_steps(store, agents: dict, lock, name: str, ticks: int) -> list:
    """Step the whole team in lockstep, saving `name`'s every step; returns the commands."""
    out = []
    for _ in range(ticks):
        observations = {n: lock.observation(n) for n in agents}
        commands = {n: a.step(observations[n]) for n, a in agents.items()}
        store.save(agents[name], observations[name], commands[name])
        lock.advance(commands)
        out.append(commands)
    return out


@pytest.mark.parametrize(
    ("name", "based", "every"),
    [("ugv-1", False, 1), ("uav", False, 1), ("ugv-1", True, 7), ("uav", True, 7)],
)
def test_a_restored_agent_steps_exactly_as_the_original(
    tmp_path, monkeypatch, caplog, name, based, every
):
    if based:  # every array of more than 64 bytes kept as a base plus its changes
        monkeypatch.setattr(checkpoint, "BASE_MIN_BYTES", 64)
    team = _team()
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in team.names}
    store = StepStore(tmp_path, name, "run-1", _shared(team), every=every, every_s=1e9)
    commands = _save_steps(store, agents, lock, name, 25)[-1]
    # A new process: a fresh team and agent, then the checkpoint (whole at ticks 0, 7, 14, 21
    # when every=7; ticks 22-24 stepped again from its log).
    team2 = _team()
    fresh = make_agent(team2, name)
    caplog.set_level(logging.INFO)
    restored = StepStore(tmp_path, name, "run-1", _shared(team2), every=every).load(fresh)
    assert restored is not None and restored.tick == 24
    assert restored.command == commands[name]
    assert ("stepped 3 logged ticks again" in caplog.text) == (every == 7)
    # The original goes on; a replay of the same team from the start, with the restored agent
    # swapped in at tick 25, must give the same commands.
    later = _drive(agents, lock, range(10))
    lock_copy = make_lockstep(team)
    agents_copy = {n: make_agent(team, n) for n in team.names}
    _drive(agents_copy, lock_copy, range(25))
    agents_copy[name] = restored.agent
    replay = _drive(agents_copy, lock_copy, range(10))
    assert [c[name] for c in later] == [c[name] for c in replay]
    # Its map knowledge is the fresh agent's, not a copy.
    if name == "uav":
        assert restored.agent.occupancy is fresh.occupancy
    else:
        assert restored.agent.pm is fresh.pm


def test_damaged_or_foreign_checkpoints_are_not_used(tmp_path, caplog):
    team = _team()
    agent = make_agent(team, "ugv-0")
    store = CheckpointStore(tmp_path, "ugv-0", "run-1", _shared(team))
    store.save(agent, 7, Command("ugv-0", 7, (1,)))
    store.save(agent, 8, Command("ugv-0", 8, (2,)))
    newest = max(tmp_path.glob("ugv-0.*.ckpt"), key=lambda p: p.stat().st_mtime_ns)
    newest.write_bytes(newest.read_bytes()[:-100])  # torn by a crash
    restored = CheckpointStore(tmp_path, "ugv-0", "run-1", _shared(team)).load(agent)
    assert restored.tick == 7 and restored.command.moves == (1,)  # the previous one
    assert f"checkpoint {newest} is damaged" in caplog.text
    assert CheckpointStore(tmp_path, "ugv-0", "run-2", _shared(team)).load(agent) is None
    assert CheckpointStore(tmp_path / "none", "ugv-0", "run-1").load(agent) is None


def test_vpm_checkpoint_is_small(tmp_path):
    team = _team()
    agent = make_agent(team, "ugv-0")
    store = CheckpointStore(tmp_path, "ugv-0", "r", _shared(team))
    store.save(agent, 0, Command("ugv-0", 0))
    size = next(tmp_path.glob("*.ckpt")).stat().st_size
    assert size < 100_000  # the map and its visibility table are references, not copies
    uav = make_agent(team, "uav")
    CheckpointStore(tmp_path, "uav", "r", _shared(team)).save(uav, 0, Command("uav", 0))
    assert (tmp_path / "uav.0.ckpt").stat().st_size < 200_000  # the policy's weights too


class Link:
    """A scripted world: hands out observations, records what comes back."""

    def __init__(self, batches: list[list[Observation]]) -> None:
        self.batches = batches
        self.sent: list[Command] = []
        self.rejected = 0

    def observations(self, timeout: float) -> list[Observation]:
        return self.batches.pop(0) if self.batches else [Observation("a", 10, (0, 0))]

    def ignore(self, why: str) -> None:
        self.rejected += 1

    def send_command(self, cmd: Command) -> None:
        self.sent.append(cmd)

    def send_telemetry(self, telemetry) -> None:
        pass

    def flush_telemetry(self) -> None:
        pass

    def world_seen(self) -> bool:
        return True

    def world_gone(self) -> bool:
        return False


class Counting:
    name = "a"

    def __init__(self) -> None:
        self.steps: list[int] = []

    def step(self, obs: Observation) -> Command:
        self.steps.append(obs.tick)
        return Command("a", obs.tick, (len(self.steps) % 5,))

    def telemetry(self):
        from comms.messages import Telemetry

        return Telemetry("a", self.steps[-1] if self.steps else 0)


def test_a_checked_agent_whose_command_the_wire_refuses_saves_and_sends_nothing():
    """With `check` (a plug-in's process), a command the world's codec would refuse ends the loop
    with AGENT_OUTPUT before it is saved or sent; unchecked, it went out (and the world dropped it,
    then waited for another)."""

    class Leaper(Counting):  # a move past the five there are, at tick 2
        def step(self, obs: Observation) -> Command:
            command = super().step(obs)
            return Command("a", obs.tick, (7,)) if obs.tick == 2 else command

    def run(check: bool) -> tuple[int, list[int], list[int]]:
        saved: list[int] = []

        class Store:
            def save(self, agent, obs, command):
                saved.append(obs.tick)

            def full_due(self) -> bool:
                return False

        link = Link([[Observation("a", t, (0, 0))] for t in range(3)])
        rc = run_agent(Leaper(), link, 10, store=Store(), check=check)
        return rc, saved, [c.tick for c in link.sent]

    assert run(check=True) == (AGENT_OUTPUT, [0, 1], [0, 1])
    assert run(check=False) == (0, [0, 1, 2], [0, 1, 2])


def test_asked_again_it_answers_the_same_and_never_steps_twice():
    saved = []

    class Store:
        def save(self, agent, obs, command):
            saved.append((obs.tick, command))

        def full_due(self) -> bool:
            return False

    obs = [Observation("a", t, (0, 0)) for t in range(10)]
    agent = Counting()
    link = Link([[obs[3]], [obs[3]], [obs[4]], [obs[4], obs[4]], [obs[2]]])
    assert run_agent(agent, link, 10, store=Store(), resume=(2, Command("a", 2, (4,)))) == 0
    assert agent.steps == [3, 4]  # 2 was stepped before the restart; 3 and 4 once each
    assert [c.tick for c in link.sent] == [3, 3, 4, 4]
    assert link.sent[0] == link.sent[1] and link.sent[2] == link.sent[3]
    assert [t for t, _ in saved] == [3, 4]
    assert link.rejected == 1  # tick 2 again, behind its last answer's: ignored


def test_a_tick_stepped_after_a_gap_is_said_once_as_a_warning(caplog):
    """An agent that steps a tick without the one before (the world went on without it, or it
    came back from a checkpoint a power cut left behind the world's) says so: the run is not the
    clean run's from there. Later gaps are info, at powers of two (under skip they can come every
    tick). A restart that resumes where the world is says nothing."""
    obs = [Observation("a", t, (0, 0)) for t in range(10)]
    with caplog.at_level(logging.INFO, logger="agents.process"):
        link = Link([[obs[0]], [obs[3]], [obs[5]], [obs[7]], [obs[9]]])
        assert run_agent(Counting(), link, 10) == 0
    said = [(r.levelno, r.getMessage()) for r in caplog.records if "without" in r.getMessage()]
    assert [level for level, _ in said] == [logging.WARNING, logging.INFO, logging.INFO]
    assert "steps tick 3 without having stepped ticks 1..2:" in said[0][1]
    assert "steps tick 5 without having stepped tick 4:" in said[1][1] and "(gap 2;" in said[1][1]
    assert "steps tick 9 without having stepped tick 8:" in said[2][1] and "(gap 4;" in said[2][1]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="agents.process"):
        link = Link([[obs[3]], [obs[4]], [obs[5]]])
        assert run_agent(Counting(), link, 10, resume=(2, Command("a", 2, (4,)))) == 0
    assert not [r for r in caplog.records if "without" in r.getMessage()]


# --- the world's report log ---------------------------------------------------------------------


def _report(tick: int):
    import numpy as np

    from comms.messages import TickReport

    return TickReport(
        tick, tick / 1000, np.zeros((5, 2), np.int32), None, np.zeros((50, 50), np.uint8), (),
        sent=tick, delivered=0, dropped_range=0, dropped_other=0,
    )  # fmt: skip


def test_report_log_keeps_what_is_not_acked_across_a_restart(tmp_path):
    from deploy.runtime.checkpoint import ReportLog

    log = ReportLog(tmp_path, per_file=10)
    for tick in range(1, 26):
        log.append(_report(tick))
    assert len(list(tmp_path.glob("reports-*.log"))) == 3
    log.acked(12)  # a file goes when all of it is acked: 1..10 does, 11..20 stays
    assert [r.tick for r in log.unacked()] == list(range(11, 26))
    assert len(list(tmp_path.glob("reports-*.log"))) == 2
    log.close()
    # Killed while appending tick 25: a torn record.
    last = max(tmp_path.glob("reports-*.log"))
    last.write_bytes(last.read_bytes()[:-7])
    again = ReportLog(tmp_path, upto=25, per_file=10)
    assert [r.tick for r in again.unacked()] == list(range(11, 25))
    again.close()
    # Resumed at tick 17 (its newest checkpoint was damaged): what came later is cut off, and
    # the ticks the world runs again are appended after.
    resumed = ReportLog(tmp_path, upto=17, per_file=10)
    for tick in range(18, 31):
        resumed.append(_report(tick))
    assert [r.tick for r in resumed.unacked()] == list(range(11, 31))
    assert resumed.unacked()[-1].sent == 30
    resumed.acked(30)
    assert resumed.unacked() == [] and not list(tmp_path.glob("reports-*.log"))
    resumed.append(_report(31))
    assert [r.tick for r in resumed.unacked()] == [31]
    resumed.close()


def test_telemetry_log_keeps_an_agent_s_telemetry_until_acked_across_lives(tmp_path):
    from deploy.runtime.checkpoint import TelemetryLog

    def files() -> list[str]:
        return sorted(p.name for p in tmp_path.glob("ugv-0.telemetry.*.log"))

    log = TelemetryLog(tmp_path, "ugv-0", "run-a", per_file=10)
    assert log.kept == []
    for step in range(25):
        log.append(step, b"payload-%d" % step)
    assert files() == [f"ugv-0.telemetry.0001-{s:09d}.log" for s in (0, 10, 20)]
    log.acked(12)  # the telemetry of steps 0..11 is recorded: a file goes when all of it is
    assert len(files()) == 2
    # Killed while appending step 24: a torn record, cut off when the next life opens it.
    last = tmp_path / files()[-1]
    last.write_bytes(last.read_bytes()[:-3])
    again = TelemetryLog(tmp_path, "ugv-0", "run-a", per_file=10)
    assert again.kept == [(s, b"payload-%d" % s) for s in range(10, 24)]
    again.append(24, b"again-24")  # the next life's files come after the earlier life's
    assert files()[-1] == f"ugv-0.telemetry.0002-{24:09d}.log"
    again.acked(25)
    assert files() == []
    again.close()
    # Another run's files (the same folder used again) are removed, not taken up.
    TelemetryLog(tmp_path, "ugv-0", "run-a").append(3, b"x")
    assert TelemetryLog(tmp_path, "ugv-0", "run-b").kept == [] and files() == []
    assert TelemetryLog(tmp_path, "ugv-1", "run-a").kept == []  # (each agent its own)


# --- large arrays: a base file plus the items that changed --------------------------------------


class Belief:
    """State with large arrays, one of them held twice."""

    def __init__(self, n: int) -> None:
        self.values = np.linspace(0.0, 1.0, n)
        self.stamps = np.zeros(n, dtype=np.int32)
        self.same = self.values
        self.small = np.arange(5)


def test_large_arrays_come_back_bit_for_bit_from_a_base_and_their_changes(tmp_path):
    n = 20_000  # 160 KB of float64: kept as a base
    state = Belief(n)
    store = CheckpointStore(tmp_path, "ugv-0", "run-1")
    rng = np.random.default_rng(3)
    for tick in range(40):
        cells = rng.integers(0, n, 50)
        state.values[cells] = rng.random(50)
        state.stamps[cells] = tick
        state.values[7] = -0.0 if tick % 2 else 0.0  # equal as floats, not as bits
        state.values[8] = np.nan
        store.save(state, tick)
        got = CheckpointStore(tmp_path, "ugv-0", "run-1").load(Belief(n))
        assert got.tick == tick
        for name in ("values", "stamps", "small"):
            assert getattr(got.agent, name).tobytes() == getattr(state, name).tobytes(), (
                tick,
                name,
            )
        assert got.agent.same is got.agent.values  # one array, as it was
        assert got.agent.values.flags.writeable
    # Each checkpoint holds the changes only; bases come anew when the changes grow, and those
    # no generation refers to are gone.
    assert max(p.stat().st_size for p in tmp_path.glob("*.ckpt")) < 60_000
    assert 2 <= len(list(tmp_path.glob("*.base"))) <= 6
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_restarted_store_goes_on_from_the_bases_it_loaded(tmp_path):
    n = 20_000
    state = Belief(n)
    first = CheckpointStore(tmp_path, "ugv-0", "run-1")
    for tick in range(3):
        state.values[tick] = 5.0
        first.save(state, tick)
    bases = set(tmp_path.glob("*.base"))
    second = CheckpointStore(tmp_path, "ugv-0", "run-1")  # the process restarted
    restored = second.load(Belief(n)).agent
    restored.values[10] = 6.0
    second.save(restored, 3)
    second.save(restored, 4)
    assert set(tmp_path.glob("*.base")) == bases  # diffed against what it loaded: no new base
    got = CheckpointStore(tmp_path, "ugv-0", "run-1").load(Belief(n))
    assert got.tick == 4 and got.agent.values.tobytes() == restored.values.tobytes()


def test_a_damaged_base_makes_its_checkpoint_unusable(tmp_path, caplog):
    n = 20_000
    state = Belief(n)
    store = CheckpointStore(tmp_path, "ugv-0", "run-1")
    store.save(state, 1)
    state.values[:] = 2.0  # every item changed: a new base for tick 2
    store.save(state, 2)
    newest = max(tmp_path.glob("*.base"), key=lambda p: p.stat().st_mtime_ns)
    data = bytearray(newest.read_bytes())
    data[100] ^= 1
    newest.write_bytes(bytes(data))
    got = CheckpointStore(tmp_path, "ugv-0", "run-1").load(Belief(n))
    assert got.tick == 1 and (got.agent.values == np.linspace(0.0, 1.0, n)).all()
    assert "damaged" in caplog.text


def test_a_restored_world_with_based_arrays_goes_on_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint, "BASE_MIN_BYTES", 64)  # the latency field's arrays, too
    team = _team()
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in team.names}
    store = CheckpointStore(tmp_path, "world", "run-1", world_references(team, lock))
    for _ in range(15):
        _drive(agents, lock, range(1))
        store.save(lock, lock.tick)
    assert list(tmp_path.glob("world.*.base"))
    team2 = _team()
    fresh = make_lockstep(team2)
    restored = CheckpointStore(tmp_path, "world", "run-1", world_references(team2, fresh))
    twin = restored.load(fresh).agent
    for _ in range(10):
        commands = {n: a.step(lock.observation(n)) for n, a in agents.items()}
        assert all(encode(lock.observation(n)) == encode(twin.observation(n)) for n in agents)
        assert encode(lock.advance(commands)) == encode(twin.advance(commands))


# --- an agent's steps: a whole save every few, the observations logged in between ------------------


class Tally:
    """An agent whose command depends on every observation it has stepped."""

    name = "a"

    def __init__(self) -> None:
        self.total = 0
        self.tick = -1

    def step(self, obs: Observation) -> Command:
        self.total = (self.total * 31 + obs.position[0] + 7 * obs.tick) % 1_000_003
        self.tick = obs.tick
        return Command("a", obs.tick, (self.total % 5,))

    def telemetry(self):
        from comms.messages import Telemetry

        return Telemetry("a", self.tick, plan_s=float(self.total))


def _tally_run(store: StepStore, ticks: range, agent: Tally | None = None) -> Tally:
    """Step `agent` (a new Tally if None) through `ticks`, saving each step in `store`."""
    agent = Tally() if agent is None else agent
    for t in ticks:
        obs = Observation("a", t, (t % 4, 0))
        store.save(agent, obs, agent.step(obs))
    return agent


def test_every_kill_point_restores_the_state_of_the_last_step(tmp_path):
    """Whole saves at ticks 0, 5, 10, ...: a process killed after any step comes back with
    exactly the state and the command of that step, and the telemetry of every step since the
    whole save it resumed from (what a batch not sent yet may have held)."""
    for last in range(23):
        folder = tmp_path / str(last)
        twin = Tally()
        totals = [twin.step(Observation("a", t, (t % 4, 0))) and twin.total for t in range(23)]
        agent = _tally_run(StepStore(folder, "a", "r", every=5, every_s=1e9), range(last + 1))
        store = StepStore(folder, "a", "r", every=5)
        restored = store.load(Tally())
        assert (restored.tick, restored.agent.total) == (last, agent.total)
        assert restored.command == Command("a", last, (agent.total % 5,))
        whole = last - last % 5
        assert [(t.tick, t.plan_s) for t in store.replayed] == [
            (t, totals[t]) for t in range(whole, last + 1)
        ]


def test_a_torn_log_record_is_a_step_whose_command_was_never_sent(tmp_path):
    agent = _tally_run(StepStore(tmp_path, "a", "r", every=10, every_s=1e9), range(8))
    log_file = max(tmp_path.glob("a.*.steps"), key=lambda p: p.stat().st_mtime_ns)
    log_file.write_bytes(log_file.read_bytes()[:-3])  # the crash came in the last append
    restored = StepStore(tmp_path, "a", "r", every=10).load(Tally())
    assert restored.tick == 6
    twin = _tally_run(StepStore(tmp_path / "twin", "a", "r"), range(7))
    assert restored.agent.total == twin.total != agent.total


def test_a_log_that_follows_another_checkpoint_is_not_replayed(tmp_path):
    """A crash between a whole save and the start of its log leaves the log of an earlier save
    (or an earlier run) beside it: its records are not this checkpoint's."""
    _tally_run(StepStore(tmp_path / "old", "a", "r", every=100, every_s=1e9), range(20))
    store = StepStore(tmp_path, "a", "r", every=100, every_s=1e9)
    agent = _tally_run(store, range(1))  # one whole save, at tick 0, into generation 0
    stale = (tmp_path / "old" / "a.0.steps").read_bytes()  # ticks 1-19, after another tick 0
    (tmp_path / "a.0.steps").write_bytes(stale)
    restored = StepStore(tmp_path, "a", "r").load(Tally())
    assert (restored.tick, restored.agent.total) == (0, agent.total)


def test_a_restart_goes_on_logging_and_restores_again(tmp_path):
    store = StepStore(tmp_path, "a", "r", every=6, every_s=1e9)
    _tally_run(store, range(9))
    second = StepStore(tmp_path, "a", "r", every=6, every_s=1e9)
    _tally_run(second, range(9, 16), second.load(Tally()).agent)
    third = StepStore(tmp_path, "a", "r").load(Tally())
    assert (third.tick, third.agent.total) == (
        15,
        _tally_run(StepStore(tmp_path / "t", "a", "r"), range(16)).total,
    )


class Drifting(Tally):
    """Not a function of its state and observations: a replay cannot come out the same."""

    calls = 0

    def step(self, obs: Observation) -> Command:
        Drifting.calls += 1
        return Command("a", obs.tick, (Drifting.calls % 5,))


def test_a_replay_that_answers_otherwise_is_an_error(tmp_path):
    _tally_run(StepStore(tmp_path, "a", "r", every=10, every_s=1e9), range(4), Drifting())
    with pytest.raises(ReplayError, match="through tick 1"):
        StepStore(tmp_path, "a", "r").load(Drifting())


def test_with_no_time_between_whole_saves_nothing_is_logged(tmp_path):
    _tally_run(StepStore(tmp_path, "a", "r", every=100, every_s=0.0), range(5))
    assert {p.stat().st_size for p in tmp_path.glob("a.*.steps")} == {8 + 16}  # a header only


def test_a_restored_world_advances_again_through_its_logged_commands(tmp_path, caplog):
    """Whole saves after ticks 1, 6 and 11; ticks 12 and 13 come back from their commands."""
    team = _team()
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in team.names}
    store = WorldStore(tmp_path, "world", "run-1", world_references(team, lock), 5, 1e9)
    stats = ServerStats()
    for t in range(13):
        commands = {n: a.step(lock.observation(n)) for n, a in agents.items()}
        stats.rejected = t  # the server's counters move too
        state = (lock, stats.for_checkpoint(), advance(lock, commands, stats.rejected))
        store.save(lock.tick, state, [(n, encode(c)) for n, c in commands.items()])
    team2 = _team()
    fresh = make_lockstep(team2)
    caplog.set_level(logging.INFO)
    restored = WorldStore(tmp_path, "world", "run-1", world_references(team2, fresh)).load(fresh)
    twin, twin_stats, twin_report = restored.agent
    assert "stepped 2 logged ticks again, to tick 13" in caplog.text
    assert restored.tick == twin.tick == 13 and twin_stats.rejected == 12
    assert encode(twin_report) == encode(state[2])
    for _ in range(10):
        commands = {n: a.step(lock.observation(n)) for n, a in agents.items()}
        assert all(encode(lock.observation(n)) == encode(twin.observation(n)) for n in agents)
        assert encode(lock.advance(commands)) == encode(twin.advance(commands))


def test_two_restarts_in_a_row_go_on_from_the_later_of_two_saves_at_one_tick(tmp_path):
    """A restart saves what it loaded again, into the other generation, at the same tick: the
    next restart must take that save (whose log has the steps since), not the first."""
    _tally_run(StepStore(tmp_path, "a", "r", every=5, every_s=1e9), range(1))
    second = StepStore(tmp_path, "a", "r", every=5, every_s=1e9)
    agent = _tally_run(second, range(1, 4), second.load(Tally()).agent)  # tick 0, saved again
    third = StepStore(tmp_path, "a", "r").load(Tally())
    assert (third.tick, third.agent.total) == (3, agent.total)


def test_a_checkpoint_of_another_version_is_said_to_be_so(tmp_path, caplog):
    _tally_run(StepStore(tmp_path, "a", "r"), range(1))
    for path in tmp_path.glob("a.*.ckpt"):
        path.write_bytes(b"VPMCKPT1" + path.read_bytes()[8:])
    assert StepStore(tmp_path, "a", "r").load(Tally()) is None
    assert "of another version of vpm" in caplog.text
