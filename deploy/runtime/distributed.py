"""The distributed run on the world host: the world server, the coordinator and the agents placed
here, each in its own process, talking over Zenoh on one endpoint (loopback unless told otherwise).

`vpm run` places every agent here; `vpm world` places those named with --agents here, and waits for
the rest to join from other hosts (deploy/runtime/host.py).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

from agents.base import UAV_NAME, ugv_name
from comms.keys import COORDINATOR, WORLD
from comms.session import endpoint_address, free_port, loopback_endpoint
from comms.trace import TRACE_DIR
from deploy.runtime.certs import check_team
from deploy.runtime.child import SCENARIO_FILE, agent_names, read_scenario
from deploy.runtime.local import run_id, run_inprocess
from deploy.runtime.supervisor import RUN_FILE, Supervisor, SupervisorError, SupervisorParams
from deploy.runtime.zygote import zygote_enabled
from deploy.scenario.config import Scenario, ScenarioError, with_changes
from deploy.scenario.plugins import is_plugin
from world.maps import MapError

__all__ = ["SupervisorError", "default_endpoint", "resume_distributed", "run_distributed"]


def default_endpoint() -> str:
    """Loopback on a port that is free now."""
    return loopback_endpoint(free_port())


def warm_kernels(sc: Scenario, progress: bool = True) -> float:
    """Build here, before anything starts, the agents that may fail to build (a plug-in planner,
    the UAV with a PPO policy, which loads its checkpoint), so that such a scenario fails at once,
    in one line; the built-in planners and the other UAV policies cannot fail on a valid scenario,
    and building the team for them took 0.25-0.3 s of every run's wall time for nothing. Without
    a zygote (deploy/runtime/zygote.py: VPM_ZYGOTE=0), also compile (or load from numba's cache)
    every kernel the processes will use: on a fresh install, seven processes compiling the same
    kernels at once on two cores took longer than the start-up timeout; one tick in-process walks
    every code path. With one, the zygote loads them once for its children. Returns the seconds
    it took."""
    t0 = time.perf_counter()
    try:
        if zygote_enabled():
            names = [ugv_name(0)] if sc.ugv.count and is_plugin(sc.ugv.planner) else []
            names += [UAV_NAME] if sc.uav.enabled and sc.uav.policy == "ppo" else []
            if names:  # (imported only then: it imports numba, which the rest does not need)
                from deploy.scenario.team import build_team, make_agent

                team = build_team(sc)
                for name in names:
                    make_agent(team, name)
        else:
            if progress:
                print(
                    "vpm: preparing kernels (compiled on the first run, then cached)...", flush=True
                )
            run_inprocess(with_changes(sc, {"ticks": 1}), None, progress=False, record=False)
    except (ScenarioError, MapError):
        raise  # the scenario's own fault: the CLI prints it as one line, exit code 2
    except (OSError, ValueError) as exc:  # e.g. a missing checkpoint: every process would fail
        raise SupervisorError(f"the run cannot start: {exc}") from exc
    return time.perf_counter() - t0


def run_distributed(
    sc: Scenario,
    out_dir: str | Path,
    listen: str | None = None,
    rate: float | None = None,
    progress: bool = True,
    deadline_s: float = 10.0,
    max_restarts: int = 3,
    local_agents: Sequence[str] | None = None,
    start_timeout_s: float = 180.0,
    secure: Path | None = None,
    on_fault: str = "wait",
    live: str | None = None,
    trace: bool = False,
) -> dict:
    """Run `sc` as one process per agent plus world server and coordinator; returns the summary.

    `listen` is the world server's endpoint (default: loopback, a free port); `rate` caps ticks a
    second; `local_agents` are the agents to run here (default all; the others must join from
    hosts within `start_timeout_s`); `secure` is the run's certificates folder (mutual TLS and
    access control on every link); `on_fault` is the world's fault policy; `live` is
    a viewer's gRPC URL the recording is streamed to as well; `trace`: every process writes the
    timeline of its tick loop to DIR/trace/ (comms.trace, read by deploy.output.trace). Writes DIR/run.rrd,
    DIR/summary.json, DIR/processes.json and DIR/logs/. Raises SupervisorError when the run cannot
    be carried out; before anything starts, EndpointError for a `listen` that is no endpoint and
    CertError for credentials that cannot work.
    """
    endpoint = listen or default_endpoint()
    endpoint_address(endpoint)  # a clear EndpointError before anything starts
    if secure is not None:
        names = [WORLD, COORDINATOR, *(agent_names(sc) if local_agents is None else local_agents)]
        check_team(secure, names, agent_names(sc))
    params = SupervisorParams(
        deadline_s=deadline_s,
        rate_hz=rate,
        max_restarts=max_restarts,
        progress=progress,
        start_timeout_s=start_timeout_s,
        secure=secure,
        on_fault=on_fault,
        live=live,
        trace=Path(out_dir) / TRACE_DIR if trace else None,
    )
    supervisor = Supervisor(
        sc, Path(out_dir), endpoint, run_id(sc, "distributed"), params, local_agents
    )
    warm_kernels(sc, progress)
    return supervisor.run()


class AlreadyFinished(Exception):
    """`vpm run --resume` of a run that ended: its summary, untouched."""

    def __init__(self, summary: dict) -> None:
        super().__init__("the run is finished")
        self.summary = summary


def resume_distributed(out_dir: str | Path, progress: bool = True) -> dict:
    """Go on with the distributed run in `out_dir` from what its processes left there (their
    checkpoints, the world's report log, the recording's sealed segments), with the settings it
    was started with; returns its summary, which equals that of the run had it never stopped.
    Raises AlreadyFinished for a run that is complete, SupervisorError for a folder that holds
    no run to resume."""
    out = Path(out_dir)
    try:
        record = json.loads((out / RUN_FILE).read_text())
        sc = read_scenario(out / SCENARIO_FILE)
    except (OSError, ValueError, KeyError) as e:
        raise SupervisorError(f"{out} holds no distributed run to resume ({e})") from None
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if summary is not None and summary.get("complete"):
        raise AlreadyFinished(summary)
    params = dict(record["params"], progress=progress)
    for path in ("secure", "trace"):
        if params.get(path) is not None:
            params[path] = Path(params[path])
    supervisor = Supervisor(
        sc, out, record["endpoint"], record["run"], SupervisorParams(**params),
        record["local_agents"],
    )  # fmt: skip
    warm_kernels(sc, progress)
    return supervisor.run(resume=record)
