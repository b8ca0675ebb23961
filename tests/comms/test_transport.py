"""Typed channels over real Zenoh sessions on loopback: garbage dropped and counted, presence, and
the agent loop of agents/process.py over an AgentLink."""

from __future__ import annotations

import logging
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from agents.process import run_agent, usable
from comms.keys import COORDINATOR, WORLD, Keys
from comms.messages import (
    Ack,
    Beacon,
    Command,
    Envelope,
    Observation,
    Telemetry,
    TelemetryBatch,
    encode,
)
from comms.session import free_port, loopback_endpoint, open_client, open_router
from comms.transport import TELEMETRY_MAX_BYTES, AgentLink, Presence, Receiver, Sender

KEYS = Keys("test-run")


@pytest.fixture
def pair():
    endpoint = loopback_endpoint(free_port())
    with open_router(endpoint) as router, open_client(endpoint) as client:
        yield router, client


def _settle() -> None:
    time.sleep(0.2)  # let declarations reach the other side


def test_keys_are_built_in_one_place():
    assert KEYS.obs("ugv-0") == "vpm/test-run/obs/ugv-0"
    assert KEYS.cmd("uav") == "vpm/test-run/cmd/uav"
    assert KEYS.telemetry("ugv-3") == "vpm/test-run/telemetry/ugv-3"
    assert KEYS.alive(WORLD) == "vpm/test-run/alive/world"
    assert KEYS.metrics == "vpm/test-run/metrics"
    assert KEYS.all_cmd == "vpm/test-run/cmd/*"
    assert KEYS.last_chunk(KEYS.obs("ugv-2")) == "ugv-2"
    for bad in ("a/b", "*", "", "x y"):
        with pytest.raises(ValueError):
            KEYS.obs(bad)
    with pytest.raises(ValueError):
        Keys("run/1")


@pytest.mark.timeout(60)
def test_receiver_passes_good_and_drops_bad(pair, caplog):
    router, client = pair
    rx = Receiver(router, KEYS.all_cmd, Command, max_bytes=4096)
    _settle()
    good = Command("ugv-0", 3, (1,), (Envelope("ugv-0", 3, Beacon((1, 2))),))
    bad = [
        b"\xc1\xff random",
        encode(good)[:10],
        msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": 1, "tick": 0}}),
        encode(Observation("ugv-0", 3, (0, 0))),  # a valid message of the wrong kind
        b"\x00" * 5000,  # over the cap
    ]
    with caplog.at_level(logging.WARNING, logger="comms.transport"):
        for payload in bad:
            client.put(KEYS.cmd("ugv-0"), payload)
        client.put(KEYS.cmd("ugv-1"), b"junk")
        client.put(KEYS.cmd("ugv-0"), encode(good))
        got = rx.recv(5)
    assert got == (KEYS.cmd("ugv-0"), good)
    assert rx.rejected == len(bad) + 1
    logged = [r for r in caplog.records if "dropped a bad payload" in r.getMessage()]
    assert len(logged) == 2  # once per key
    assert rx.recv(0.05) is None
    rx.close()


@pytest.mark.timeout(60)
def test_a_full_channel_drops_what_comes_after_and_says_so_once(pair, caplog):
    router, client = pair
    rx = Receiver(client, KEYS.obs("ugv-0"), Observation, maxsize=8)
    tx = Sender(router, KEYS.obs("ugv-0"))
    _settle()
    with caplog.at_level(logging.ERROR, logger="comms.transport"):
        for t in range(20):
            tx.send(Observation("ugv-0", t, (0, 0)))
        deadline = time.monotonic() + 10
        while rx.channel.overflowed < 12 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert rx.channel.overflowed == 12
    assert [m.tick for _, m in rx.drain()] == list(range(8))  # the first ones, in order
    assert rx.recv(0.05) is None  # and a wait that times out gives nothing
    assert len([r for r in caplog.records if "is full" in r.getMessage()]) == 1
    tx.send(Observation("ugv-0", 20, (0, 0)))  # room again
    got = rx.recv(5)
    assert got is not None and got[1].tick == 20
    rx.close()


@pytest.mark.timeout(60)
def test_sender_round_trip_keeps_order(pair):
    router, client = pair
    rx = Receiver(client, KEYS.obs("ugv-0"), Observation)
    tx = Sender(router, KEYS.obs("ugv-0"))
    _settle()
    for t in range(200):
        tx.send(Observation("ugv-0", t, (t % 7, 1)))
    ticks = []
    while len(ticks) < 200:
        got = rx.recv(5)
        assert got is not None
        ticks.append(got[1].tick)
    assert ticks == list(range(200))


@pytest.mark.timeout(60)
def test_presence_sees_up_and_down(pair):
    router, client = pair
    world = Presence(router, KEYS, WORLD)
    coord = Presence(client, KEYS, COORDINATOR)
    assert world.wait_for([WORLD, COORDINATOR], 5) == set()
    assert coord.wait_for([WORLD], 5) == set()
    coord.close()
    assert world.wait_gone(COORDINATOR, 5) is False
    assert world.gone(COORDINATOR) and not world.gone(WORLD)
    world.close()


def _telemetry_pair(router: zenoh.Session, client: zenoh.Session):
    """An agent's link on `client`, the coordinator's ack sender on `router`, and what the
    coordinator would receive: `batches(timeout)`, the ticks of each batch that comes within
    `timeout` (then 0.5 s for each further one)."""
    tel_in = Receiver(router, KEYS.all_telemetry, TelemetryBatch, TELEMETRY_MAX_BYTES)
    acks = Sender(router, KEYS.ack)
    link = AgentLink(client, KEYS, "ugv-0")
    _settle()

    def batches(timeout: float = 5.0) -> list[list[int]]:
        out = []
        while (got := tel_in.recv(timeout if not out else 0.5)) is not None:
            out.append([t.tick for t in got[1].items])
        return out

    return link, acks, batches


@pytest.mark.timeout(60)
def test_telemetry_goes_in_batches_and_is_sent_again_for_a_new_coordinator(pair, monkeypatch):
    import comms.transport as transport

    monkeypatch.setattr(transport, "TELEMETRY_FLUSH_S", 0.3)
    router, client = pair
    link, acks, batches = _telemetry_pair(router, client)

    for t in range(20):
        link.send_telemetry(Telemetry("ugv-0", t))
    assert batches() == [list(range(8)), list(range(8, 16))]  # 16..19 wait for more
    time.sleep(0.35)
    link.world_seen()  # (the loop's idle look): what waited TELEMETRY_FLUSH_S goes
    assert batches() == [list(range(16, 20))]
    acks.send(Ack(10))  # the coordinator recorded the reports up to 10: telemetry of 0..9
    link.send_telemetry(Telemetry("ugv-0", 20))
    link.flush_telemetry()
    assert batches() == [[20]]
    coordinator = Presence(router, KEYS, COORDINATOR)  # a coordinator (re)starts: all kept again
    deadline = time.monotonic() + 5
    while not (again := batches(0.2)) and time.monotonic() < deadline:
        link.world_seen()
    assert again == [list(range(10, 21))]
    # Recorded without them (the coordinator gave up on this agent): unsent ones go too.
    for t in range(21, 24):
        link.send_telemetry(Telemetry("ugv-0", t))
    acks.send(Ack(24))  # (at most one past the newest: the next report)
    deadline = time.monotonic() + 5
    while link.acked < 24 and time.monotonic() < deadline:
        link.world_seen()
    link.flush_telemetry()
    assert batches(0.3) == []
    coordinator.close()
    link.close()


@pytest.mark.timeout(60)
def test_telemetry_sent_again_goes_with_every_batch_until_acked(pair, monkeypatch):
    """What an agent sends again when a coordinator comes back may be lost once more (its routes
    can lag its token after a partition): each batch of the next AGAIN_S, and the first after,
    carries it ahead of the new steps, unless the coordinator acked it. A coordinator's first
    appearance starts none of it."""
    import comms.transport as transport

    monkeypatch.setattr(transport, "AGAIN_S", 30.0)
    router, client = pair
    link, acks, batches = _telemetry_pair(router, client)

    def coordinator_up() -> Presence:
        coordinator = Presence(router, KEYS, COORDINATOR)
        deadline = time.monotonic() + 5
        while not (again := batches(0.2)) and time.monotonic() < deadline:
            link.world_seen()
        assert again == [[t for t, _ in link._kept]]  # all kept, sent again
        return coordinator

    def step(tick: int) -> list[list[int]]:
        link.send_telemetry(Telemetry("ugv-0", tick))
        link.flush_telemetry()
        return batches()

    def acked(tick: int) -> None:
        acks.send(Ack(tick))  # the steps before `tick` are recorded
        deadline = time.monotonic() + 5
        while link.acked < tick and time.monotonic() < deadline:
            link.world_seen()

    assert [step(t) for t in range(2)] == [[[0]], [[1]]]
    first = coordinator_up()  # its first appearance
    assert step(2) == [[2]]
    first.close()
    coordinator = coordinator_up()  # back
    assert step(3) == [[0, 1, 2, 3]]  # (as if the first time again had been lost)
    acked(1)
    assert step(4) == [[1, 2, 4]]  # 1 and 2, sent again, were not acked at 1
    acked(3)
    assert step(5) == [[5]]  # they were at 3
    # Past AGAIN_S the next batch is the last to carry them, acked or not.
    coordinator.close()
    monkeypatch.setattr(transport, "AGAIN_S", 0.0)
    coordinator = coordinator_up()
    assert step(6) == [[3, 4, 5, 6]]
    assert step(7) == [[7]]
    coordinator.close()
    link.close()


@pytest.mark.timeout(60)
def test_an_agent_restarted_sends_what_its_earlier_life_kept(pair, tmp_path):
    """With a TelemetryLog, what a killed agent kept (sent or not) is on disk: its restart
    sends it again once a coordinator is up, once, and not the steps it steps again from its
    checkpoint."""
    from deploy.runtime.checkpoint import TelemetryLog

    router, client = pair
    tel_in = Receiver(router, KEYS.all_telemetry, TelemetryBatch, TELEMETRY_MAX_BYTES)
    first = AgentLink(client, KEYS, "ugv-0", TelemetryLog(tmp_path, "ugv-0", "run-a"))
    _settle()
    for t in range(11):  # 0..7 sent, 8..10 not yet: the process is then killed (not closed)
        first.send_telemetry(Telemetry("ugv-0", t, plan_s=1.0))
    assert [t.tick for t in tel_in.recv(5)[1].items] == list(range(8))
    log = TelemetryLog(tmp_path, "ugv-0", "run-a")
    assert [step for step, _ in log.kept] == list(range(11))
    again = AgentLink(client, KEYS, "ugv-0", log)
    assert log.kept == []  # (handed over)
    for t in range(6, 14):  # replayed from its checkpoint of step 6, then three new steps
        again.send_telemetry(Telemetry("ugv-0", t, plan_s=2.0))
    again.flush_telemetry()
    assert [t.tick for t in tel_in.recv(5)[1].items] == [11, 12, 13]
    coordinator = Presence(router, KEYS, COORDINATOR)  # then a coordinator comes up
    deadline = time.monotonic() + 5
    while (got := tel_in.recv(0.1)) is None and time.monotonic() < deadline:
        again.world_seen()
    items = list(got[1].items)
    assert [(t.tick, t.plan_s) for t in items] == [(t, 1.0) for t in range(11)] + [
        (11, 2.0),
        (12, 2.0),
        (13, 2.0),
    ]
    again.world_seen()
    assert tel_in.recv(0.3) is None
    coordinator.close()
    again.close()
    # Another run's log in the same folder is not taken up.
    assert TelemetryLog(tmp_path, "ugv-0", "run-b").kept == []


def test_usable_observations():
    obs = Observation("ugv-0", 5, (0, 0))
    assert usable(obs, "ugv-0", -1, 10) and usable(obs, "ugv-0", 4, 10)
    assert not usable(obs, "ugv-1", -1, 10)
    assert not usable(obs, "ugv-0", 5, 10)  # not newer
    assert not usable(Observation("ugv-0", 10, (0, 0)), "ugv-0", -1, 10)  # past the run


class Echo:
    """An agent that moves east and says where it is."""

    name = "ugv-0"

    def __init__(self) -> None:
        self.ticks: list[int] = []

    def step(self, obs: Observation) -> Command:
        self.ticks.append(obs.tick)
        return Command(
            self.name, obs.tick, (3,), (Envelope(self.name, obs.tick, Beacon(obs.position)),)
        )

    def telemetry(self) -> Telemetry:
        return Telemetry(self.name, self.ticks[-1], path=np.zeros((1, 2), np.int32))


@pytest.mark.timeout(60)
def test_agent_loop_over_a_real_link(pair):
    router, client = pair
    ticks = 5
    world = Presence(router, KEYS, WORLD)
    obs_out = Sender(router, KEYS.obs("ugv-0"))
    cmd_in = Receiver(router, KEYS.all_cmd, Command)
    tel_in = Receiver(router, KEYS.all_telemetry, TelemetryBatch, TELEMETRY_MAX_BYTES)
    agent, result = Echo(), {}
    link = AgentLink(client, KEYS, "ugv-0")

    def loop() -> None:
        result["rc"] = run_agent(agent, link, ticks, poll_s=0.05)

    thread = threading.Thread(target=loop, daemon=True)  # (a failure here leaves it running)
    thread.start()
    assert world.wait_for(["ugv-0"], 5) == set()
    obs_out.send(Observation("ugv-0", 10**6, (0, 0)))  # far future: ignored, counted
    obs_out.send(Observation("ugv-1", 0, (0, 0)))  # not its own: ignored, counted
    obs_out.send(Observation("ugv-0", 0, (0, 0)))
    router.put(KEYS.obs("ugv-0"), b"\xc1 garbage")
    for t in range(ticks):
        if t:
            obs_out.send(Observation("ugv-0", t, (0, t)))
        key, cmd = cmd_in.recv(5)
        assert key == KEYS.cmd("ugv-0") and cmd.tick == t and cmd.moves == (3,)
    # Fewer steps than a batch: their telemetry comes in one, after the run's last step.
    key, batch = tel_in.recv(5)
    assert key == KEYS.telemetry("ugv-0") and [t.tick for t in batch.items] == list(range(ticks))
    assert tel_in.recv(0) is None
    world.close()  # the world going away after the last tick ends the loop
    thread.join(10)
    assert result == {"rc": 0} and agent.ticks == list(range(ticks))
    assert link.rejected == 3
    link.close()
