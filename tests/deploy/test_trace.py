"""Tracing a distributed run (comms.trace, deploy.output.trace, vpm run/world/host --trace and
vpm trace): the breakdown's arithmetic on hand-made timelines, and real runs traced on one host
and across a world and a host, whose results equal the untraced run's."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess

import pytest
from launching import kill_run, vpm_command

from comms import trace
from comms.session import free_port
from deploy.cli import main
from deploy.output.trace import (
    ProcessTrace,
    TraceError,
    breakdown,
    chrome,
    format_breakdown,
    load,
)
from deploy.runtime.distributed import run_distributed
from deploy.scenario.config import load_scenario

MS = 1_000_000  # ns
QUICK = ["ticks=30", "map.rows=30", "map.cols=30", "map.obstacles=3", "ugv.count=3"]


def _world(offset: int = 0) -> ProcessTrace:
    """Two ticks: each publishes to ugv-0 then ugv-1, and ugv-1 answers last in tick 0."""
    marks = []
    for tick, t0 in ((0, 100 * MS), (1, 110 * MS)):
        marks += [
            (t0, "tick", tick, ""),
            (t0 + 1 * MS, "obs", tick, "ugv-0"),
            (t0 + 2 * MS, "obs", tick, "ugv-1"),
            (t0 + 2 * MS, "published", tick, ""),
            (t0 + 5 * MS, "cmd", tick, "ugv-0" if tick == 0 else "ugv-1"),
            (t0 + 6 * MS, "cmd", tick, "ugv-1" if tick == 0 else "ugv-0"),
            (t0 + 7 * MS, "collected", tick, ""),
            (t0 + 8 * MS, "advanced", tick, ""),
            (t0 + 9 * MS, "saved", tick, ""),
            (t0 + 9 * MS + MS // 2, "reported", tick, ""),
        ]
    return ProcessTrace("world", 1, "a", offset, 0, marks)


def _agent(name: str, clock: int, host: str = "b", offset: int = 0) -> ProcessTrace:
    """An agent on another clock: each step takes 1 ms, its save 0.5 ms, its send 0.5 ms."""
    marks = []
    for tick in (0, 1):
        t = clock + tick * 10 * MS
        marks += [
            (t, "obs", tick, ""),
            (t + MS, "stepped", tick, ""),
            (t + MS + MS // 2, "saved", tick, ""),
            (t + 2 * MS, "sent", tick, ""),
            (t + 2 * MS + 100, "telemetry", tick, ""),
        ]
    return ProcessTrace(name, 2, host, offset, 0, marks)


def test_the_breakdown_splits_each_round_trip_on_each_process_s_own_clock():
    # The agents' monotonic clocks are nowhere near the world's: the split does not need them.
    traces = [_world(), _agent("ugv-0", 7_000 * MS), _agent("ugv-1", -3 * MS)]
    b = breakdown(traces)
    assert b["ticks"] == 2 and b["hosts"] == {"a": ["world"], "b": ["ugv-0", "ugv-1"]}
    world = {part: stats["median"] for part, stats in b["world"].items()}
    assert world == {
        "tick": 10.0,  # one interval between the two tick starts
        "publish": 2.0,
        "wait": 5.0,
        "advance": 1.0,
        "checkpoint": 1.0,
        "report": 0.5,
    }
    ugv0, ugv1 = b["agents"]["ugv-0"], b["agents"]["ugv-1"]
    # ugv-0: out at +1, back at +5 then +6: round trips 4 and 5 ms; ugv-1: 4 then 3 ms.
    assert ugv0["round_trip"] == {"median": 4.5, "p90": 5.0, "max": 5.0}
    assert ugv1["round_trip"] == {"median": 3.5, "p90": 4.0, "max": 4.0}
    for agent in (ugv0, ugv1):
        assert agent["own_work"]["median"] == 2.0
        assert agent["step"]["median"] == 1.0
        assert agent["save"]["median"] == agent["send"]["median"] == 0.5
    assert ugv0["wire_and_wakeups"]["median"] == 2.5 and ugv1["wire_and_wakeups"]["median"] == 1.5
    assert (ugv0["last_to_answer"], ugv1["last_to_answer"]) == (1, 1)
    text = format_breakdown(b)
    assert "2 ticks, 3 processes on 2 hosts" in text
    header, *rows = text.splitlines()[2:]
    assert header.split()[:2] == ["agent", "host"]  # across hosts, each agent's host
    assert [row.split()[:2] for row in rows] == [["ugv-0", "b"], ["ugv-1", "b"]]
    one_host = format_breakdown(breakdown([_world(), _agent("ugv-0", 0, host="a")]))
    assert one_host.splitlines()[2].split()[:2] == ["agent", "round"]


def test_an_agent_without_checkpoints_sends_from_its_step():
    agent = _agent("ugv-0", 0)
    agent = dataclasses.replace(agent, marks=[m for m in agent.marks if m[1] != "saved"])
    b = breakdown([_world(), agent])
    assert b["agents"]["ugv-0"]["save"] is None
    assert b["agents"]["ugv-0"]["send"]["median"] == 1.0


def test_a_trace_without_its_world_says_so():
    with pytest.raises(TraceError, match="no world"):
        breakdown([_agent("ugv-0", 0)])


def test_the_perfetto_trace_places_each_host_by_its_wall_clock():
    # Host b's monotonic clock reads 50 ms more than host a's at the same wall-clock moment.
    traces = [_world(offset=1_000 * MS), _agent("ugv-0", 151 * MS, "b", 950 * MS)]
    events = chrome(traces)["traceEvents"]
    names = {e["args"]["name"] for e in events if e["ph"] == "M"}
    assert names == {"world (a, pid 1)", "ugv-0 (b, pid 2)"}
    slices = {(e["pid"], e["name"], e["args"]["tick"]): e for e in events if e["ph"] == "X"}
    assert slices[(0, "publish", 0)]["ts"] == 0.0 and slices[(0, "publish", 0)]["dur"] == 2000
    # ugv-0 took its observation 1 ms after the world's first one went (101 ms on a's clock).
    assert slices[(1, "step", 0)]["ts"] == 1000.0
    assert {"step", "save", "send", "telemetry"} <= {name for _, name, _ in slices}
    flows = [e for e in events if e["ph"] in "sf" and e["name"] == "obs"]
    assert {e["ph"] for e in flows} == {"s", "f"}


def test_marks_are_kept_only_when_tracing_and_only_up_to_the_limit(tmp_path, monkeypatch):
    monkeypatch.delenv(trace.TRACE_ENV, raising=False)
    assert not trace.start("ugv-0") and trace.write() is None
    monkeypatch.setenv(trace.TRACE_ENV, str(tmp_path / "t"))
    monkeypatch.setattr(trace, "MAX_MARKS", 3)
    try:
        assert trace.start("ugv-0") and trace.ON
        for tick in range(5):
            trace.mark("obs", tick)
        path = trace.write()
    finally:
        trace.ON = False
    data = json.loads(path.read_text())
    assert path.parent == tmp_path / "t" and path.name == f"ugv-0-{os.getpid()}.json"
    assert [m[2] for m in data["marks"]] == [0, 1, 2] and data["dropped"] == 2
    assert not trace.ON


@pytest.mark.timeout(300)
def test_a_traced_run_ends_as_the_untraced_one_and_says_where_its_ticks_went(tmp_path, capsys):
    sc = load_scenario("paper-ugv", QUICK)
    plain = run_distributed(sc, tmp_path / "plain", progress=False)
    traced = run_distributed(sc, tmp_path / "traced", progress=False, trace=True)
    assert traced["latency_per_tick"] == plain["latency_per_tick"]
    assert not (tmp_path / "plain" / "trace").exists()
    traces = load([tmp_path / "traced"])
    assert sorted(t.name for t in traces) == [
        "coordinator",
        "uav",
        "ugv-0",
        "ugv-1",
        "ugv-2",
        "world",
    ]
    b = breakdown(traces)
    assert b["ticks"] == 30 and set(b["agents"]) == {"uav", "ugv-0", "ugv-1", "ugv-2"}
    for agent in b["agents"].values():
        assert 0 < agent["own_work"]["median"] <= agent["round_trip"]["median"]
    assert sum(a["last_to_answer"] for a in b["agents"].values()) == 30
    # The command line: the same figures as JSON, and the trace for Perfetto.
    assert main(["trace", str(tmp_path / "traced"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ticks"] == 30
    events = json.loads((tmp_path / "traced" / "trace.json").read_text())["traceEvents"]
    assert {"publish", "wait", "step", "record"} <= {e["name"] for e in events if e["ph"] == "X"}
    assert main(["trace", str(tmp_path / "plain")]) == 2
    assert "no trace in" in capsys.readouterr().err


def test_an_inprocess_run_is_not_traced(capsys):
    assert main(["run", "--inprocess", "--trace", "--ticks", "2"]) == 2
    assert "--trace times the processes of a distributed run" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_a_world_and_a_host_traced_apart_are_read_together(tmp_path):
    """`vpm world --trace` here and `vpm host --trace` (on loopback, as another machine would):
    each folder holds its own processes, and `vpm trace` reads them as one run."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sets = [a for s in QUICK for a in ("--set", s)]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    world_dir, host_dir = tmp_path / "world", tmp_path / "host"
    world = subprocess.Popen(
        [*vpm_command(), "world", *sets, "--listen", endpoint, "--out", str(world_dir),
         "--no-progress", "--trace"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    host = subprocess.Popen(
        [*vpm_command(), "host", "--connect", endpoint, "--agents", "all", "--out",
         str(host_dir), "--no-progress", "--trace"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        said_host, _ = host.communicate(timeout=200)
        said, _ = world.communicate(timeout=100)
    finally:
        kill_run(host, host_dir)
        kill_run(world, world_dir)
    assert host.returncode == 0, said_host
    assert world.returncode == 0, said
    # The world's folder holds no agent's timeline: it says how to read it with the host's.
    assert "wire+wake-ups" not in said and f"vpm trace {world_dir} HOST_DIR" in said
    assert f"vpm trace WORLD_DIR {host_dir}" in said_host
    assert {t.name for t in load([world_dir])} == {"world", "coordinator"}
    b = breakdown(load([world_dir, host_dir]))
    assert b["ticks"] == 30 and set(b["agents"]) == {"uav", "ugv-0", "ugv-1", "ugv-2"}
    assert all(a["own_work"] is not None for a in b["agents"].values())
