"""Entry of one agent process: build the agent from the scenario, exactly as every runner does, and
run the lockstep loop of agents/process.py over a Zenoh link."""

from __future__ import annotations

import argparse
import logging
import sys

from agents.process import run_agent
from comms.keys import Keys
from comms.session import open_client
from comms.transport import AgentLink
from deploy.runtime.child import (
    CONNECT_TIMEOUT_MS,
    add_child_arguments,
    credentials,
    read_scenario,
    start_child,
)
from deploy.scenario.team import build_team, make_agent

log = logging.getLogger("vpm.agent")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.agent_main")
    add_child_arguments(parser)
    parser.add_argument("--name", required=True, help="the agent, e.g. ugv-0 or uav")
    args = parser.parse_args(argv)
    start_child(args.name)
    sc = read_scenario(args.scenario)
    agent = make_agent(build_team(sc), args.name)
    secure = credentials(args, args.name)
    with open_client(args.endpoint, CONNECT_TIMEOUT_MS, secure) as session:
        link = AgentLink(session, Keys(args.run), args.name)
        log.info("up: %s on %s", args.name, args.endpoint)
        try:
            return run_agent(agent, link, sc.ticks)
        finally:
            link.close()


if __name__ == "__main__":
    sys.exit(main())
