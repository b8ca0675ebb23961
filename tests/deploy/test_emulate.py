"""End to end across emulated hosts: `vpm emulate`, and `vpm world` + `vpm host` typed by hand,
in real network namespaces (root only), compared with the in-process run tick for tick."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from launching import same_as_inprocess

from deploy.runtime import netns
from deploy.runtime.child import log_tail
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

try:
    netns.check_support()
    SUPPORT = ""
except netns.NetnsError as e:
    SUPPORT = str(e)

pytestmark = pytest.mark.skipif(bool(SUPPORT), reason=SUPPORT or "netns works")


def _env() -> dict:
    return {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}


def _vpm() -> list[str]:
    return [sys.executable, "-m", "deploy.cli"]


def _state() -> tuple[list[str], list[str]]:
    return sorted(netns.leftovers()), sorted(
        subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split("\n")
    )


@pytest.fixture(autouse=True)
def leaves_nothing():
    """Every test leaves the namespaces and links as it found them, and no emulation process."""
    before = _state()
    yield
    leftover = netns.leftovers()
    if leftover:  # clean up for the next test, then fail this one
        netns.cleanup_leftovers()
    assert not leftover, f"left behind: {leftover}"
    assert _state() == before


def _inprocess(ticks: int, *sets: str) -> list[float]:
    sc = load_scenario("paper-ugv", [f"ticks={ticks}", *sets])
    return run_inprocess(sc, None, progress=False, record=False)["latency_per_tick"]


def _same_as_inprocess(tmp_path: Path, summary: dict, ticks: int) -> None:
    """The emulated run is the in-process run (`vpm diff`): its result, its radio's counts, and
    its recording tick by tick."""
    # (the hosts' bytes, which only it records, are left out)
    same_as_inprocess(tmp_path / "emu", summary, [f"ticks={ticks}"], tmp_path / "inprocess")


def _logs_said(out: Path, lines: int = 4) -> str:
    """The last lines of every log of an emulated run (the world's, each host's, each agent's),
    for a failure's message: a run that hangs says where it stood only there."""
    return "\n".join(
        f"--- {log.relative_to(out)}: {log_tail(log, lines)[: 300 * lines]}"
        for log in sorted(out.rglob("*.log"))
    )


def _emulate(tmp_path: Path, *args: str, timeout: float = 240) -> dict:
    """`vpm emulate paper-ugv ARGS`'s summary. One still running after `timeout` is stopped as a
    person would stop it (SIGTERM: it removes its namespaces and processes, and says so), and the
    test fails with what the emulator and every process of the run last said."""
    out = tmp_path / "emu"
    cmd = [*_vpm(), "emulate", "paper-ugv", "--out", str(out), "--no-progress", *args]
    proc = subprocess.Popen(
        cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
        pytest.fail(
            f"vpm emulate still ran after {timeout:g} s:\n{stdout[-3000:]}{stderr[-3000:]}\n"
            + _logs_said(out)
        )
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:] + "\n" + _logs_said(out)
    return json.loads((out / "summary.json").read_text())


def _agents_of(summary: dict, host: str) -> list[str]:
    entry = next(h for h in summary["hosts"] if h["name"] == host)
    return [p for p in entry["processes"] if p.startswith(("ugv-", "uav"))]


@pytest.mark.timeout(300)
def test_emulated_hosts_equal_inprocess(tmp_path):
    """Traced, too (--trace): the hosts' timelines read with the world's, the result unchanged."""
    summary = _emulate(tmp_path, "--hosts", "4", "--ticks", "150", "--trace")
    assert summary["latency_per_tick"] == _inprocess(150)
    from deploy.output.trace import breakdown, load

    hosts_dir = tmp_path / "emu" / "hosts"
    traced = breakdown(load([tmp_path / "emu", *(hosts_dir / h for h in ("h1", "h2", "h3"))]))
    assert traced["ticks"] == 150 and len(traced["agents"]) == 6
    assert {"world", "coordinator"} <= set(traced["hosts"]["h0"])  # each host by its own name
    assert {a["host"] for a in traced["agents"].values()} <= {"h0", "h1", "h2", "h3"}
    assert all(a["own_work"] is not None for a in traced["agents"].values())
    assert (tmp_path / "emu" / "trace.json").is_file()
    assert summary["mode"] == "emulated" and summary["faults"] == []
    hosts = {h["name"]: h for h in summary["hosts"]}
    assert list(hosts) == ["h0", "h1", "h2", "h3"]
    assert hosts["h0"]["processes"][:2] == ["world", "coordinator"]
    placed = sorted(a for h in hosts for a in _agents_of(summary, h))
    assert placed == sorted(["ugv-0", "ugv-1", "ugv-2", "ugv-3", "ugv-4", "uav"])
    for name in ("h1", "h2", "h3"):
        assert hosts[name]["bytes_received"] > 0 and hosts[name]["bytes_sent"] > 0
        assert hosts[name]["exit_code"] == 0
        assert hosts[name]["address"].startswith("10.213.0.")
    assert summary["deadline_misses"] == 0
    rrd = tmp_path / "emu" / "run.rrd"
    rerun = Path(sys.executable).with_name("rerun")
    assert subprocess.run([str(rerun), "rrd", "verify", str(rrd)], timeout=120).returncode == 0
    stats = subprocess.run(
        [str(rerun), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert "metrics/net/h1/bytes_received" in stats.stdout + stats.stderr


@pytest.mark.timeout(300)
def test_partition_misses_only_that_hosts_agents_and_they_rejoin(tmp_path):
    summary = _emulate(
        tmp_path, "--hosts", "3", "--ticks", "160", "--rate", "25", "--partition", "h2:40:30",
        "--on-fault", "skip",
    )  # fmt: skip
    assert summary["ticks"] == 160 and summary["complete"]
    cut = _agents_of(summary, "h2")
    misses = summary["deadline_misses_by_agent"]
    assert all(misses[a] > 0 for a in cut), misses
    assert all(n == 0 for a, n in misses.items() if a not in cut), misses
    assert summary["deadline_misses"] == sum(misses.values())
    (fault,) = summary["faults"]
    assert fault["kind"] == "partition" and fault["host"] == "h2"
    assert fault["tick"] >= 40 and fault["ticks"] >= 30
    # They came back without a restart, keeping their beliefs.
    h2 = next(h for h in summary["hosts"] if h["name"] == "h2")
    assert h2["restarts"] == 0 and h2["exit_code"] == 0
    rejoined = {a for a, t in summary["rejoined"] if t >= fault["tick"]}
    assert set(cut) <= rejoined
    assert summary["restarts"] == 0


@pytest.mark.timeout(300)
def test_killed_host_comes_back_and_the_run_completes(tmp_path):
    summary = _emulate(
        tmp_path, "--hosts", "3", "--ticks", "300", "--rate", "20", "--kill-host", "h1:30:20",
        "--on-fault", "skip",
    )  # fmt: skip
    assert summary["ticks"] == 300 and summary["complete"]
    (fault,) = summary["faults"]
    assert fault["kind"] == "kill-host" and fault["host"] == "h1" and fault["ticks"] >= 20
    back = {a for a, t in summary["rejoined"] if t >= fault["tick"] + fault["ticks"]}
    assert set(_agents_of(summary, "h1")) <= back
    h1 = next(h for h in summary["hosts"] if h["name"] == "h1")
    assert h1["exit_code"] == 0


@pytest.mark.timeout(300)
def test_faults_under_wait_leave_the_result_bit_identical(tmp_path):
    """The default policy: the clock waits for a cut-off host and for a killed one, whose agents
    resume from their checkpoints; the run and its recording equal the clean in-process run's,
    with no miss."""
    summary = _emulate(
        tmp_path, "--hosts", "3", "--ticks", "120", "--rate", "25",
        "--partition", "h2:30:20", "--kill-host", "h1:70:20",
    )  # fmt: skip
    _same_as_inprocess(tmp_path, summary, 120)
    assert summary["deadline_misses"] == 0 and summary["telemetry_missing"] == 0
    kinds = [(f["kind"], f["host"]) for f in summary["faults"]]
    assert kinds == [("partition", "h2"), ("kill-host", "h1")]
    h1 = tmp_path / "emu" / "hosts" / "h1" / "logs"
    resumed = [a for a in _agents_of(summary, "h1") if "resumed" in (h1 / f"{a}.log").read_text()]
    assert resumed == _agents_of(summary, "h1")


@pytest.mark.timeout(300)
def test_the_world_s_host_killed_whole_is_resumed_to_the_same_result(tmp_path):
    """Every process of h0 (the world's supervisor, the world, the coordinator, an agent placed
    there, the watcher) is SIGKILLed at tick 40. The agent hosts wait; h0 comes back as
    `vpm run --resume DIR`, which a person would type on the world's machine, and the run equals
    the clean in-process run, its recording whole."""
    placement = tmp_path / "place.toml"
    placement.write_text(
        'h0 = ["ugv-0"]\nh1 = ["ugv-1", "ugv-2", "uav"]\nh2 = ["ugv-3", "ugv-4"]\n'
    )
    summary = _emulate(
        tmp_path, "--hosts", "3", "--ticks", "120", "--rate", "25", "--placement", str(placement),
        "--kill-host", "h0:40:10",
    )  # fmt: skip
    _same_as_inprocess(tmp_path, summary, 120)
    assert summary["deadline_misses"] == 0 and summary["resumes"] == 1
    assert summary["telemetry_missing"] == 0  # ugv-0 died with the coordinator: its log had it
    (fault,) = summary["faults"]
    assert (fault["kind"], fault["host"]) == ("kill-host", "h0") and fault["tick"] >= 40
    assert fault["ended_by"] == "the world's clock waiting for it"
    h0 = next(h for h in summary["hosts"] if h["name"] == "h0")
    assert h0["restarts"] == 1
    logs = tmp_path / "emu" / "logs"
    assert "resumed the world from its checkpoint" in (logs / "world.log").read_text()
    assert "resumed ugv-0" in (logs / "ugv-0.log").read_text()
    rerun = Path(sys.executable).with_name("rerun")
    rrd = tmp_path / "emu" / "run.rrd"
    assert subprocess.run([str(rerun), "rrd", "verify", str(rrd)], timeout=120).returncode == 0


OBSERVER = textwrap.dedent(
    """
    import json, sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "60000")  # the world may not listen yet
    # Try often, as this project's clients do: the world listens for only the run's 2-3 s, and
    # Zenoh's default retry (1 s, doubling to 4 s) once missed all of it.
    conf.insert_json5(
        "connect/retry", '{"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2}'
    )
    seen = set()
    wanted = int(sys.argv[3])
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("vpm/**", lambda sample: seen.add(str(sample.key_expr)))
        deadline = time.monotonic() + float(sys.argv[2])
        while time.monotonic() < deadline:
            if len([k for k in set(seen) if "/obs/" in k or "/cmd/" in k]) >= wanted:
                break
            time.sleep(0.1)
        sub.undeclare()
    print(json.dumps(sorted(seen)), flush=True)
    """
)


@pytest.mark.timeout(300)
def test_commands_typed_by_hand_on_two_hosts_and_an_outside_observer(tmp_path):
    """`vpm world` on h0 and `vpm host` on h1, as a person would type them on two machines, give
    the in-process result; a plain Zenoh client on a third host sees the run's traffic."""
    with netns.EmulatedNetwork(3) as net:
        endpoint = f"tcp/{net.host('h0').address}:7447"
        observer = net.popen(
            "h2",
            [sys.executable, "-c", OBSERVER, endpoint, "120", "12"],
            stdout=subprocess.PIPE,
            text=True,
            env=_env(),
        )
        world = net.popen(
            "h0",
            [*_vpm(), "world", "paper-ugv", "--listen", endpoint, "--ticks", "60", "--insecure"]
            + ["--out", str(tmp_path / "w"), "--no-progress"],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        host = net.popen(
            "h1",
            [*_vpm(), "host", "--connect", endpoint, "--agents", "all"]
            + ["--out", str(tmp_path / "h"), "--no-progress"],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        world_out, _ = world.communicate(timeout=200)
        host_out, _ = host.communicate(timeout=60)
        seen_out, _ = observer.communicate(timeout=60)
    assert world.returncode == 0, world_out[-3000:]
    assert host.returncode == 0, host_out[-3000:]
    summary = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert summary["latency_per_tick"] == _inprocess(60)
    assert json.loads((tmp_path / "h" / "host.json").read_text())["restarts"] == 0
    seen = json.loads(seen_out.strip().splitlines()[-1])
    run = f"vpm/paper-ugv-s{summary['seed']}-distributed"
    for agent in ("ugv-0", "ugv-1", "ugv-2", "ugv-3", "ugv-4", "uav"):
        assert f"{run}/obs/{agent}" in seen and f"{run}/cmd/{agent}" in seen


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_mid_run_removes_every_namespace_and_process(tmp_path, sig):
    before = set(netns.live_tags())
    proc = subprocess.Popen(
        [*_vpm(), "emulate", "paper-ugv", "--hosts", "3", "--ticks", "2000", "--rate", "20"]
        + ["--out", str(tmp_path / "emu"), "--no-progress"],
        env=_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        # Ctrl-C as at a terminal: a suite run as a background job ignores SIGINT, and a child
        # that inherits the ignored signal never turns it into KeyboardInterrupt.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 90
        while not (tmp_path / "emu" / "hosts" / "h2.log").is_file():  # hosts are starting
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(2)
        mine = set(netns.live_tags()) - before
        assert mine, "the emulator's network should exist now"
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, out[-2000:]
    assert "every namespace, link and process was removed" in out
    assert not (set(netns.live_tags()) & mine)


@pytest.mark.timeout(60)
def test_bad_emulations_fail_with_one_line(tmp_path):
    cases = {
        ("--hosts", "3", "--kill-host", "h3:5:5"): "no host 'h3'",
        ("--hosts", "3", "--partition", "h7:5:5"): "no host 'h7'",
        ("--hosts", "3", "--partition", "h1:5"): "--partition 'h1:5': expected HOST:FROM:TICKS",
        ("--hosts", "0"): "--hosts",
        ("--hosts", "2", "--delay", "20"): "no sch_netem",
        ("--hosts", "2", "--placement", str(tmp_path / "none.toml")): "cannot read the placement",
    }
    for args, message in cases.items():
        done = subprocess.run(
            [*_vpm(), "emulate", "paper-ugv", "--out", str(tmp_path / "x"), *args],
            env=_env(),
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert done.returncode == 2, (args, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, done.stderr)
    assert not (tmp_path / "x").exists()


@pytest.mark.timeout(300)
def test_secure_emulation_equals_inprocess(tmp_path):
    certs = tmp_path / "certs"  # made by the emulator, for this run's names
    summary = _emulate(tmp_path, "--hosts", "3", "--ticks", "60", "--secure", str(certs))
    assert summary["latency_per_tick"] == _inprocess(60)
    assert (certs / "h2.pem").is_file() and (certs / "uav.key").is_file()
    world = next(h for h in summary["hosts"] if h["name"] == "h0")
    assert "--secure" in world["command"] and "--insecure" not in world["command"]


def _leaper(folder: Path) -> dict:
    """A plug-in whose ugv-1 sends a move the wire refuses from tick 5; the env that finds it."""
    (folder / "leaper.py").write_text(
        textwrap.dedent(
            """
            from agents.ugv.examples import GreedyLatencyUGV
            from comms.messages import Command

            class Leaper(GreedyLatencyUGV):  # ugv-1 only
                def step(self, obs):
                    command = super().step(obs)
                    if self.name == "ugv-1" and obs.tick >= 5:
                        return Command(self.name, obs.tick, (7,))
                    return command
            """
        )
    )
    return {**_env(), "PYTHONPATH": str(folder)}


LEAPER = ["--set", 'ugv.planner="leaper:Leaper"', "--set", "ugv.count=3", "--ticks", "60"]


@pytest.mark.timeout(180)
def test_a_host_that_gives_up_stops_the_run_at_once(tmp_path):
    """A plug-in on h1 sends a move the world refuses from tick 5: h1's host stops (its agent's
    check, agents/process.py) and so does the emulation, naming the host and why. Before, under
    `wait` the world waited 120 s a tick for h1's agents, to the end of the run."""
    env = _leaper(tmp_path)
    out = tmp_path / "emu"
    cmd = [*_vpm(), "emulate", "paper-ugv", "--hosts", "2", "--out", str(out), "--no-progress"]
    started = time.monotonic()
    done = subprocess.run(
        [*cmd, *LEAPER],
        env=env,
        capture_output=True,
        text=True,
        timeout=150,
        stdin=subprocess.DEVNULL,
    )
    assert done.returncode == 1, done.stdout[-2000:] + done.stderr[-2000:]
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith("vpm: error: host h1 gave up at tick "), line
    assert "ugv-1, tick 5: its Command is refused: Command.moves" in line, line
    assert time.monotonic() - started < 120  # one tick's wait would have been 120 s


@pytest.mark.timeout(180)
@pytest.mark.parametrize("on_fault", ["wait", "skip"])
def test_the_world_is_told_when_a_host_on_another_machine_gives_up(tmp_path, on_fault):
    """`vpm world` on h0 and `vpm host` on h1 typed by hand, under --secure: when h1's supervisor
    gives up (ugv-1's refused move), the host tells the world across the two routers (a GaveUp,
    let through by the access control). Under `wait` the world stops at once with the host's
    reason; under `skip` it runs on without h1's robots, and says so in its summary and its last
    lines. Before, a world on another machine saw only the agents' tokens go, and under `wait`
    waited 120 s a tick."""
    env = _leaper(tmp_path)
    certs = tmp_path / "certs"
    made = subprocess.run(
        [*_vpm(), "certs", str(certs), "paper-ugv", "--hosts", "1", "--set", "ugv.count=3"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    with netns.EmulatedNetwork(2) as net:
        endpoint = f"tcp/{net.host('h0').address}:7447"
        started = time.monotonic()
        world = net.popen(
            "h0",
            [*_vpm(), "world", "paper-ugv", "--listen", endpoint, "--secure", str(certs), *LEAPER]
            + ["--out", str(tmp_path / "w"), "--no-progress", "--on-fault", on_fault]
            + ["--deadline", "1"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        host = net.popen(
            "h1",
            [*_vpm(), "host", "--connect", endpoint, "--agents", "all", "--secure", str(certs)]
            + ["--name", "h1", "--out", str(tmp_path / "h"), "--no-progress"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        world_out, _ = world.communicate(timeout=150)
        host_out, _ = host.communicate(timeout=60)
    assert host.returncode == 1, host_out[-3000:]
    reason = "ugv-1, tick 5: its Command is refused: Command.moves"
    if on_fault == "skip":
        assert world.returncode == 0, world_out[-3000:]
        summary = json.loads((tmp_path / "w" / "summary.json").read_text())
        (gone,) = summary["hosts_gave_up"]
        assert gone["host"] == "h1" and gone["agents"] == ["ugv-0", "ugv-1", "ugv-2", "uav"]
        assert gone["tick"] >= 5 and gone["reason"].startswith(reason)
        assert summary["complete"] and summary["deadline_misses_by_agent"]["ugv-0"] > 0
        assert (
            f"vpm: host h1 gave up on ugv-0, ugv-1, ugv-2, uav at tick {gone['tick']}" in world_out
        )
        return
    assert world.returncode == 1, world_out[-3000:]
    line = world_out.strip().splitlines()[-1]
    assert line.startswith(
        f"vpm: error: host h1 gave up on ugv-0, ugv-1, ugv-2, uav at tick 5, saying: {reason}"
    ), line
    assert "restarting world" not in world_out  # a restart would only wait for them again
    assert time.monotonic() - started < 120  # one tick's wait would have been 120 s
