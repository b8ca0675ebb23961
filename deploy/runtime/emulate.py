"""`vpm emulate`: one run across N emulated hosts on this machine, with faults on a schedule.

Each host `h0..h{N-1}` is a Linux network namespace with its own address on one bridge
(deploy/runtime/netns.py). Inside them the emulator runs exactly what a person would type on real
machines: `vpm world ... --listen tcp/<h0>:7447` on h0 (the world server and the coordinator), and
`vpm host --connect tcp/<h0>:7447 --agents ...` on every other host that has agents. A watcher
client in h0 reports the world's ticks through a pipe; the FaultRunner cuts links, heals them, kills
hosts and restarts them at the scheduled ticks, and the bytes each host's interface moves are
recorded per tick. An agent host comes back as `vpm host` again; the world's host h0 as
`vpm run --resume DIR`, the command that resumes a world host's run on a real machine, and a new
watcher. Whatever happens (normal end, Ctrl-C, SIGTERM, a child crashing), the network
object removes every namespace, link and process it made.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from comms.trace import HOST_ENV
from deploy.output.net import NetRecording, merge_into
from deploy.runtime.certs import default_names, make_certs
from deploy.runtime.child import agent_names, log_tail
from deploy.runtime.faults import Fault, FaultRunner, Operations, check_faults
from deploy.runtime.local import run_id
from deploy.runtime.netns import EmulatedNetwork, NetnsError, check_support, leftovers
from deploy.runtime.relay import Relay
from deploy.runtime.supervisor import say
from deploy.scenario.config import Scenario

WORLD_HOST = "h0"
WORLD_PORT = 7447
HOST_EXIT_S = 60.0  # how long hosts may take to notice the end of the run and exit
HOST_SETTLE_S = 2.0  # how long hosts may take to exit once the world has failed
# Under --on-fault wait the world's clock stops while a host is cut off or down, and under either
# policy while h0, where the clock is, is down; so a fault's end, counted in ticks, would never
# come: once the clock has stood still this long, it comes now.
STALL_S = 2.0
WATCH_READY_S = 120.0


class EmulationError(RuntimeError):
    """The emulation could not be carried out; the message says what and where to look."""


class PlacementError(ValueError):
    """A placement file that does not place every agent exactly once on an existing host."""


@dataclass(frozen=True)
class EmulateParams:
    hosts: int
    faults: tuple[Fault, ...] = ()
    placement: dict[str, list[str]] | None = None  # host -> agents; None: round-robin
    rate_hz: float | None = None
    deadline_s: float = 10.0
    progress: bool = True
    secure: Path | None = None  # certificates; made for this run's names if DIR does not exist
    on_fault: str = "wait"  # the world's policy; under "wait" a fault's end comes on a stall
    live: str | None = None  # a Rerun viewer's gRPC URL on this machine's loopback
    trace: bool = False  # the world and every host trace their processes (vpm ... --trace)


def _host_env(name: str) -> dict[str, str]:
    """An emulated host's processes' environment: named as the host in a trace (they share this
    machine's hostname)."""
    return {**os.environ, HOST_ENV: name}


def host_names(n: int) -> list[str]:
    return [f"h{i}" for i in range(n)]


def round_robin(agents: Sequence[str], hosts: Sequence[str]) -> dict[str, list[str]]:
    """Agents in order over the hosts after the world's (all on it if it is the only one)."""
    placement = {h: [] for h in hosts}
    targets = list(hosts[1:]) or [hosts[0]]
    for i, name in enumerate(agents):
        placement[targets[i % len(targets)]].append(name)
    return placement


def read_placement(path: Path, agents: Sequence[str], hosts: Sequence[str]) -> dict[str, list[str]]:
    """A TOML file `h1 = ["ugv-0", "ugv-1"]`...: every agent placed once, on a known host."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise PlacementError(f"{path}: cannot read the placement: {e}") from None
    placement = {h: [] for h in hosts}
    seen: dict[str, str] = {}
    for host, names in data.items():
        if host not in placement:
            raise PlacementError(f"{path}: {host}: no such host (the hosts are {', '.join(hosts)})")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise PlacementError(f"{path}: {host}: expected a list of agent names")
        for name in names:
            if name not in agents:
                raise PlacementError(
                    f"{path}: {host}: no agent {name!r} (the run has {', '.join(agents)})"
                )
            if name in seen:
                raise PlacementError(f"{path}: {name} is placed on both {seen[name]} and {host}")
            seen[name] = host
            placement[host].append(name)
    missing = [n for n in agents if n not in seen]
    if missing:
        raise PlacementError(f"{path}: {', '.join(missing)} placed on no host")
    return placement


def _vpm() -> list[str]:
    """How to call `vpm` in a child: this Python, so a venv's install is the one that runs."""
    return [sys.executable, "-m", "deploy.cli"]


@dataclass
class _Host:
    name: str
    agents: list[str]
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    killed: bool = False  # killed by a fault: its exit is expected
    exit_codes: list[int] = field(default_factory=list)


class Emulation:
    """One emulated run: the network, the processes on each host, the watcher and the faults."""

    def __init__(self, sc: Scenario, scenario_arg: str, overrides: Sequence[str], out: Path,
                 params: EmulateParams) -> None:  # fmt: skip
        self.sc = sc
        self.out = Path(out)
        self.params = params
        self.names = host_names(params.hosts)
        self.run_id = run_id(sc, "distributed")
        agents = agent_names(sc)
        self.placement = params.placement or round_robin(agents, self.names)
        self.net = EmulatedNetwork(params.hosts)
        self.endpoint = f"tcp/{self.net.host(WORLD_HOST).address}:{WORLD_PORT}"
        world = [*_vpm(), "world", scenario_arg, "--listen", self.endpoint, "--out", str(self.out)]
        for o in overrides:
            world += ["--set", o]
        if self.placement[WORLD_HOST]:
            world += ["--agents", ",".join(self.placement[WORLD_HOST])]
        if params.rate_hz:
            world += ["--rate", str(params.rate_hz)]
        world += ["--deadline", str(params.deadline_s), "--on-fault", params.on_fault]
        # The world listens on an emulated host's address: private to this machine, but not
        # loopback, so say so, or secure it.
        world += ["--secure", str(params.secure)] if params.secure else ["--insecure"]
        if not params.progress:
            world.append("--no-progress")
        if params.trace:
            world.append("--trace")
        self.world_argv = world
        self.hosts: dict[str, _Host] = {}
        for name in self.names[1:]:
            if self.placement[name]:
                argv = [*_vpm(), "host", "--connect", self.endpoint]
                argv += ["--agents", ",".join(self.placement[name])]
                argv += ["--out", str(self.out / "hosts" / name), "--no-progress"]
                if params.secure:
                    argv += ["--secure", str(params.secure), "--name", name]
                if params.trace:
                    argv.append("--trace")
                self.hosts[name] = _Host(
                    name, self.placement[name], argv, self.out / "hosts" / f"{name}.log"
                )
        self.world: subprocess.Popen | None = None
        self.world_down = False  # h0 killed by a fault, not yet resumed
        self.world_restarts = 0
        self.watcher: subprocess.Popen | None = None
        self.ticks_seen: queue.Queue[int] = queue.Queue()
        self.last_tick = 0
        self.faults = FaultRunner(
            params.faults, Operations(self.net.set_link, self._kill, self._start_host, say)
        )

    # --- processes ---------------------------------------------------------------------------

    def _start_host(self, name: str) -> None:
        if name == WORLD_HOST:
            self._resume_world()
            return
        host = self.hosts.get(name)
        if host is None:  # a host without agents runs nothing
            return
        host.killed = False
        with open(host.log, "ab") as log:
            host.proc = self.net.popen(
                name,
                host.argv,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=_host_env(name),
            )

    def _kill(self, name: str) -> int:
        host = self.hosts.get(name)
        if host is not None:
            host.killed = True
        if name == WORLD_HOST:
            self.world_down = True  # its exit is expected
        killed = self.net.kill_host(name)
        if host is not None and host.proc is not None:
            host.exit_codes.append(host.proc.wait())
        if name == WORLD_HOST:
            self.world.wait()
            self.watcher.wait()
        return killed

    def _resume_world(self) -> None:
        """Start h0's run again where its processes left it in the run folder (every agent host
        waits for the world meanwhile), then a watcher for its ticks."""
        argv = [*_vpm(), "run", "--resume", str(self.out)]
        if not self.params.progress:
            argv.append("--no-progress")
        self.world = self.net.popen(
            WORLD_HOST, argv, stdin=subprocess.DEVNULL, env=_host_env(WORLD_HOST)
        )
        self.world_restarts += 1
        self._start_watcher()
        self.world_down = False

    def _start_watcher(self) -> None:
        argv = [sys.executable, "-m", "deploy.runtime.watch", "--endpoint", self.endpoint]
        argv += ["--run", self.run_id, "--ticks", str(self.sc.ticks)]
        if self.params.secure:
            argv += ["--secure", str(self.params.secure)]
        self.watcher = self.net.popen(
            WORLD_HOST,
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=open(self.out / "logs" / "watch.log", "ab"),  # noqa: SIM115
            text=True,
        )
        ready = threading.Event()

        def read() -> None:
            for line in self.watcher.stdout:
                if line.strip() == "ready":
                    ready.set()
                elif line.startswith("tick "):
                    self.ticks_seen.put(int(line.split()[1]))

        threading.Thread(target=read, name="watch-reader", daemon=True).start()
        if not ready.wait(WATCH_READY_S):
            raise EmulationError(
                f"the tick watcher did not come up (log: {self.out / 'logs' / 'watch.log'})"
            )

    # --- the run -----------------------------------------------------------------------------

    def run(self) -> dict:
        t0 = time.time()
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        (self.out / "hosts").mkdir(exist_ok=True)
        (self.out / "summary.json").unlink(missing_ok=True)
        previous = signal.signal(signal.SIGTERM, _interrupt)
        relay = None
        if self.params.live:
            relay = Relay(self.net.preexec(WORLD_HOST), _viewer_address(self.params.live))
        try:
            with self.net:
                say(
                    f"emulate: {len(self.names)} hosts on a bridge ("
                    + ", ".join(f"{h.name} {h.address}" for h in self.net.hosts)
                    + f"); world on {WORLD_HOST} at {self.endpoint}"
                )
                for name, agents in self.placement.items():
                    if agents:
                        say(f"emulate: {name} runs {', '.join(agents)}")
                world_argv = self.world_argv
                if relay is not None:  # the viewer here, through h0's loopback
                    world_argv = [
                        *world_argv,
                        "--viewer",
                        _relayed(self.params.live, relay.start()),
                    ]
                self.world = self.net.popen(
                    WORLD_HOST, world_argv, stdin=subprocess.DEVNULL, env=_host_env(WORLD_HOST)
                )
                self._start_watcher()
                for name in self.hosts:
                    self._start_host(name)
                recording = NetRecording(
                    self.out / "net.rrd", self.run_id, self.names, self.sc.latency.l_max
                )
                try:
                    self._follow(recording)
                finally:
                    recording.close()
                hosts = self._wait_hosts()
                traffic = {h.name: self.net.counters(h.name) for h in self.net.hosts}
                addresses = {h.name: h.address for h in self.net.hosts}
        finally:
            if relay is not None:
                relay.close()
            signal.signal(signal.SIGTERM, previous)
        return self._finish(t0, hosts, traffic, addresses)

    def _follow(self, recording: NetRecording) -> None:
        """Until the world exits: take each tick it reports, record traffic, carry out faults."""
        moved = time.monotonic()
        while True:
            try:
                tick = self.ticks_seen.get(timeout=0.05)
            except queue.Empty:
                tick = None
            if tick is not None and tick <= self.last_tick:
                tick = None  # a resumed world sends again what the coordinator had not acked
            if tick is not None:
                self.last_tick, moved = tick, time.monotonic()
                for h in self.net.hosts:
                    recording.log(tick, h.name, *self.net.counters(h.name))
                self.faults.on_tick(tick)
            elif (
                (self.params.on_fault == "wait" or self.world_down)
                and self.faults.ends_pending()
                and time.monotonic() - moved > STALL_S
            ):
                self.faults.end_next(self.last_tick)  # the clock waits for this fault to end
                moved = time.monotonic()
            if self.params.on_fault == "wait":
                self._check_hosts()
            if self.world_down:
                continue
            rc = self.world.poll()
            if rc is not None and self.ticks_seen.empty():
                self.faults.finish(self.last_tick)
                if rc != 0:
                    # A host that gave up told the world, and exits just after: its reason first.
                    self._wait_hosts(HOST_SETTLE_S)
                    self._check_hosts()
                    raise EmulationError(
                        f"the world on {WORLD_HOST} failed (exit code {rc}; logs: "
                        f"{self.out / 'logs'})"
                    )
                return

    def _check_hosts(self) -> None:
        """Stop the run when an agent host has given up (one of its agents kept failing, or sent
        what the wire refuses) without a fault having killed it: under `wait` the world would
        wait for its agents, 120 s a tick, to the end. The host's last line says why."""
        for host in self.hosts.values():
            rc = host.proc.poll() if host.proc is not None and not host.killed else None
            if rc is not None and rc != 0:
                last = log_tail(host.log, 1) or ""  # `vpm host` ends a failure with its reason
                why = last.removeprefix("vpm: error: ") if last.startswith("vpm: error: ") else ""
                raise EmulationError(
                    f"host {host.name} gave up at tick {self.last_tick} (exit code {rc})"
                    + (f": {why}" if why else "")
                    + f" (host log: {host.log})"
                )

    def _wait_hosts(self, timeout_s: float = HOST_EXIT_S) -> dict[str, int | None]:
        """Each agent host's exit code once it has seen the end, within `timeout_s` (None: still
        running, stopped)."""
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for host in self.hosts.values():
            if host.proc is None:
                codes[host.name] = None
                continue
            try:
                codes[host.name] = host.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                codes[host.name] = None
        return codes

    def _finish(self, t0: float, codes: dict, traffic: dict, addresses: dict) -> dict:
        path = self.out / "summary.json"
        if not path.is_file():
            raise EmulationError(f"the world wrote no summary (logs: {self.out / 'logs'})")
        summary = json.loads(path.read_text())
        summary["mode"] = "emulated"
        summary["hosts"] = []
        for name in self.names:
            processes = ["world", "coordinator"] if name == WORLD_HOST else []
            if name in self.hosts:
                processes.append("host")
            processes += self.placement[name]
            sent, received = traffic[name]
            entry = {
                "name": name,
                "address": addresses[name],
                "processes": processes,
                "bytes_sent": sent,
                "bytes_received": received,
            }
            if name in self.hosts:
                entry["exit_code"] = codes[name]
                entry["command"] = self.hosts[name].argv[len(_vpm()) :]
                record = self.out / "hosts" / name / "host.json"
                if record.is_file():
                    entry["restarts"] = json.loads(record.read_text()).get("restarts", 0)
            elif name == WORLD_HOST:
                entry["command"] = self.world_argv[len(_vpm()) :]
            if name == WORLD_HOST and self.world_restarts:
                entry["restarts"] = self.world_restarts  # each as vpm run --resume DIR
            summary["hosts"].append(entry)
        summary["faults"] = self.faults.done
        summary["wall_s"] = round(time.time() - t0, 3)
        problem = merge_into(self.out / "run.rrd", self.out / "net.rrd")
        if problem:
            say(f"emulate: network traffic stays in {self.out / 'net.rrd'}: {problem}")
        path.write_text(json.dumps(summary, indent=2) + "\n")
        failed = [n for n, rc in codes.items() if rc not in (0,) and not self.hosts[n].killed]
        if failed:
            raise EmulationError(
                "the run completed, but host "
                + ", ".join(f"{n} (exit code {codes[n]}, log {self.hosts[n].log})" for n in failed)
                + f" did not finish cleanly; summary in {path}"
            )
        return summary


def emulate(sc: Scenario, scenario_arg: str, overrides: Sequence[str], out: Path,
            params: EmulateParams) -> dict:  # fmt: skip
    """Carry out one emulated run; returns its summary. Raises NetnsError (this machine cannot
    emulate), PlacementError, FaultError or EmulationError."""
    check_support()
    check_faults(params.faults, host_names(params.hosts), sc.ticks)
    if params.secure is not None and not Path(params.secure).exists():
        made = make_certs(params.secure, default_names(agent_names(sc), params.hosts - 1))
        say(f"emulate: made {len(made)} certificates in {params.secure}")
    stale = leftovers()
    if stale:
        say(
            f"emulate: an earlier emulation left {len(stale)} things behind (vpm emulate --cleanup)"
        )
    return Emulation(sc, scenario_arg, overrides, out, params).run()


def _viewer_address(url: str) -> tuple[str, int]:
    """(host, port) of a viewer's gRPC URL (rerun+http://127.0.0.1:9876/proxy), which must be on
    this machine's loopback: the emulated hosts reach nothing else."""
    parts = urlsplit(url.removeprefix("rerun+"))
    if parts.hostname not in ("127.0.0.1", "localhost") or parts.port is None:
        raise EmulationError(
            f"--connect {url}: under vpm emulate the viewer must be on this machine's loopback, "
            "e.g. rerun+http://127.0.0.1:9876/proxy (the emulated hosts reach nothing else)"
        )
    return "127.0.0.1", parts.port


def _relayed(url: str, port: int) -> str:
    """The viewer's URL as h0 sees it: the same path, on the relay's port in h0's loopback."""
    parts = urlsplit(url.removeprefix("rerun+"))
    return "rerun+" + urlunsplit(parts._replace(netloc=f"127.0.0.1:{port}"))


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


__all__ = ["EmulateParams", "EmulationError", "NetnsError", "PlacementError", "emulate"]
