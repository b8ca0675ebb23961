"""End to end: `vpm run` as real processes on loopback, watched and poked by an outside Zenoh client."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from launching import kill_run, same_as_inprocess, vpm_command

from comms.messages import (
    Ack,
    BadMessage,
    Command,
    GaveUp,
    Observation,
    TickReport,
    decode,
    encode,
)
from comms.session import free_port
from deploy.output.diff import diff_runs
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

QUICK = ['ugv.planner="random"', 'uav.policy="greedy"', "ticks=60"]
RUN = "vpm/*"  # every run's keys start vpm/<run>/


def _env() -> dict:
    return {**os.environ, "RERUN_ANALYTICS": "0"}


@pytest.fixture
def launch(tmp_path):
    """Start `vpm run ... --out DIR --listen ENDPOINT` as a process; always cleaned up."""
    started: list[tuple[subprocess.Popen, Path]] = []

    def start(*args: str, name: str = "run") -> tuple[subprocess.Popen, Path, str]:
        out = tmp_path / name
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = subprocess.Popen(
            [
                *vpm_command(),
                "run",
                *args,
                "--out",
                str(out),
                "--listen",
                endpoint,
                "--no-progress",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(),
            start_new_session=True,
            preexec_fn=_like_a_terminal,
        )
        started.append((proc, out))
        return proc, out, endpoint

    yield start
    for proc, out in started:
        kill_run(proc, out)


def _like_a_terminal() -> None:
    """Ctrl-C as a user at a terminal sends it. A suite started in the background by a
    non-interactive shell (`.ci/run &`) ignores SIGINT and SIGQUIT, and children inherit an
    ignored signal: Python then never turns SIGINT into KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _sets(*sets: str) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


def _finish(proc: subprocess.Popen, timeout: float = 150) -> tuple[str, str]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"rc {proc.returncode}\n{out}\n{err}"
    return out, err


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _inprocess(*sets: str) -> dict:
    return run_inprocess(load_scenario("paper-ugv", list(sets)), None, progress=False)


def _client(endpoint: str) -> zenoh.Session:
    """A plain Zenoh client, built here without the project's code."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _connect(endpoint: str, out: Path, timeout: float = 60) -> zenoh.Session:
    deadline = time.monotonic() + timeout
    while not (out / "world.ready").is_file():
        assert time.monotonic() < deadline, "the world server never came up"
        time.sleep(0.05)
    return _client(endpoint)


class Tap:
    """Everything a run publishes, as seen from outside: (key, payload bytes)."""

    def __init__(self, session: zenoh.Session, key_expr: str = "vpm/**") -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        # Only what came from the run: not what this session publishes itself.
        self.sub = session.declare_subscriber(
            key_expr, self._on, allowed_origin=zenoh.Locality.REMOTE
        )

    def _on(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def take(self) -> list[tuple[str, bytes]]:
        with self.lock:
            return list(self.samples)

    def last_tick(self) -> int:
        """The run's latest tick; our own garbage (tick 10**6 or undecodable) is not the run's."""
        ticks = [0]
        for key, payload in self.take():
            if key.endswith("/metrics"):
                with contextlib.suppress(BadMessage):
                    ticks.append(decode(payload, TickReport).tick)
        return max(t for t in ticks if t < 10**6)

    def wait_tick(self, tick: int, timeout: float = 90) -> None:
        deadline = time.monotonic() + timeout
        while self.last_tick() < tick:
            assert time.monotonic() < deadline, f"tick {tick} never came"
            time.sleep(0.05)


def _rrd(*args: str) -> subprocess.CompletedProcess:
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run(
        [str(rerun), "rrd", *args], capture_output=True, text=True, timeout=60, env=_env()
    )


def _metric_rows(rrd: Path, entity: str = "/metrics/avg_latency") -> int:
    """How many values of `entity` the recording holds over all ticks (its chunks' rows)."""
    listing = _rrd("print", "-v", str(rrd)).stdout.splitlines()
    column = f"- {entity} - data columns: [{entity}@Scalars"
    return sum(int(line.split(" with ")[1].split()[0]) for line in listing if column in line)


def _recorded_whole(out: Path, ticks: int) -> None:
    """run.rrd verifies, holds every tick's metrics exactly once, and no segment is left."""
    assert _rrd("verify", str(out / "run.rrd")).returncode == 0
    assert _metric_rows(out / "run.rrd") == ticks
    assert not (out / "segments").exists()


def _same_as_inprocess(out: Path, summary: dict, *sets: str) -> dict:
    """The distributed run in `out` is the in-process run of the same settings (`vpm diff`): its
    result bit for bit, its radio's counts, and its recording tick by tick (every tick's metrics
    once, each agent's beliefs and plans)."""
    _recorded_whole(out, load_scenario("paper-ugv", list(sets)).ticks)
    return same_as_inprocess(out, summary, list(sets), out.parent / f"{out.name}-inprocess")


@pytest.mark.timeout(240)
def test_distributed_equals_inprocess_and_records(launch, tmp_path):
    from deploy.cli import main

    proc, out, endpoint = launch(*_sets(*QUICK))
    stdout, _ = _finish(proc)
    assert endpoint in stdout and str(out / "summary.json") in stdout
    dist = _summary(out)
    assert (
        main(["run", *_sets(*QUICK), "--inprocess", "--no-progress", "--out", str(tmp_path / "ip")])
        == 0
    )
    local = _summary(tmp_path / "ip")
    assert dist["mode"] == "distributed" and dist["complete"] and dist["ticks"] == 60
    assert dist["latency_per_tick"] == local["latency_per_tick"]  # bit-identical floats
    assert dist["messages"] == local["messages"]
    assert dist["messages"]["dropped_range"] > 0 and dist["messages"]["delivered"] > 0
    assert dist["deadline_misses"] == 0 and dist["restarts"] == 0
    assert dist["telemetry_missing"] == 0  # every step's telemetry recorded, though batched
    assert dist["listen"] == endpoint
    names = {p["name"] for p in dist["processes"]}
    assert {"world", "coordinator", "uav", *(f"ugv-{i}" for i in range(5))} <= names
    assert _rrd("verify", str(out / "run.rrd")).returncode == 0
    stats = _rrd("stats", str(out / "run.rrd")).stdout
    for path in ("world/occupancy", "world/latency", "ugv/0", "ugv/4/trail", "uav/fov",
                 "uav/particles", "metrics/avg_latency", "metrics/radio/dropped_range"):  # fmt: skip
        assert path in stats, path
    found = diff_runs(out, tmp_path / "ip")  # every tick's beliefs and plans came, in place
    assert found.same and found.results, f"{found}\n{found.detail}"


@pytest.mark.timeout(240)
def test_vpm_planners_distributed_equal_inprocess(launch):
    """The central claim with the real planner: beliefs, latency shares, gossip and the UAV's
    sightings all cross process boundaries, and the run is still bit-identical."""
    sets = ['ugv.planner="vpm"', "ticks=40", "map.rows=30", "map.cols=30", "map.obstacles=4",
            "ugv.comm_range=10", "ugv.tq=15"]  # fmt: skip
    proc, out, _ = launch(*_sets(*sets))
    _finish(proc)
    dist = _summary(out)
    local = _same_as_inprocess(out, dist, *sets)
    assert dist["messages"] == local["messages"] and dist["messages"]["delivered"] > 0


@pytest.mark.timeout(240)
def test_outside_client_sees_one_obs_and_cmd_key_per_agent(launch):
    proc, out, endpoint = launch(*_sets(*QUICK, "ticks=90"), "--rate", "30")
    with _connect(endpoint, out) as session:
        tap = Tap(session)
        _finish(proc)
        time.sleep(0.2)
        samples = tap.take()
    agents = {"uav", *(f"ugv-{i}" for i in range(5))}
    obs_keys = {k.rsplit("/", 1)[1] for k, _ in samples if k.split("/")[2] == "obs"}
    cmd_keys = {k.rsplit("/", 1)[1] for k, _ in samples if k.split("/")[2] == "cmd"}
    assert obs_keys == agents and cmd_keys == agents
    kinds = {k.split("/")[2] for k, _ in samples}
    assert kinds == {"obs", "cmd", "metrics", "telemetry", "ack"}
    seen_ticks = set()
    for key, payload in samples:
        raw = msgpack.unpackb(payload, raw=False)  # every payload is plain msgpack
        assert raw["v"] == 1
        kind, agent = key.split("/")[2], key.rsplit("/", 1)[1]
        if kind == "obs":
            obs = decode(payload, Observation)
            assert obs.agent == agent
            assert all(env.sender != agent and env.to in (None, agent) for env in obs.inbox)
            assert obs.teammates == ()
            if agent != "uav":
                assert obs.detections == ()
            seen_ticks.add((agent, obs.tick))
        elif kind == "cmd":
            assert decode(payload, Command).agent == agent
    # The client joins as the run starts: it may miss the first ticks, never later ones. The
    # observation of tick 90, one past the last, is the world's word that the run is over.
    for agent in agents:
        ticks = sorted(t for a, t in seen_ticks if a == agent)
        assert ticks == list(range(ticks[0], 91)) and ticks[0] < 60


@pytest.mark.timeout(240)
def test_ugvs_out_of_range_never_hear_each_other(launch):
    far = ["ugv.planner=\"stay\"", "ugv.count=2", "ugv.start=[[0, 0], [49, 49]]",
           "map.obstacles=0", "uav.enabled=false", "ticks=90"]  # fmt: skip
    proc, out, endpoint = launch(*_sets(*far), "--rate", "30")
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/obs/*")
        _finish(proc)
        time.sleep(0.2)
        samples = tap.take()
    summary = _summary(out)
    assert summary["messages"]["delivered"] == 0  # over the whole run
    assert summary["messages"]["dropped_range"] == summary["messages"]["sent"] == 2 * 90
    assert len(samples) >= 2 * 30  # what the outside client saw, once it had joined
    for _, payload in samples:
        assert decode(payload, Observation).inbox == ()


@pytest.mark.timeout(240)
def test_killed_agent_is_restarted_and_rejoins_under_skip(launch):
    proc, out, endpoint = launch(*_sets(*QUICK, "ticks=150"), "--rate", "25", "--on-fault", "skip")
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/metrics")
        tap.wait_tick(20)
        before = {p["name"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
        os.kill(before["ugv-1"], signal.SIGKILL)
        _, err = _finish(proc)
    summary = _summary(out)
    after = {p["name"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
    assert after["ugv-1"] != before["ugv-1"]
    assert summary["restarts"] == 1 and summary["restarts_by_agent"] == {"ugv-1": 1}
    assert summary["complete"] and summary["ticks"] == 150
    assert [name for name, _ in summary["rejoined"]] == ["ugv-1"]
    assert 0 < summary["deadline_misses"] < 150  # the clock went on without it
    assert summary["deadline_misses_by_agent"]["ugv-1"] == summary["deadline_misses"]
    assert "restarting ugv-1" in err


def _pids(out: Path) -> dict[str, int]:
    return {p["name"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}


def _kill_during_run(
    launch,
    ticks: int,
    rate: str,
    kills: list[tuple[int, tuple[str, ...]]],
    extra: tuple = (),
    flags: tuple = (),
    sealed: bool = False,
):
    """A QUICK run of `ticks` at `rate` (and the `extra` sets, and `vpm run`'s `flags`) in which,
    at each (tick, names) of `kills`, those processes are killed with SIGKILL (one killed before,
    once its restart is up; with `sealed`, not before the coordinator sealed a segment); returns
    the run's folder, its summary and the supervisor's stderr."""
    proc, out, endpoint = launch(*_sets(*QUICK, f"ticks={ticks}", *extra), "--rate", rate, *flags)
    killed: dict[str, int] = {}
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/metrics")
        for at, names in kills:
            tap.wait_tick(at)
            deadline = time.monotonic() + 60
            while sealed and not list((out / "segments").glob("*.meta")):
                assert time.monotonic() < deadline, "the coordinator never sealed a segment"
                time.sleep(0.05)
            deadline = time.monotonic() + 60
            while any(_pids(out)[n] == killed.get(n) for n in names):  # a restart under way
                assert time.monotonic() < deadline
                time.sleep(0.1)
            pids = _pids(out)
            for name in names:
                os.kill(pids[name], signal.SIGKILL)
                killed[name] = pids[name]
        _, err = _finish(proc)
    return out, _summary(out), err


@pytest.mark.timeout(300)
def test_kill_9_of_agents_leaves_the_result_bit_identical(launch):
    """kill -9 of a UGV and the UAV in the same tick, then of the UGV again: each resumes from
    its checkpoint, the clock waits for it, and the run equals the clean in-process run. Traced
    (--trace): a killed process leaves no timeline, and its restart's is read in its place."""
    rng = np.random.default_rng()
    ticks = 150
    first = int(rng.integers(0.2 * ticks, 0.5 * ticks))
    second = int(rng.integers(0.6 * ticks, 0.8 * ticks))
    kills = [(first, ("ugv-1", "uav")), (second, ("ugv-1",))]
    out, summary, _ = _kill_during_run(launch, ticks, "25", kills, flags=("--trace",))
    _same_as_inprocess(out, summary, *QUICK, f"ticks={ticks}")
    assert summary["restarts_by_agent"] == {"ugv-1": 2, "uav": 1}
    assert summary["deadline_misses"] == 0 and summary["complete"]
    # Telemetry not sent yet when a process died is made again by its restart.
    assert summary["telemetry_missing"] == 0
    assert "resumed ugv-1 from its checkpoint" in (out / "logs" / "ugv-1.log").read_text()
    from deploy.output.trace import breakdown, load

    traces = load([out])
    assert sum(t.name == "ugv-1" for t in traces) == 1  # the two killed wrote none
    traced = breakdown(traces)
    assert traced["ticks"] == ticks and traced["agents"]["ugv-1"]["own_work"] is not None


@pytest.mark.timeout(300)
@pytest.mark.parametrize(
    "name, ticks, rate, kill_from",
    # The coordinator is killed after its first seal (600 ticks, or 10 s), so it goes on from a
    # sealed segment; a kill before any seal is tested below (killed with the world).
    [("world", 120, "25", 24), ("coordinator", 1000, "100", 620)],
)
def test_kill_9_of_the_world_or_the_coordinator_loses_nothing(launch, name, ticks, rate, kill_from):
    """Killed at a random tick, the world is restarted from its checkpoint of the last tick on
    the same endpoint (every client reconnects), the coordinator from its sealed segments (the
    world and the agents send again what it had not sealed): the result and the recording equal
    a clean run's."""
    at = int(np.random.default_rng().integers(kill_from, 0.8 * ticks + 1))
    sealed = name == "coordinator"
    out, summary, err = _kill_during_run(launch, ticks, rate, [(at, (name,))], sealed=sealed)
    assert summary["restarts_by_agent"] == {name: 1}, err
    assert summary["complete"] and summary["deadline_misses"] == 0
    assert summary["messages"]["rejected_bad"] == 0
    assert summary["telemetry_missing"] == 0
    said = (out / "logs" / f"{name}.log").read_text()
    assert (
        "resumed the world from its checkpoint" if name == "world" else "resumed from sealed"
    ) in said
    _same_as_inprocess(out, summary, *QUICK, f"ticks={ticks}")


@pytest.mark.timeout(300)
def test_kill_9_of_the_world_restores_its_based_arrays_exactly(launch):
    """On a 110x110 map the world's latency field holds arrays of more than 64 KB, which its
    checkpoints keep as base files plus the items changed (deploy/runtime/checkpoint.py): killed
    at a random tick, the world resumes from them, and the result is the clean run's."""
    ticks, big = 80, ("map.rows=110", "map.cols=110", "map.obstacles=40")
    at = int(np.random.default_rng().integers(0.3 * ticks, 0.7 * ticks))
    out, summary, err = _kill_during_run(launch, ticks, "25", [(at, ("world",))], big)
    assert list((out / "checkpoints").glob("world.*.base")), "the world's arrays were not based"
    expected = _inprocess(*QUICK, f"ticks={ticks}", *big)["latency_per_tick"]
    assert summary["latency_per_tick"] == expected
    assert summary["restarts_by_agent"] == {"world": 1}, err
    assert summary["complete"] and summary["deadline_misses"] == 0
    assert "resumed the world from its checkpoint" in (out / "logs" / "world.log").read_text()


@pytest.mark.timeout(300)
def test_world_and_coordinator_killed_in_the_same_tick(launch):
    ticks = 150
    at = int(np.random.default_rng().integers(0.2 * ticks, 0.8 * ticks))
    out, summary, err = _kill_during_run(launch, ticks, "25", [(at, ("world", "coordinator"))])
    assert summary["restarts_by_agent"] == {"world": 1, "coordinator": 1}, err
    assert summary["complete"] and summary["deadline_misses"] == 0
    assert summary["telemetry_missing"] == 0
    _same_as_inprocess(out, summary, *QUICK, f"ticks={ticks}")


@pytest.mark.timeout(300)
def test_a_run_killed_whole_is_resumed_to_the_same_result(launch, tmp_path):
    """kill -9 of the supervisor and every process of the run, then `vpm run --resume DIR`: the
    run goes on from its checkpoints, report log and sealed segments to the clean result. A
    second --resume says the run is finished and changes nothing."""
    ticks = 300
    at = int(np.random.default_rng().integers(0.2 * ticks, 0.8 * ticks))
    proc, out, endpoint = launch(*_sets(*QUICK, f"ticks={ticks}"), "--rate", "40")
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/metrics")
        tap.wait_tick(at)
        kill_run(proc, out)
    assert not (out / "summary.json").exists()
    resume = [*vpm_command(), "run", "--resume", str(out), "--no-progress"]
    done = subprocess.run(resume, capture_output=True, text=True, timeout=200, env=_env())
    assert done.returncode == 0, done.stderr
    summary = _summary(out)
    assert summary["complete"] and summary["resumes"] == 1 and summary["deadline_misses"] == 0
    # Each agent's telemetry log: what the killed ones kept and their checkpoints do not hold.
    assert summary["telemetry_missing"] == 0
    _same_as_inprocess(out, summary, *QUICK, f"ticks={ticks}")
    again = subprocess.run(resume, capture_output=True, text=True, timeout=60, env=_env())
    assert again.returncode == 0 and "finished; nothing to do" in again.stdout
    assert _summary(out) == summary


def test_resume_of_a_folder_without_a_run_fails_clearly(tmp_path):
    from deploy.cli import main

    assert main(["run", "--resume", str(tmp_path)]) == 1
    assert main(["run", "--resume", str(tmp_path), "--ticks", "5"]) == 2


@pytest.mark.timeout(300)
def test_a_stopped_agent_is_detected_restarted_and_changes_nothing(launch):
    """SIGSTOP of a UGV (it would stay stopped for good): its heartbeat stops, the supervisor
    kills and restarts it from its checkpoint, and the run equals the clean one, in far less
    extra wall time than the 60 s a person would wait."""
    ticks = 120
    proc, out, endpoint = launch(*_sets(*QUICK, f"ticks={ticks}"), "--rate", "25")
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/metrics")
        tap.wait_tick(40)
        os.kill(_pids(out)["ugv-2"], signal.SIGSTOP)
        stopped = time.monotonic()
        _, err = _finish(proc)
        waited = time.monotonic() - stopped
    summary = _summary(out)
    assert summary["latency_per_tick"] == _inprocess(*QUICK, f"ticks={ticks}")["latency_per_tick"]
    assert summary["restarts_by_agent"] == {"ugv-2": 1} and summary["deadline_misses"] == 0
    assert "ugv-2 has not moved" in err
    assert waited < 45  # 80 ticks at 25 Hz, plus about 10 s to notice and a restart


def _garbage(agent_keys: list[str], run: str) -> list[tuple[str, bytes]]:
    """Bad payloads for every key of the run: random, truncated, oversized, wrong kind, future,
    a host giving up on agents the run does not have."""
    rng = np.random.default_rng(0)
    good_cmd = encode(Command("ugv-0", 10**6, (1,)))
    good_obs = encode(Observation("ugv-0", 10**6, (0, 0)))  # another agent's, far in the future
    junk = [
        rng.bytes(64),
        good_cmd[: len(good_cmd) // 2],
        msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": 3, "tick": "x"}}),
        msgpack.packb({"v": 1, "m": "x" * 300_000}),  # over the size cap
        msgpack.packb([1, 2, 3]),
        encode(
            TickReport(
                10**6,
                0.5,
                np.zeros((5, 2), np.int32),
                None,
                np.zeros((2, 2), np.uint8),
                (),
                0,
                0,
                0,
                0,
            )
        ),  # fmt: skip
        encode(Ack(10**6)),  # "recorded" far ahead: the world must not forget its reports
    ]
    out = []
    for key in agent_keys + [f"vpm/{run}/metrics", f"vpm/{run}/ack", f"vpm/{run}/gaveup"]:
        for payload in junk:
            out.append((key, payload))
        if key.endswith("/gaveup"):  # well-formed, but for agents the run does not have
            out.append((key, encode(GaveUp("h9", ("ugv-9", "robot"), "not this run's"))))
        if "/cmd/" in key:  # well-formed, but for a far-future tick
            out.append((key, encode(Command(key.rsplit("/", 1)[1], 10**6, (1,)))))
        if "/obs/" in key:
            out.append((key, encode(Observation(key.rsplit("/", 1)[1], 10**6, (0, 0)))))
            out.append((key, good_obs))
    return out


@pytest.mark.timeout(300)
def test_garbage_on_every_key_changes_nothing(launch):
    sets = [*QUICK, "ticks=80"]
    proc, out, endpoint = launch(*_sets(*sets), "--rate", "20")
    run = "paper-ugv-s0-distributed"
    agents = ["uav", *(f"ugv-{i}" for i in range(5))]
    keys = [f"vpm/{run}/{kind}/{a}" for a in agents for kind in ("obs", "cmd", "telemetry")]
    garbage = _garbage(keys, run)
    with _connect(endpoint, out) as session:
        tap = Tap(session, "vpm/*/metrics")
        tap.wait_tick(5)
        sent = 0
        while proc.poll() is None and tap.last_tick() < 70:
            for key, payload in garbage:
                session.put(key, payload)
                sent += 1
            time.sleep(0.1)
        _finish(proc)
    assert sent >= len(garbage)
    summary = _summary(out)
    assert summary["complete"] and summary["deadline_misses"] == 0
    assert summary["latency_per_tick"] == _inprocess(*sets)["latency_per_tick"]
    by = summary["rejected_bad_by"]
    assert by["world"] > 0 and by["coordinator"] > 0 and by["agents"] > 0
    assert summary["messages"]["rejected_bad"] == sum(by.values())


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_every_process(launch, sig):
    proc, out, _ = launch(*_sets(*QUICK, "ticks=100000"), "--rate", "50")
    deadline = time.monotonic() + 60
    while True:
        try:
            procs = json.loads((out / "processes.json").read_text())
        except (OSError, ValueError):
            procs = []
        if len(procs) == 10:  # the supervisor, world, coordinator, 6 agents and the zygote
            break
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.1)
    time.sleep(1.0)
    os.kill(proc.pid, sig)
    proc.wait(45)  # the supervisor gives its children 3 s before SIGKILL; not a speed test
    assert proc.returncode == 130, proc.stderr.read()
    time.sleep(0.2)
    for p in procs:
        with pytest.raises(ProcessLookupError):
            os.kill(p["pid"], 0)


@pytest.mark.timeout(120)
def test_busy_endpoint_fails_clearly(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(
            [*vpm_command(), "run", *_sets(*QUICK), "--listen", f"tcp/127.0.0.1:{port}",
             "--no-progress", "--out", str(tmp_path / "run")],
            capture_output=True, text=True, timeout=60, env=_env(),
        )  # fmt: skip
    assert proc.returncode == 1
    assert "world server could not start" in proc.stderr


@pytest.mark.timeout(60)
def test_world_waits_for_everyone_then_gives_up():
    from comms.keys import Keys
    from comms.session import free_port, loopback_endpoint, open_router
    from deploy.scenario.team import build_team, make_lockstep
    from world.server import ServerError, ServerParams, WorldServer

    lock = make_lockstep(build_team(load_scenario("paper-ugv", QUICK)))
    with open_router(loopback_endpoint(free_port())) as session:
        server = WorldServer(lock, session, Keys("t"), ServerParams(start_timeout_s=0.5))
        with pytest.raises(ServerError, match="coordinator, uav, ugv-0"):
            server.run(3)
        server.close()
    assert lock.tick == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("on_fault", ["wait", "skip"])
def test_a_host_that_gives_up_before_the_start_stops_the_world(on_fault):
    """A GaveUp naming agents the run does not have is dropped and counted; one naming the run's
    agents stops a world still waiting for them, whatever the fault policy (the run could not
    start without them), instead of waiting out its start timeout."""
    from comms.keys import Keys
    from comms.session import loopback_endpoint, open_client, open_router
    from comms.transport import Sender
    from deploy.scenario.team import build_team, make_lockstep
    from world.server import ServerError, ServerParams, WorldServer

    lock = make_lockstep(build_team(load_scenario("paper-ugv", QUICK)))
    endpoint = loopback_endpoint(free_port())
    params = ServerParams(start_timeout_s=30, on_fault=on_fault)
    with open_router(endpoint) as session, open_client(endpoint) as host:
        server = WorldServer(lock, session, Keys("t"), params)
        sender = Sender(host, Keys("t").gave_up)

        def give_up() -> None:
            time.sleep(0.5)
            sender.send(GaveUp("h9", ("ugv-7",), "not ours"))
            time.sleep(0.5)
            sender.send(GaveUp("h1", ("ugv-1", "uav"), "ugv-1 kept failing (3 restarts)"))

        thread = threading.Thread(target=give_up)
        thread.start()
        started = time.monotonic()
        with pytest.raises(ServerError) as e:
            server.run(3)
        thread.join()
        assert str(e.value) == (
            "host h1 gave up on ugv-1, uav at tick 0, saying: ugv-1 kept failing (3 restarts)"
        )
        assert time.monotonic() - started < 20
        assert server._gave_up_in.rejected == 1
        sender.close()
        server.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("back", ["mid-tick", "between ticks"])
def test_a_rejoined_agent_whose_observation_was_lost_is_asked_again(back):
    """Two agents come back (their tokens reach the world) while it collects a tick or before it
    begins one, and the observation the world sends the first is lost, as one can be while the
    routers rebuild their routes after a partition. The world asks again (world.server.REASK_S)
    instead of waiting out its deadline, takes that agent's answer once though it comes twice,
    and counts neither the repeated observation nor the repeated answer as refused or late."""
    from comms.keys import Keys
    from comms.session import loopback_endpoint, open_client, open_router
    from comms.transport import Receiver, Sender
    from deploy.scenario.team import build_team, make_lockstep
    from world.server import REASK_S, ServerParams, WorldServer

    lock = make_lockstep(build_team(load_scenario("paper-ugv", QUICK)))
    keys = Keys("t")
    endpoint = loopback_endpoint(free_port())
    # The clock waits for every agent; the four that never come are given up on after 4 s.
    params = ServerParams(on_fault="wait", fault_timeout_s=4)
    got: dict[str, list[Observation]] = {"ugv-0": [], "ugv-1": []}
    with open_router(endpoint) as session, open_client(endpoint) as agents:
        server = WorldServer(lock, session, keys, params)
        obs_in = {n: Receiver(agents, keys.obs(n), Observation) for n in got}
        cmd_out = {n: Sender(agents, keys.cmd(n)) for n in got}

        def take(name: str) -> Observation:
            message = obs_in[name].recv(10)
            assert message is not None, f"no observation for {name}"
            got[name].append(message[1])
            return message[1]

        def declare() -> list:
            return [agents.liveliness().declare_token(keys.alive(n)) for n in got]

        tokens = []
        if back == "between ticks":
            tokens = declare()
            time.sleep(0.5)  # in; the world's next look is at the start of the tick

        def come_back() -> None:
            if not tokens:
                time.sleep(0.5)  # the world is collecting tick 0 by now
                tokens.extend(declare())
            take("ugv-0")  # dropped, as if lost on the way
            obs = take("ugv-0")  # asked again
            for _ in range(2):  # answered twice, as an agent answers a repeated observation
                cmd_out["ugv-0"].send(Command("ugv-0", obs.tick))
            time.sleep(0.3)  # the repeated answer is in while the world still waits for ugv-1
            cmd_out["ugv-1"].send(Command("ugv-1", take("ugv-1").tick))
            time.sleep(0.2)
            for token in tokens:
                token.undeclare()

        thread = threading.Thread(target=come_back)
        thread.start()
        started = time.monotonic()
        commands, payloads = server._collect()
        waited = time.monotonic() - started
        thread.join()
        assert commands == {"ugv-0": Command("ugv-0", 0), "ugv-1": Command("ugv-1", 0)}
        assert [name for name, _ in payloads] == ["ugv-0", "ugv-1"]
        assert [o.tick for o in got["ugv-0"]] == [0, 0] and got["ugv-0"][0] == got["ugv-0"][1]
        assert REASK_S <= waited < 10
        assert sorted(server.stats.rejoined) == [("ugv-0", 0), ("ugv-1", 0)]
        assert server._commands_in.rejected == 0 and server.stats.late == 0
        for link in (*obs_in.values(), *cmd_out.values()):
            link.close()
        server.close()


def test_a_host_s_long_error_is_cut_to_what_the_world_decodes():
    """A GaveUp the world's codec would refuse would never be heard: the host cuts it to fit."""
    from deploy.runtime.host import gave_up

    message = gave_up(None, ["ugv-0"], RuntimeError("x" * 10_000))
    assert decode(encode(message), GaveUp) == message
    assert message.host and message.reason == "x" * 4096


@pytest.mark.timeout(300)
def test_bench_transport_smoke():
    from deploy.bench.transport import bench_transport

    figures = bench_transport(overhead_ticks=20, episode_ticks=20, whole_pairs=1)
    assert figures["same_latency"] is True
    assert figures["whole_process_same_latency"] is True
    walls = figures["whole_process_wall_s"]
    assert len(walls["distributed"]) == len(walls["inprocess"]) == 1
    assert figures["whole_process_ratios"] == [
        round(walls["distributed"][0] / walls["inprocess"][0], 3)
    ]
    for key in (
        "wall_ratio",
        "overhead_ms_11_processes",
        "startup_s",
        "bare_lockstep_ms",
        "raw_zenoh_lockstep_ms",
    ):
        assert isinstance(figures[key], float), key
    assert isinstance(figures["cpu_ms_per_tick_by_process"], dict)  # empty if too short to tell
    assert figures["cores"] >= 1
    # The wall ratio is judged on the whole processes' median, not the bench's warm-process one.
    assert figures["met"]["wall_ratio"] is (figures["whole_process_ratio_median"] <= 1.3)
    assert figures["met"]["startup_s"] is (figures["startup_s"] <= 1.5)
    json.dumps(figures)


@pytest.mark.timeout(60)
def test_bench_whole_process_run_that_fails_says_why(tmp_path):
    from deploy.bench.transport import whole_process_s

    with pytest.raises(RuntimeError, match="exited 2: .*no-such-scenario"):
        whole_process_s("no-such-scenario", tmp_path / "run", inprocess=True)


@pytest.mark.timeout(180)
def test_agent_that_keeps_crashing_fails_the_run(tmp_path, monkeypatch):
    import shutil

    import deploy.runtime.distributed as distributed
    from agents.uav.policies import DEFAULT_CHECKPOINT

    checkpoint = tmp_path / "ppo.pt"
    shutil.copy(DEFAULT_CHECKPOINT, checkpoint)
    warm = distributed.warm_kernels

    def warm_then_spoil_checkpoint(*args, **kwargs):
        # The UAV process cannot load its checkpoint, however often it is restarted (the world
        # only ships the file's bytes to hosts, so it starts).
        took = warm(*args, **kwargs)
        checkpoint.write_bytes(b"not a checkpoint")
        return took

    monkeypatch.setattr(distributed, "warm_kernels", warm_then_spoil_checkpoint)
    sc = load_scenario("paper-ugv", [*QUICK, 'uav.policy="ppo"', f'uav.checkpoint="{checkpoint}"'])
    with pytest.raises(distributed.SupervisorError, match="uav kept failing"):
        distributed.run_distributed(sc, tmp_path / "run", progress=False, max_restarts=1)
    assert (tmp_path / "run" / "logs").is_dir()


@pytest.mark.timeout(60)
def test_a_run_that_cannot_start_fails_before_spawning(tmp_path):
    from deploy.runtime.distributed import SupervisorError, run_distributed

    sc = load_scenario(
        "paper-ugv", [*QUICK, 'uav.policy="ppo"', f'uav.checkpoint="{tmp_path}/none.pt"']
    )
    with pytest.raises(SupervisorError, match="cannot start.*none.pt"):
        run_distributed(sc, tmp_path / "run", progress=False, max_restarts=1)
    assert not (tmp_path / "run").exists()


@pytest.mark.timeout(300)
def test_kill_9_of_the_zygote_leaves_the_result_bit_identical(launch):
    """The world server and the agents forked from the host's zygote stop with it (their parent
    is gone); each is restarted plainly from its checkpoint, and the run equals the clean
    in-process run."""
    ticks = 150
    at = int(np.random.default_rng().integers(0.2 * ticks, 0.8 * ticks))
    out, summary, err = _kill_during_run(launch, ticks, "25", [(at, ("zygote",))])
    forked = ["world", "uav", *(f"ugv-{i}" for i in range(5))]
    assert summary["restarts_by_agent"] == dict.fromkeys(forked, 1), err
    assert summary["complete"] and summary["deadline_misses"] == 0
    assert "the zygote is gone" in err
    _same_as_inprocess(out, summary, *QUICK, f"ticks={ticks}")
