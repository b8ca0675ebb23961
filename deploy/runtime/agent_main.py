"""Entry of one agent process: build the agent from the scenario, exactly as every runner does, and
run the lockstep loop of agents/process.py over a Zenoh link."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from agents.base import UAV_NAME
from agents.process import run_agent
from comms import trace
from comms.keys import Keys
from comms.session import open_client
from comms.transport import AgentLink
from deploy.runtime.checkpoint import FULL_EVERY, StepStore, TelemetryLog, agent_references
from deploy.runtime.child import (
    CONNECT_TIMEOUT_MS,
    add_child_arguments,
    credentials,
    read_scenario,
    run_main,
    start_child,
)
from deploy.scenario.team import Team, build_team, is_plugin_agent, make_agent
from world.lockstep import moves_a_tick

log = logging.getLogger(__name__)
# After the run, how long telemetry is kept for a coordinator that has not recorded it all yet
# (one being restarted, say).
SETTLE_S = 120.0


def main(argv: list[str] | None = None, team: Team | None = None) -> int:
    """Run one agent; `team` is the run's, already built (by the host's zygote), or None."""
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.agent_main")
    add_child_arguments(parser)
    parser.add_argument("--name", required=True, help="the agent, e.g. ugv-0 or uav")
    parser.add_argument("--checkpoints", type=Path, help="save and resume the agent's state here")
    args = parser.parse_args(argv)
    start_child(args.name)
    trace.start(args.name)
    sc = read_scenario(args.scenario)
    if team is None or team.scenario != sc:
        team = build_team(sc)
    agent = make_agent(team, args.name)
    store, resume, replayed, kept = None, None, [], None
    if args.checkpoints is not None:
        # A plug-in whose step is not a function of its state and observation (see README, Your
        # own planner) asks to be saved whole every step, since its log could not be replayed.
        every = getattr(agent, "checkpoint_every", FULL_EVERY)
        store = StepStore(args.checkpoints, args.name, args.instance, agent_references(team), every)
        restored = store.load(agent)
        if restored is not None:
            agent, resume = restored.agent, (restored.tick, restored.command)
            replayed = store.replayed
            log.info("resumed %s from its checkpoint of tick %d", args.name, restored.tick)
        kept = TelemetryLog(args.checkpoints, args.name, args.instance)
    secure = credentials(args, args.name)
    with open_client(args.endpoint, CONNECT_TIMEOUT_MS, secure) as session:
        link = AgentLink(session, Keys(args.run), args.name, kept)
        log.info("up: %s on %s", args.name, args.endpoint)
        try:
            check = is_plugin_agent(sc, args.name)  # the built-in agents' output is known to pass
            moves = moves_a_tick(args.name == UAV_NAME, sc.ugv.speed)
            rc = run_agent(
                agent,
                link,
                sc.ticks,
                store=store,
                resume=resume,
                check=check,
                max_moves=moves,
                replayed=replayed,
            )
            if rc == 0 and not link.settle(sc.ticks, SETTLE_S):
                log.warning("the coordinator did not record the run's end within %g s", SETTLE_S)
            return rc
        finally:
            link.close()


if __name__ == "__main__":
    sys.exit(run_main(main, "agent_main"))
