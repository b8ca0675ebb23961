"""Secure runs: certificates, refusals before anything starts, and strangers who change nothing."""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization

from comms.messages import Command, Observation, decode, encode
from comms.secure import Credentials, access_control, tls_endpoint
from comms.session import free_port, loopback_endpoint, open_client
from deploy.runtime.certs import CertError, check_credentials, default_names, make_certs
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

AGENTS = ["ugv-0", "ugv-1", "ugv-2", "ugv-3", "ugv-4", "uav"]


def _env(**extra: str) -> dict:
    return {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1", **extra}


def _vpm(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sec") / "certs"
    make_certs(d, default_names(AGENTS, 2))
    return d


def test_certs_files_modes_and_names(certs, tmp_path):
    names = json.loads((certs / "names.json").read_text())
    assert names == {"world": ["world"], "readers": ["coordinator", "observer"],
                     "agents": AGENTS, "hosts": ["h1", "h2"]}  # fmt: skip
    for name in ["world", "coordinator", "observer", *AGENTS, "h1", "h2"]:
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={name}"
        assert stat.S_IMODE((certs / f"{name}.key").stat().st_mode) == 0o600
        check_credentials(Credentials(certs, name))
    assert stat.S_IMODE((certs / "ca.key").stat().st_mode) == 0o600
    done = _vpm("certs", str(certs))  # never overwritten
    assert done.returncode == 2 and "never overwritten" in done.stderr
    done = _vpm("certs", str(tmp_path / "c"), "--hosts", "1", "--names", "dashboard")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "c" / "dashboard.pem").is_file() and (tmp_path / "c" / "h1.key").is_file()


def _expired_copy(certs: Path, to: Path, name: str) -> None:
    """A certificate for `name` signed by the run's CA that expired yesterday."""
    shutil.copytree(certs, to)
    ca_key = serialization.load_pem_private_key((certs / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    old = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(old.subject)
        .issuer_name(ca.subject)
        .public_key(old.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=10))
        .not_valid_after(now - dt.timedelta(days=1))
        .sign(ca_key, hashes.SHA256())
    )
    (to / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def test_bad_credentials_name_the_file(certs, tmp_path):
    other = tmp_path / "other"
    make_certs(other, default_names(["ugv-0"], 0))
    cases = []
    missing = tmp_path / "missing"
    shutil.copytree(certs, missing)
    (missing / "ugv-0.pem").unlink()
    cases.append((Credentials(missing, "ugv-0"), "ugv-0.pem: no such certificate"))
    swapped = tmp_path / "swapped"
    shutil.copytree(certs, swapped)
    shutil.copy(certs / "ugv-1.key", swapped / "ugv-0.key")
    cases.append((Credentials(swapped, "ugv-0"), "ugv-0.key: does not match"))
    foreign = tmp_path / "foreign"
    shutil.copytree(certs, foreign)
    shutil.copy(other / "ugv-0.pem", foreign / "ugv-0.pem")
    cases.append((Credentials(foreign, "ugv-0"), "ugv-0.pem: not signed by the run's CA"))
    renamed = tmp_path / "renamed"
    shutil.copytree(certs, renamed)
    shutil.copy(certs / "ugv-1.pem", renamed / "ugv-0.pem")
    cases.append((Credentials(renamed, "ugv-0"), "common name 'ugv-1', expected 'ugv-0'"))
    _expired_copy(certs, tmp_path / "expired", "ugv-0")
    cases.append((Credentials(tmp_path / "expired", "ugv-0"), "ugv-0.pem: not valid now"))
    for creds, message in cases:
        with pytest.raises(CertError, match=message):
            check_credentials(creds)
    # The command line: exit 2, one line naming the file, nothing started.
    out = tmp_path / "run"
    done = _vpm("run", "--ticks", "5", "--secure", str(swapped), "--out", str(out))
    assert done.returncode == 2, done.stderr
    assert "ugv-0.key" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not out.exists()
    team = _vpm("run", "--ticks", "5", "--secure", str(other), "--out", str(out))
    assert team.returncode == 2 and "names.json: made for agents ugv-0" in team.stderr


def test_listening_beyond_loopback_needs_secure(tmp_path):
    # Refused before any socket is opened: nothing is sent anywhere.
    for command in (["run"], ["world", "paper-ugv"]):
        done = _vpm(*command, "--listen", "tcp/0.0.0.0:7447", "--out", str(tmp_path / "x"))
        assert done.returncode == 2, done.stderr
        line = done.stderr.strip()
        assert "--secure" in line and "--insecure" in line and len(line.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_acl_is_built_from_the_names():
    acl = access_control(["ugv-0", "uav"], ["h1"])
    assert acl["default_permission"] == "deny" and acl["enabled"]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"s-ugv-0": ["ugv-0"], "s-uav": ["uav"], "s-coordinator": ["coordinator"],
                        "s-observer": ["observer"], "s-h1": ["h1"]}  # fmt: skip
    rules = {r["id"]: r for r in acl["rules"]}
    put = rules["a-ugv-0-put"]
    assert put["flows"] == ["ingress"]
    assert put["key_exprs"] == ["vpm/*/cmd/ugv-0", "vpm/*/telemetry/ugv-0"]
    assert rules["a-ugv-0-sub"]["key_exprs"] == ["vpm/*/obs/ugv-0", "vpm/*/ack"]
    assert rules["a-ugv-0-token"]["key_exprs"] == ["vpm/*/alive/ugv-0"]
    for reader in ("coord", "obs"):  # readers put nothing but the coordinator's acks
        ingress = [
            r for r in acl["rules"] if r["id"].startswith(reader) and "ingress" in r["flows"]
        ]
        puts = [k for r in ingress if "put" in r["messages"] for k in r["key_exprs"]]
        assert puts == (["vpm/*/ack"] if reader == "coord" else [])
    world_puts = [
        k for r in acl["rules"] if "put" in r["messages"] and r["flows"] == ["ingress"]
        for k in r["key_exprs"] if "/obs/" in k or k.endswith("/metrics")
    ]  # fmt: skip
    assert world_puts == []  # no peer may put what only the world puts
    host = access_control(["ugv-0"], world_peer=True)
    assert [s["id"] for s in host["subjects"]][-1] == "s-world"


class Forger(threading.Thread):
    """Holds ugv-1's certificate and tries to command ugv-0 and feed it observations."""

    def __init__(self, endpoint: str, certs: Path, run: str) -> None:
        super().__init__(daemon=True)
        self.session = open_client(endpoint, 60_000, Credentials(certs, "ugv-1"))
        self.run_id = run
        self.stop = threading.Event()
        self.sent = 0
        self.ticks: set[int] = set()
        self.sub = self.session.declare_subscriber(
            f"vpm/{run}/obs/ugv-1", zenoh.handlers.FifoChannel(1024)
        )

    def run(self) -> None:
        while not self.stop.is_set():
            sample = self.sub.try_recv()
            if sample is None:
                time.sleep(0.002)
                continue
            obs = decode(sample.payload.to_bytes(), Observation)
            self.ticks.add(obs.tick)
            self.session.put(
                f"vpm/{self.run_id}/cmd/ugv-0", encode(Command("ugv-0", obs.tick, (1,)))
            )
            fake = Observation("ugv-0", obs.tick + 1, (0, 0))
            self.session.put(f"vpm/{self.run_id}/obs/ugv-0", encode(fake))
            self.sent += 2

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.sub.undeclare()
        self.session.close()


@pytest.mark.timeout(240)
def test_strangers_change_nothing_and_the_observer_only_watches(certs, tmp_path):
    endpoint = loopback_endpoint(free_port())
    out = tmp_path / "run"
    acl_log = "zenoh::net::routing::interceptor::access_control=trace"
    proc = subprocess.Popen(
        # Long enough to outlast the two refused connections below (up to 3 s each) by far.
        [sys.executable, "-m", "deploy.cli", "run", "--ticks", "250", "--rate", "25", "--secure"]
        + [str(certs), "--listen", endpoint, "--out", str(out), "--no-progress"],
        env=_env(RUST_LOG=acl_log),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    run = "paper-ugv-s0-distributed"
    try:
        # No certificate: no connection at all (the world's endpoint is tls/ only).
        with pytest.raises(zenoh.ZError):
            open_client(tls_endpoint(endpoint), 3000).close()
        with pytest.raises(zenoh.ZError):
            open_client(endpoint, 3000).close()  # nor plain TCP on the same port
        forger = Forger(endpoint, certs, run)
        forger.start()
        observer = open_client(endpoint, 60_000, Credentials(certs, "observer"))
        seen: set[str] = set()
        tap = observer.declare_subscriber(f"vpm/{run}/**", lambda s: seen.add(str(s.key_expr)))
        try:
            while proc.poll() is None and len(forger.ticks) < 30:
                time.sleep(0.1)
            for t in range(80):  # the observer's puts go nowhere
                observer.put(f"vpm/{run}/cmd/ugv-2", encode(Command("ugv-2", t, (2,))))
            output, _ = proc.communicate(timeout=180)
        finally:
            tap.undeclare()
            observer.close()
            forger.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output[-3000:]
    assert forger.sent > 40
    summary = json.loads((out / "summary.json").read_text())
    clean = run_inprocess(load_scenario("paper-ugv", ["ticks=250"]), None, False, record=False)
    assert summary["latency_per_tick"] == clean["latency_per_tick"]
    assert summary["messages"]["rejected_bad"] == 0  # the forgeries never reached anyone
    for agent in AGENTS:
        assert f"vpm/{run}/obs/{agent}" in seen and f"vpm/{run}/cmd/{agent}" in seen
    log = (out / "logs" / "world.log").read_text(errors="replace")
    # Zenoh logs every access decision at trace level: the denials are in the world's log.
    assert f"is unauthorized to Put (ingress) on vpm/{run}/cmd/ugv-0" in log
    assert f"is unauthorized to Put (ingress) on vpm/{run}/obs/ugv-0" in log
