"""Entry of the world server process: build the Lockstep from the scenario and serve the run, and
answer every host that asks what to run (the scenario and its files, deploy/runtime/spec.py)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from comms import trace
from comms.keys import WORLD, Keys
from comms.secure import access_control
from comms.session import open_router
from comms.transport import SpecServer
from deploy.runtime.certs import read_names
from deploy.runtime.checkpoint import ReportLog, WorldStore, world_references
from deploy.runtime.child import (
    CHECKPOINTS_DIR,
    READY_FILE,
    STATS_FILE,
    STOPPED,
    add_child_arguments,
    credentials,
    read_scenario,
    run_main,
    start_child,
)
from deploy.runtime.spec import build_spec
from deploy.scenario.team import Team, build_team, make_lockstep
from world.server import ServerError, ServerParams, WorldServer

log = logging.getLogger(__name__)


def main(argv: list[str] | None = None, team: Team | None = None) -> int:
    """Serve the run; `team` is the run's, already built (by the host's zygote), or None."""
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.world_main")
    add_child_arguments(parser)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--deadline", type=float, default=10.0)
    parser.add_argument("--start-timeout", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=None)
    parser.add_argument("--on-fault", choices=("wait", "skip"), default="wait")
    args = parser.parse_args(argv)
    start_child("world")
    trace.start(WORLD)
    sc = read_scenario(args.scenario)
    if team is None or team.scenario != sc:
        team = build_team(sc)
    lock = make_lockstep(team)
    # After every tick the lockstep is saved, whole or as the tick's commands logged (the map and
    # its table are references, not copies); a restarted world goes on from the last good one.
    store = WorldStore(
        args.out / CHECKPOINTS_DIR, "world", args.instance, world_references(team, lock)
    )
    resumed = None
    restored = store.load(lock)
    if restored is not None:
        lock, stats, report = restored.agent
        resumed = (stats, report)
        log.info("resumed the world from its checkpoint of tick %d", restored.tick)
    journal = ReportLog(args.out / CHECKPOINTS_DIR, upto=lock.tick)
    secure = credentials(args, WORLD)
    acl = None
    if secure is not None:  # every agent of the run, and the host routers vpm certs named
        acl = access_control(lock.names, read_names(args.secure)["hosts"])
    params = ServerParams(
        args.deadline, args.start_timeout, rate_hz=args.rate, on_fault=args.on_fault
    )
    try:
        session = open_router(args.endpoint, secure, acl)
    except Exception as e:  # zenoh raises ZError for a busy or bad endpoint
        log.error("cannot listen on %s: %s", args.endpoint, e)
        return 1
    keys = Keys(args.run)
    spec = build_spec(sc, args.run, args.instance)
    with session:
        specs = SpecServer(session, keys, spec)
        server = WorldServer(lock, session, keys, params, store.save, resumed, journal)
        (args.out / READY_FILE).write_text(args.endpoint + "\n")
        log.info("up: listening on %s; run spec %s", args.endpoint, spec.digest)
        try:
            stats = server.run(sc.ticks)
        except ServerError as e:
            log.error("%s", e)
            return STOPPED
        finally:
            server.close()
            specs.close()
            journal.close()
    (args.out / STATS_FILE).write_text(
        json.dumps(
            {
                "ready_at": stats.ready_at,
                "first_tick_at": stats.first_tick_at,
                "tick_s": stats.tick_s,
                "late": stats.late,
                "rejected": stats.rejected,
                "rejoined": stats.rejoined,
                "gave_up": list(stats.gave_up),
                "misses": lock.misses,
            }
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main, "world_main"))
