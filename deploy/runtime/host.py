"""`vpm host`: run some of a run's agents on this machine, given only the world's endpoint.

The host first asks the world for the run's spec (scenario and files, checked against their
digests) and writes it to its run folder. Then it opens this machine's one Zenoh router: it listens
on loopback for the host's agent processes and connects to the world's router (retrying for as long
as it lives, so a partitioned host rejoins by itself); under --secure its access-control list is
built from the spec's agents, which is why the spec comes first. It supervises its agents there,
restarting a crashed one with backoff, and exits 0 once every agent has seen the run end. If its
supervisor gives up (an agent kept failing, or sent what the wire refuses), it tells the world why
(a GaveUp) before it exits, so that the world does not wait for agents that will not come back.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from comms.keys import Keys
from comms.messages import GAVE_UP_HOST_MAX, GAVE_UP_REASON_MAX, GaveUp
from comms.secure import Credentials, access_control
from comms.session import (
    endpoint_address,
    free_port,
    loopback_endpoint,
    open_client,
    open_host_router,
)
from comms.trace import TRACE_DIR
from comms.transport import Sender, SpecError, fetch_spec
from deploy.runtime.certs import check_credentials, check_team
from deploy.runtime.child import agent_names
from deploy.runtime.distributed import warm_kernels
from deploy.runtime.spec import SpecMismatch, install_spec
from deploy.runtime.supervisor import HostSupervisor, SupervisorError, SupervisorParams, say


class HostError(RuntimeError):
    """The host cannot take part: no world answered, the spec was bad, or unknown agents."""


@dataclass(frozen=True)
class HostParams:
    wait_s: float = 600.0  # how long to wait for a world to answer at the endpoint
    max_restarts: int = 3  # per agent
    progress: bool = True
    secure: Path | None = None  # the run's certificates (vpm certs)
    name: str | None = None  # this host router's certificate name, under --secure
    trace: bool = False  # each agent writes its tick loop's timeline to DIR/trace/


def parse_agents(text: str) -> list[str] | None:
    """ "all" -> None (every agent of the run), else the comma-separated names, in order."""
    if text.strip() == "all":
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise HostError("--agents: expected agent names (e.g. ugv-0,ugv-1) or 'all'")
    return names


def choose_agents(wanted: Sequence[str] | None, known: Sequence[str]) -> list[str]:
    if wanted is None:
        return list(known)
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise HostError(
            f"--agents: the run has no {', '.join(unknown)} (it has {', '.join(known)})"
        )
    return list(dict.fromkeys(wanted))


def run_host(
    connect: str,
    agents: Sequence[str] | None,
    out_dir: Path | None = None,
    params: HostParams = HostParams(),
    listen: str | None = None,
) -> dict:
    """Join the run behind `connect` with `agents` (None: all); returns what host.json records,
    and the host's folder as "out".

    Raises HostError or SupervisorError (the message says why), EndpointError for a bad endpoint."""
    endpoint_address(connect)
    listen = listen or loopback_endpoint(free_port())
    secure = None
    if params.secure is not None:
        if not params.name:
            raise HostError("--name: a secure host needs its certificate's name (e.g. h1)")
        secure = Credentials(params.secure, params.name)
        check_credentials(secure)
    say(f"host: connecting to the world at {connect}")
    spec = _fetch(connect, params.wait_s, secure)
    out = Path(out_dir) if out_dir else Path("runs") / f"{spec.run}-host-{time.strftime('%H%M%S')}"
    try:
        sc = install_spec(spec, out)
    except SpecMismatch as e:
        raise HostError(f"{connect}: the run spec is damaged: {e}") from None
    names = choose_agents(agents, agent_names(sc))
    if secure is not None:
        check_team(params.secure, names, agent_names(sc))
    say(
        f"host: joined run {spec.run} ({sc.name}, seed {sc.seed}, {sc.ticks} ticks; spec "
        f"{spec.digest[:12]}); running {', '.join(names)}; logs in {out / 'logs'}"
    )
    warm_kernels(sc, params.progress)
    acl = access_control(agent_names(sc), world_peer=True) if secure else None
    with open_host_router(listen, connect, secure, acl) as session:
        supervisor = HostSupervisor(
            sc,
            out,
            listen,
            spec.run,
            names,
            SupervisorParams(
                max_restarts=params.max_restarts,
                progress=params.progress,
                secure=params.secure,
                trace=out / TRACE_DIR if params.trace else None,
            ),
            spec.instance,
        )
        told: list[Sender | None] = []

        def tell(error: SupervisorError) -> None:
            if not told:  # once: by the supervisor before it stops the agents, or from here
                told.append(
                    _tell_world(session, Keys(spec.run), gave_up(params.name, names, error))
                )

        supervisor.on_give_up = tell
        try:
            record = supervisor.run()
        except SupervisorError as e:
            tell(e)
            time.sleep(GAVE_UP_FLUSH_S)  # for the GaveUp to leave before the router closes
            for sender in told:
                if sender is not None:
                    sender.close()
            raise
    say(f"host: the run is over ({record['restarts']} restarts)")
    return {**record, "out": str(out)}


def gave_up(name: str | None, agents: Sequence[str], error: Exception) -> GaveUp:
    """What the host tells the world: its name (this machine's without --name) and its error, cut
    to what the world's codec takes (a longer one would be refused there, and never heard)."""
    host = (name or socket.gethostname())[:GAVE_UP_HOST_MAX]
    return GaveUp(host, tuple(agents), str(error)[:GAVE_UP_REASON_MAX])


GAVE_UP_FLUSH_S = 0.5  # for the GaveUp to leave before the router closes (Zenoh puts are async)


def _tell_world(session: zenoh.Session, keys: Keys, message: GaveUp) -> Sender | None:
    """Tell the world this host has given up on its agents (a world out of reach is not told);
    returns the sender, to close once the put has had GAVE_UP_FLUSH_S to leave. It is put before
    the agents are stopped: stopped first, their tokens went first, and a world under `skip`,
    no longer waiting for them, could run to its end before it heard why."""
    try:
        sender = Sender(session, keys.gave_up)
        sender.send(message)
        return sender
    except zenoh.ZError as e:
        say(f"host: could not tell the world it gave up ({e})")
        return None


def _fetch(connect: str, wait_s: float, secure: Credentials | None):
    """The run's spec, asked of the world's router directly."""
    try:
        with open_client(connect, int(wait_s * 1000), secure) as session:
            return fetch_spec(session, wait_s)
    except SpecError as e:
        raise HostError(f"{connect}: {e}") from None
    except zenoh.ZError as e:
        raise HostError(f"{connect}: cannot reach the world within {wait_s:g} s ({e})") from None


__all__ = ["HostError", "HostParams", "SupervisorError", "parse_agents", "run_host"]
