"""The in-process runner: world, agents, radio and recorder in one loop.

Every observation and command goes through the same codec as on the wire, so this run and the
distributed one see identical bytes and produce bit-identical per-tick latency; so does a plug-in
planner's telemetry when the run is recorded, and the recording is made from the decoded copy, as
a distributed run's is (the built-in agents' telemetry is known to pass, and its round trip would
add about 0.15 s to a recorded paper-ugv run of 4-5 s). What an agent sends that the wire would
refuse or cannot carry (a move out of range, a plan that is not a list of cells, a value msgpack
cannot encode, a command for another tick) stops the run with an AgentOutputError naming the agent
and the tick. A distributed run checks a plug-in's output the same way, in the plug-in's process
(agents/process.py), and stops.
"""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from agents.process import on_the_wire
from comms.messages import Command, Observation, Telemetry, decode, encode
from deploy.runtime.child import usable_cores
from deploy.runtime.summary import make_summary, write_summary
from deploy.scenario.config import Scenario
from deploy.scenario.team import build_team, is_plugin_agent, make_agent, make_lockstep


def run_id(sc: Scenario, mode: str) -> str:
    return f"{sc.name}-s{sc.seed}-{mode}"


def _fit_threads() -> None:
    """No more numba threads than the cores this process may use: numba starts one per core of
    the machine, which a container's CPU quota does not lower (results do not depend on it)."""
    import numba

    cores = usable_cores()
    if numba.get_num_threads() > cores:
        numba.set_num_threads(cores)


def run_inprocess(
    sc: Scenario,
    out_dir: str | Path | None = None,
    progress: bool = True,
    record: bool = True,
    live: str | None = None,
) -> dict:
    """Run a scenario to the end in this process; write run.rrd and summary.json to `out_dir`
    (and stream the recording to the viewer at gRPC URL `live`, if given)."""
    # Imported here: a distributed run's supervisor imports this module but never records, and
    # importing Rerun took 0.3-0.4 s of its start.
    from deploy.output.recorder import Recorder

    t0 = time.perf_counter()
    _fit_threads()
    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {name: make_agent(team, name) for name in lock.names}
    out = Path(out_dir) if out_dir is not None else None
    recorder = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if record:
            recorder = Recorder.for_scenario(
                out / "run.rrd",
                run_id(sc, "inprocess"),
                sc,
                team.occupancy,
                lock.names,
                live,
            )
    per_tick: list[float] = []
    plugins = [i for i, n in enumerate(lock.names) if is_plugin_agent(sc, n)]
    report = None
    startup_s = time.perf_counter() - t0
    bar = tqdm(
        total=sc.ticks, desc=f"{sc.name} in-process", unit="tick", disable=not progress, leave=False
    )
    try:
        for _ in range(sc.ticks):
            commands = {}
            for name in lock.names:
                obs = decode(encode(lock.observation(name)), Observation)
                commands[name] = on_the_wire(
                    agents[name].step(obs), Command, name, obs.tick, lock.move_limit(name)
                )
            report = lock.advance(commands)
            per_tick.append(report.avg_latency)
            if recorder is not None:
                telemetry = [agents[n].telemetry() for n in lock.names]
                for i in plugins:
                    telemetry[i] = on_the_wire(telemetry[i], Telemetry, lock.names[i], obs.tick)
                recorder.log_tick(report, telemetry)
            bar.update(1)
            bar.set_postfix(latency=f"{report.avg_latency:.3f}", refresh=False)
    finally:
        bar.close()
        if recorder is not None:
            recorder.close()
    summary = make_summary(
        sc, "inprocess", per_tick, report, time.perf_counter() - t0, startup_s=round(startup_s, 3)
    )
    if out is not None:
        write_summary(out, summary)
    return summary
