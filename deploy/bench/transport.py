"""`vpm bench transport`: what distribution costs, as figures (never asserted).

- the paper episode as a user runs it, `vpm run` against `vpm run --inprocess`, each a whole
  process from its start to its exit (imports, start-up, ticks, recording, teardown), in pairs
  that alternate which goes first (the machine drifts between runs): the target's own figure;
- the wall time of one whole episode of the paper scenario, distributed vs in-process, both run here
  and now (both record run.rrd) from this process, whose imports and warm kernels the in-process
  run does not pay for; also the ratio over the ticks alone, start-up left out;
- the per-tick overhead of lockstep over Zenoh with 11 agent processes (10 UGVs that stay, and the
  UAV): the distributed run's median tick minus the in-process median tick of the same scenario,
  beside two bare locksteps measured in the same run: this project's transport and agent loop
  with tiny messages and no world, and plain Zenoh with 16-byte payloads (one publisher and 11
  processes: ~1.0 ms median a tick when first measured on the 2-core development machine; see
  docs/distributed.md, Costs);
- the start-up time: from the supervisor starting to tick 0's observations going out;
- where the overhead goes: each process's CPU time per tick in the 11-process run (from /proc,
  over 20-90% of its ticks), and their sum: with fewer cores than processes, a tick waits for it.
  That sum (a mean) over the cores this run may use is about the least a tick can take while the
  lockstep is bound by CPU (docs/performance-log.md, A seventh pass: on one core and on two the median
  tick was within 7% of it). The cores are its CPU affinity, or a cgroup's CPU quota (a
  container's `--cpus`) rounded up where that is less.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agents.base import ugv_name
from comms.keys import WORLD, Keys
from comms.messages import Command, Observation, decode, encode
from comms.session import open_client, open_router
from comms.transport import AgentLink, Presence, Receiver, Sender
from deploy.bench import met
from deploy.runtime.certs import default_names, make_certs
from deploy.runtime.child import agent_names, usable_cores
from deploy.runtime.distributed import default_endpoint, run_distributed
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import Scenario, load_scenario, with_changes
from deploy.scenario.team import build_team, make_agent, make_lockstep

WHOLE_PAIRS = 3  # alternated pairs of whole `vpm run` processes
BARE_LOCKSTEP_MS = 1.0  # plain-Zenoh bare lockstep, first measured on the 2-core dev machine
# The goals these figures are held to (docs/distributed.md, Costs); the start-up is paper-ugv's.
TARGETS = {"wall_ratio": 1.3, "overhead_ms_11_processes": 2.0, "startup_s": 1.5}
# The wall-ratio target is of whole processes, as a user runs them: judged on the median of the
# alternated pairs (the bench's own `wall_ratio` runs its distributed episode from a warm process).
JUDGED = {"wall_ratio": "whole_process_ratio_median"}


def _planner_available(sc: Scenario) -> Scenario:
    """The scenario, with random UGVs if the VPM planner has not been written yet."""
    if sc.ugv.planner.startswith("vpm") and importlib.util.find_spec("agents.ugv.agent") is None:
        return with_changes(sc, {"ugv.planner": "random"})
    return sc


def inprocess_tick_s(sc: Scenario) -> list[float]:
    """Wall time of each tick of the in-process loop (deploy.runtime.local's loop, timed, no recording)."""
    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {name: make_agent(team, name) for name in lock.names}
    out = []
    for _ in range(sc.ticks):
        t0 = time.perf_counter()
        commands = {}
        for name in lock.names:
            obs = decode(encode(lock.observation(name)), Observation)
            commands[name] = decode(encode(agents[name].step(obs)), Command)
        lock.advance(commands)
        out.append(time.perf_counter() - t0)
    return out


def whole_process_s(scenario: str, out: Path, inprocess: bool, ticks: int | None = None) -> dict:
    """`vpm run SCENARIO` (or `--inprocess`) in a process of its own, timed from its start to its
    exit: {"wall_s", "avg_latency"}. Raises RuntimeError, with the end of what it printed, if the
    run fails."""
    argv = [sys.executable, "-m", "deploy.cli", "run", scenario, "--no-progress", "--out", str(out)]
    argv += ["--inprocess"] if inprocess else []
    argv += ["--ticks", str(ticks)] if ticks is not None else []
    t0 = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        said = (done.stdout + done.stderr).strip().splitlines()[-5:]
        raise RuntimeError(f"{' '.join(argv[1:])} exited {done.returncode}: " + " / ".join(said))
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "avg_latency": summary["avg_latency"]}


def whole_process_pairs(scenario: str, tmp: Path, pairs: int, ticks: int | None = None) -> dict:
    """`pairs` alternated pairs of whole-process runs (whole_process_s): each one's wall time,
    the ratio distributed / in-process of each pair, and whether every run ended the same."""
    walls: dict[str, list[float]] = {"distributed": [], "inprocess": []}
    latencies = set()
    for pair in range(pairs):
        order = ("distributed", "inprocess") if pair % 2 == 0 else ("inprocess", "distributed")
        for mode in order:
            out = tmp / f"whole-{mode}-{pair}"
            run = whole_process_s(scenario, out, mode == "inprocess", ticks)
            walls[mode].append(round(run["wall_s"], 3))
            latencies.add(run["avg_latency"])
            shutil.rmtree(out, ignore_errors=True)
    ratios = [
        round(d / i, 3) for d, i in zip(walls["distributed"], walls["inprocess"], strict=True)
    ]
    return {
        "whole_process_wall_s": walls,
        "whole_process_ratios": ratios,
        "whole_process_ratio_median": statistics.median(ratios),
        "whole_process_same_latency": len(latencies) == 1,
    }


def _start_echoes(args: list[str], names: list[str], ticks: int) -> list[subprocess.Popen]:
    """One `python -m deploy.bench.transport ARGS NAME TICKS` echo process per name."""
    return [
        subprocess.Popen(
            [sys.executable, "-m", "deploy.bench.transport", *args, name, str(ticks)],
            start_new_session=True,
        )
        for name in names
    ]


def _reap(procs: list[subprocess.Popen]) -> None:
    """Wait briefly for each echo process to finish its ticks; kill any that does not."""
    for proc in procs:
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def bare_lockstep_tick_s(agents: int = 11, ticks: int = 300) -> list[float]:
    """Lockstep with no world: tiny observations out to `agents` processes, their answers back.

    The transport alone (Zenoh, the codec, the agent loop, process wake-ups) on this machine now.
    """
    endpoint, run = default_endpoint(), "bench-bare"
    names = [ugv_name(i) for i in range(agents)]
    keys = Keys(run)
    procs = []
    with open_router(endpoint) as session:
        presence = Presence(session, keys, WORLD)
        commands = Receiver(session, keys.all_cmd, Command)
        out = {n: Sender(session, keys.obs(n)) for n in names}
        try:
            procs += _start_echoes(["--echo", endpoint, run], names, ticks)
            if presence.wait_for(names, 60):
                raise RuntimeError("the echo processes did not come up")
            times = []
            for tick in range(ticks):
                t0 = time.perf_counter()
                for name in names:
                    out[name].send(Observation(name, tick, (0, 0)))
                waiting = set(names)
                while waiting:
                    got = commands.recv(10.0)
                    if got is None:
                        raise RuntimeError("an echo process stopped answering")
                    waiting.discard(got[1].agent)
                times.append(time.perf_counter() - t0)
        finally:
            presence.close()
            _reap(procs)
    return times


def raw_lockstep_tick_s(agents: int = 11, ticks: int = 300) -> list[float]:
    """The same lockstep in plain Zenoh: 16-byte payloads echoed by `agents` processes, no codec,
    no agent loop, no telemetry. What the transport itself costs on this machine now (first
    measured at ~1.0 ms, BARE_LOCKSTEP_MS); the gap to `bare_lockstep_tick_s` is this project's
    per-message Python."""
    import zenoh

    endpoint, names = default_endpoint(), [f"raw-{i}" for i in range(agents)]
    procs = []
    with open_router(endpoint) as session:
        up = session.liveliness().declare_subscriber(
            "bench/raw/alive/*", zenoh.handlers.FifoChannel(4 * agents), history=True
        )
        answers = session.declare_subscriber("bench/raw/cmd/*", zenoh.handlers.FifoChannel(4096))
        pubs = [session.declare_publisher(f"bench/raw/obs/{n}") for n in names]
        try:
            procs += _start_echoes(["--raw-echo", endpoint], names, ticks)
            seen: set[str] = set()
            deadline = time.monotonic() + 60
            while len(seen) < agents:
                sample = up.try_recv()
                if sample is None:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the raw echo processes did not come up")
                    time.sleep(0.01)
                    continue
                seen.add(str(sample.key_expr))
            times = []
            for _ in range(ticks):
                t0 = time.perf_counter()
                for pub in pubs:
                    pub.put(b"0123456789abcdef")
                for _ in names:
                    answers.recv()
                times.append(time.perf_counter() - t0)
        finally:
            _reap(procs)
    return times


def _raw_echo(endpoint: str, name: str, ticks: int) -> int:
    import zenoh

    with open_client(endpoint) as session:
        obs = session.declare_subscriber(f"bench/raw/obs/{name}", zenoh.handlers.FifoChannel(64))
        pub = session.declare_publisher(f"bench/raw/cmd/{name}")
        token = session.liveliness().declare_token(f"bench/raw/alive/{name}")
        for _ in range(ticks):
            pub.put(obs.recv().payload.to_bytes())
        token.undeclare()
    return 0


def _echo(endpoint: str, run: str, name: str, ticks: int) -> int:
    from agents.process import run_agent
    from agents.ugv.simple import StayUGV

    with open_client(endpoint) as session:
        link = AgentLink(session, Keys(run), name)
        try:
            return run_agent(StayUGV(name), link, ticks)
        finally:
            link.close()


def _cpu_per_tick(sc: Scenario, out: Path) -> dict:
    """Run `sc` distributed into `out` while sampling every process's CPU time; returns each
    process's CPU ms per tick (deploy.bench.soak.cpu_ms_per_tick)."""
    from deploy.bench.soak import Sampler, cpu_ms_per_tick
    from deploy.runtime.local import run_id

    endpoint = default_endpoint()
    sampler = Sampler(out, endpoint, run_id(sc, "distributed"), sc.ticks, 0.25, cpu=True)
    sampler.start()
    try:
        run_distributed(sc, out, listen=endpoint, progress=False)
    finally:
        sampler.stop.set()
        sampler.join(10)
    return cpu_ms_per_tick(sampler.samples, sc.ticks)


def _world_ticks(out: Path) -> list[float]:
    return json.loads((out / "world.json").read_text())["tick_s"]


def checkpoint_ms(sc: Scenario, ticks: int = 30, saves: int = 320) -> dict:
    """Milliseconds a tick's checkpoint costs, per process kind, after `ticks` ticks of the run:
    on average over `saves` ticks (a step logged, and a whole save every FULL_EVERY), and of a
    whole save alone (`{name}_whole`, `{name}_bytes`); for the world also the report log's append
    (`world_report_log`: the world pays both a tick)."""
    from deploy.runtime.checkpoint import (
        CheckpointStore,
        ReportLog,
        StepStore,
        WorldStore,
        agent_references,
        world_references,
    )
    from world.server import ServerStats

    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in team.names}
    for _ in range(ticks):
        commands = {n: a.step(lock.observation(n)) for n, a in agents.items()}
        report = lock.advance(commands)
    payloads = [(n, encode(c)) for n, c in commands.items()]
    world_state = (lock, ServerStats(), report)
    out = {}

    def timed(save) -> float:
        t0 = time.perf_counter()
        for i in range(saves):
            save(i)
        return round((time.perf_counter() - t0) / saves * 1e3, 3)

    with tempfile.TemporaryDirectory(prefix="vpm-ckpt-") as tmp:
        tmp = Path(tmp)
        world_refs, shared = world_references(team, lock), agent_references(team)
        world = WorldStore(tmp / "logged", "world", "bench", world_refs, every_s=1e9)
        out["world"] = timed(lambda i: world.save(i, world_state, payloads))
        whole = CheckpointStore(tmp / "whole", "world", "bench", world_refs)
        out["world_whole"] = timed(lambda i: whole.save(world_state, i))
        out["world_bytes"] = max(p.stat().st_size for p in (tmp / "whole").glob("world.*.ckpt"))

        def agent_figures(name: str) -> None:
            agent, obs = agents[name], lock.observation(name)
            steps = StepStore(tmp / "logged", name, "bench", shared, every_s=1e9)
            command = Command(name, ticks, (0,))
            out[name] = timed(
                lambda i: steps.save(agent, dataclasses.replace(obs, tick=i), command)
            )
            whole = CheckpointStore(tmp / "whole", name, "bench", shared)
            out[f"{name}_whole"] = timed(lambda i: whole.save(agent, i, command))
            files = (tmp / "whole").glob(f"{name}.*.ckpt")
            out[f"{name}_bytes"] = max(p.stat().st_size for p in files)

        for name in ("ugv-0", "uav"):
            if name in agents:
                agent_figures(name)
        journal = ReportLog(tmp / "reports")
        out["world_report_log"] = timed(
            lambda i: journal.append(dataclasses.replace(report, tick=i + 1))
        )
        journal.close()
    return out


def bench_transport(
    scenario: str = "paper-ugv",
    overhead_ticks: int = 300,
    episode_ticks: int | None = None,
    whole_pairs: int = WHOLE_PAIRS,
) -> dict:
    """The figures as a dict (see the module's docstring); `episode_ticks` shortens the episode,
    `whole_pairs` is how many alternated pairs of whole `vpm run` processes are timed."""
    sc = _planner_available(load_scenario(scenario))
    if episode_ticks is not None:
        sc = with_changes(sc, {"ticks": episode_ticks})
    with tempfile.TemporaryDirectory(prefix="vpm-bench-") as tmp:
        tmp = Path(tmp)
        whole = (
            whole_process_pairs(scenario, tmp, whole_pairs, episode_ticks) if whole_pairs else {}
        )
        t0 = time.perf_counter()
        local = run_inprocess(sc, tmp / "inprocess", progress=False)
        local_wall = time.perf_counter() - t0
        t0 = time.perf_counter()
        dist = run_distributed(sc, tmp / "distributed", progress=False)
        dist_wall = time.perf_counter() - t0
        dist_ticks = sum(_world_ticks(tmp / "distributed"))

        many = with_changes(
            sc,
            {"ugv.count": 10, "ugv.planner": "stay", "uav.enabled": True, "ticks": overhead_ticks},
        )
        local_tick = statistics.median(inprocess_tick_s(many))
        bare_tick = statistics.median(bare_lockstep_tick_s(11, overhead_ticks))
        raw_tick = statistics.median(raw_lockstep_tick_s(11, overhead_ticks))
        cpu = _cpu_per_tick(many, tmp / "many")
        many_ticks = _world_ticks(tmp / "many")
        # The same with mutual TLS and access control on every link.
        certs = tmp / "certs"
        make_certs(certs, default_names(agent_names(many), 0))
        run_distributed(many, tmp / "secure", progress=False, secure=certs)
        secure_ticks = _world_ticks(tmp / "secure")
    dist_tick = statistics.median(many_ticks)
    secure_tick = statistics.median(secure_ticks)
    cores = usable_cores()
    figures = {
        "benchmark": "transport",
        "scenario": f"{sc.name}: {sc.ticks} ticks, {sc.ugv.count} UGVs ({sc.ugv.planner})"
        + (f" + UAV ({sc.uav.policy})" if sc.uav.enabled else ""),
        "same_latency": dist["latency_per_tick"] == local["latency_per_tick"],
        "deadline_misses": dist["deadline_misses"],
        **whole,
        "inprocess_wall_s": round(local_wall, 3),
        "distributed_wall_s": round(dist_wall, 3),
        "wall_ratio": round(dist_wall / local_wall, 3),
        "distributed_ticks_s": round(dist_ticks, 3),
        "ticks_ratio": round(dist_ticks / local_wall, 3),
        "startup_s": dist.get("startup_s"),
        "overhead_scenario": f"{overhead_ticks} ticks, 10 UGVs (stay) + UAV: 11 agent processes",
        "inprocess_tick_ms": round(1e3 * local_tick, 3),
        "distributed_tick_ms": round(1e3 * dist_tick, 3),
        "distributed_tick_p90_ms": round(1e3 * statistics.quantiles(many_ticks, n=10)[-1], 3),
        "overhead_ms_11_processes": round(1e3 * (dist_tick - local_tick), 3),
        # Where the overhead goes: each process's CPU a tick (ticks 20%-90% of the run), and
        # their sum, which on a machine with fewer cores than processes is what a tick waits for.
        "cpu_ms_per_tick_by_process": cpu,
        "cpu_ms_per_tick_total": round(sum(cpu.values()), 3) if cpu else None,
        "cores": cores,
        "cpu_bound_tick_ms": round(sum(cpu.values()) / cores, 3) if cpu else None,
        "secure_tick_ms": round(1e3 * secure_tick, 3),
        "secure_extra_ms": round(1e3 * (secure_tick - dist_tick), 3),
        "bare_lockstep_ms": round(1e3 * bare_tick, 3),
        "raw_zenoh_lockstep_ms": round(1e3 * raw_tick, 3),
        "bare_lockstep_ms_api_notes": BARE_LOCKSTEP_MS,
        "checkpoint_ms_per_tick": checkpoint_ms(sc),
        "targets": TARGETS,
    }
    figures["met"] = met(figures, TARGETS, judged=JUDGED)
    return figures


if __name__ == "__main__":
    if sys.argv[1:2] == ["--raw-echo"]:
        endpoint, name, ticks = sys.argv[2:5]
        sys.exit(_raw_echo(endpoint, name, int(ticks)))
    if sys.argv[1:2] == ["--echo"]:
        endpoint, run, name, ticks = sys.argv[2:6]
        sys.exit(_echo(endpoint, run, name, int(ticks)))
    print(json.dumps(bench_transport(), indent=2))
