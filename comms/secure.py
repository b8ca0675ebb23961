"""Trust on the wire: mutual TLS for every session and the access-control list of every router.

A secure run has one certificate authority and one key and certificate per process name, the name
being the certificate's common name (`vpm certs` makes them). Every link is `tls/` with mutual
authentication, so a process without a certificate signed by the run's CA cannot connect at all.
Every router also filters what each authenticated peer may do, with `default_permission: deny`:

- agent X may put only on `cmd/X` and `telemetry/X`, subscribe only to `obs/X`, and hold only the
  token `alive/X`; nothing but `obs/X` and tokens are sent to it;
- `coordinator` and `observer` may subscribe to everything and put nothing (the coordinator holds
  its own token);
- a host router (one per agent host) may do, for the agents behind it, what they may do, and ask
  for the run's spec: it is the host's infrastructure, and it checks its agents' certificates
  itself, with the agents' own rules;
- `world` is the world server's own router: what it does is not filtered where it runs, and a host
  router lets everything from it through. No one else may put on `obs/*` or `metrics`.

The rules are built here, once, from the names of the run's processes; ACL key expressions match
every run id (`vpm/*/...`), since a host router is opened before it learns the run's id.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from comms.keys import COORDINATOR, PREFIX, WORLD

OBSERVER = "observer"
CA_FILE = "ca.pem"
NAMES_FILE = "names.json"  # written by `vpm certs`: which name plays which role


@dataclass(frozen=True)
class Credentials:
    """Where a process finds the run's CA and its own key and certificate."""

    directory: Path
    name: str

    @property
    def ca(self) -> Path:
        return Path(self.directory) / CA_FILE

    @property
    def certificate(self) -> Path:
        return Path(self.directory) / f"{self.name}.pem"

    @property
    def key(self) -> Path:
        return Path(self.directory) / f"{self.name}.key"


def tls_endpoint(endpoint: str) -> str:
    """tcp/HOST:PORT -> tls/HOST:PORT (a tls/ endpoint is returned as it is)."""
    proto, sep, rest = endpoint.partition("/")
    return f"tls/{rest}" if sep and proto in ("tcp", "tls") else endpoint


def tls_config(creds: Credentials) -> dict:
    """`transport/link/tls` for a session that listens and/or connects with mutual TLS.

    Names are not checked against addresses (`verify_name_on_connect: false`): certificates are
    made before anyone knows which address a host will have, so trust rests on the run's CA and
    the common name, which the access-control list checks."""
    key, cert = str(creds.key), str(creds.certificate)
    return {
        "root_ca_certificate": str(creds.ca),
        "listen_private_key": key,
        "listen_certificate": cert,
        "connect_private_key": key,
        "connect_certificate": cert,
        "enable_mtls": True,
        "verify_name_on_connect": False,
        "close_link_on_expiration": True,
    }


# --- access control -----------------------------------------------------------------------------

_ANY_RUN = f"{PREFIX}/*"
_PUB = ["put", "delete"]
_LIVE_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]
# What a router may tell every peer: who subscribes or answers where (so that a peer sends its
# puts and queries at all), and who is alive. Names of keys only, never data.
_DECLARATIONS = ["declare_subscriber", "declare_queryable", "liveliness_token",
                 "declare_liveliness_subscriber"]  # fmt: skip


def _rule(rule_id: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def _agent_rules(prefix: str, agents: Iterable[str]) -> list[dict]:
    """What the agents may do, and be sent (`prefix` keeps rule ids unique per subject)."""
    agents = list(agents)
    cmd = [f"{_ANY_RUN}/cmd/{a}" for a in agents] + [f"{_ANY_RUN}/telemetry/{a}" for a in agents]
    obs = [f"{_ANY_RUN}/obs/{a}" for a in agents]
    alive_own = [f"{_ANY_RUN}/alive/{a}" for a in agents]
    ack = [f"{_ANY_RUN}/ack"]
    return [
        _rule(f"{prefix}-put", "ingress", _PUB, cmd),
        _rule(f"{prefix}-sub", "ingress", ["declare_subscriber"], obs + ack),
        _rule(f"{prefix}-token", "ingress", ["liveliness_token"], alive_own),
        _rule(f"{prefix}-watch", "ingress", _LIVE_WATCH, [f"{_ANY_RUN}/alive/*"]),
        _rule(f"{prefix}-obs-out", "egress", _PUB, obs + ack),
        _rule(f"{prefix}-decl-out", "egress", _DECLARATIONS, [f"{PREFIX}/**"]),
        _rule(f"{prefix}-live-out", "egress", ["reply"], [f"{_ANY_RUN}/alive/*"]),
    ]


def _reader_rules(prefix: str, own_token: str | None) -> list[dict]:
    rules = [
        _rule(f"{prefix}-sub", "ingress", ["declare_subscriber"], [f"{PREFIX}/**"]),
        _rule(f"{prefix}-watch", "ingress", _LIVE_WATCH, [f"{_ANY_RUN}/alive/*"]),
        _rule(f"{prefix}-out", "egress", [*_PUB, *_DECLARATIONS, "reply"], [f"{PREFIX}/**"]),
    ]
    if own_token:  # the coordinator: it also says how far it has recorded
        rules.append(_rule(f"{prefix}-ack", "ingress", _PUB, [f"{_ANY_RUN}/ack"]))
        rules.append(
            _rule(
                f"{prefix}-token",
                "ingress",
                ["liveliness_token"],
                [f"{_ANY_RUN}/alive/{own_token}"],
            )
        )
    return rules


def _host_rules(prefix: str, agents: Iterable[str]) -> list[dict]:
    spec = [f"{_ANY_RUN}/spec"]
    return _agent_rules(prefix, agents) + [
        _rule(f"{prefix}-gave-up", "ingress", _PUB, [f"{_ANY_RUN}/gaveup"]),
        _rule(f"{prefix}-ask", "ingress", ["query"], spec),
        _rule(f"{prefix}-answer", "egress", ["reply"], spec),
    ]


def _trusted_rules(prefix: str) -> list[dict]:
    every = [*_PUB, "declare_subscriber", "query", "reply", "declare_queryable",
             "liveliness_token", *_LIVE_WATCH]  # fmt: skip
    return [
        _rule(f"{prefix}-{flow}", flow, every, [f"{PREFIX}/**"]) for flow in ("ingress", "egress")
    ]


def access_control(
    agents: Sequence[str], hosts: Sequence[str] = (), world_peer: bool = False
) -> dict:
    """The `access_control` config of a router whose peers are `agents` (each its own subject),
    the coordinator, the observer and the host routers `hosts` (the world's router), or, with
    `world_peer`, the world's router above it (a host's router)."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def subject(name: str, its_rules: list[dict]) -> None:
        rules.extend(its_rules)
        subjects.append({"id": f"s-{name}", "cert_common_names": [name]})
        policies.append({"rules": [r["id"] for r in its_rules], "subjects": [f"s-{name}"]})

    for agent in agents:
        subject(agent, _agent_rules(f"a-{agent}", [agent]))
    subject(COORDINATOR, _reader_rules("coord", COORDINATOR))
    subject(OBSERVER, _reader_rules("obs", None))
    for host in hosts:
        subject(host, _host_rules(f"h-{host}", agents))
    if world_peer:
        subject(WORLD, _trusted_rules("world"))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
