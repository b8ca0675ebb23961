"""The supervisors: one OS process for the world server, one for the coordinator, one per agent.

The world host's supervisor runs the world server, the coordinator and the agents placed there
(`vpm run` places them all there); an agent host's supervisor runs only its agents.

Children are started with `python -m ...` (never forked with a Zenoh session open), each in its own
process group so that a terminal's Ctrl-C reaches only the supervisor, which then stops them all.
Agents and the world server are forked instead from the host's zygote (deploy/runtime/zygote.py),
which has imported their code and built the map's tables once; without it (VPM_ZYGOTE=0, or if
it fails or dies) they start plainly.
The world server starts first (its router is the run's endpoint); once it says it listens, the
coordinator and the agents connect to it. A crashed agent is restarted, with bounded retries and a
growing backoff, and rejoins at the current tick; DIR/processes.json always lists who runs now.
The world server and the coordinator are restarted the same way, each going on from what it left
on disk (its checkpoint; the sealed segments of the recording).

DIR/run.json says what was started (the run id, its instance, the endpoint, the settings), so a
run whose supervisor died with all its children can be resumed from DIR alone (`vpm run --resume`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agents.process import AGENT_OUTPUT, WORLD_LOST
from comms.secure import tls_endpoint
from comms.trace import TRACE_ENV
from deploy.output.segments import SEGMENTS_DIR
from deploy.runtime.child import (
    CHECKPOINTS_DIR,
    HEARTBEAT_ENV,
    INCOMPLETE,
    PROCESSES_FILE,
    READY_FILE,
    STATS_FILE,
    STOPPED,
    agent_names,
    cpu_state,
    log_tail,
    usable_cores,
    write_scenario,
)
from deploy.runtime.zygote import MODULES as ZYGOTE_MODULES
from deploy.runtime.zygote import Forked, Zygote, ZygoteError, zygote_enabled
from deploy.scenario.config import Scenario
from deploy.scenario.ground import build_map, start_positions

AGENT_MODULE = "deploy.runtime.agent_main"
ZYGOTE = "zygote"  # its name in processes.json and the summary

STOP_GRACE_S = 3.0  # SIGTERM, then SIGKILL after this long
# A child whose heartbeat (deploy.runtime.child) is older than this is hung or stopped (SIGSTOP, a
# deadlock): it is killed and restarted from its checkpoint. Generous, since a long numba kernel
# holds the GIL, and the heart beats from a Python thread.
HANG_S = 10.0
# How often each child's heart is looked at (a stat and a read of /proc): at 43 processes, every
# 50 ms turn was about 2% of a core for a verdict that takes HANG_S.
HEART_CHECK_S = 0.25
START_GRACE_S = 120.0  # the same before the first beat: imports on a loaded machine take time
COORDINATOR_FINISH_S = 600.0  # the recorder may lag the ticks; it has every report queued
RUN_FILE = "run.json"


class SupervisorError(RuntimeError):
    """The run could not be carried out; the message says which process and where its log is."""


@dataclass(frozen=True)
class SupervisorParams:
    deadline_s: float = 10.0
    rate_hz: float | None = None
    max_restarts: int = 3  # per agent
    backoff_s: float = 0.5  # doubled at each restart of the same agent
    start_timeout_s: float = 180.0
    progress: bool = True
    secure: Path | None = None  # the run's certificates: every session uses mutual TLS
    on_fault: str = "wait"  # the world's fault policy: "wait" (pause the clock) or "skip"
    live: str | None = None  # a viewer's gRPC URL the coordinator streams the recording to
    trace: Path | None = None  # each child writes its tick loop's timeline here (comms.trace)


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None
    exits: list[int] = field(default_factory=list)
    started_at: float = 0.0
    cpu: tuple[int, float] = (-1, 0.0)  # (CPU ticks of its process, when they last grew)
    heart_checked: float = 0.0  # when its heart was last looked at


def _failed(child: Child, what: str) -> SupervisorError:
    """An error naming the process, its exit code, the end of its log and where the log is."""
    rc = child.proc.returncode if child.proc is not None else None
    text = f"{what} (exit code {rc})"
    path = child.log_path
    if path is None:
        return SupervisorError(text + "; see its output above")
    tail = log_tail(path)
    if tail is not None:
        text += ": " + tail
    return SupervisorError(f"{text} (log: {path})")


def _stopped(child: Child, what: str) -> SupervisorError:
    """The error of a child that stopped the run for a reason a restart would not change (an
    agent whose output the wire refused, a world that cannot go on): the reason it logged last,
    which names who and the tick (as an in-process run's AgentOutputError does), else `what`."""
    if child.log_path is None:
        return SupervisorError(f"{what}; see its output above")
    tail = log_tail(child.log_path, 1) or what
    return SupervisorError(f"{tail.split(' ERROR ', 1)[-1]} (log: {child.log_path})")


class ProcessGroup:
    """Child processes started with `python -m`, each in its own process group, restarted with a
    growing backoff when an agent among them crashes; DIR/processes.json lists who runs now."""

    def __init__(self, out_dir: Path, params: SupervisorParams) -> None:
        self.out = Path(out_dir)
        self.params = params
        self.children: dict[str, Child] = {}
        self.logs = self.out / "logs"
        self.instance = ""  # this start of the run; agents' checkpoints carry it
        self.resumes = 0  # how many times the run was resumed (vpm run --resume)
        self.zygote: Zygote | None = None
        self._zygote_failed = False
        # Called with the error when the run is given up, before any child is stopped: an agent
        # host tells the world then, while its agents' tokens are still there (stopped first, a
        # world under `skip` could run to its end before it heard why they went).
        self.on_give_up: Callable[[SupervisorError], None] | None = None

    def numba_threads(self) -> int:
        """Threads for each child's numba `prange` loops: the host's cores shared among the
        processes it runs, at least one. Every child with a thread per core oversubscribed the
        cores many times over (results do not depend on the thread count)."""
        return max(1, usable_cores() // max(1, len(self.children)))

    def _heartbeat(self, child: Child) -> Path:
        return self.logs / f"{child.name}.heartbeat"

    def _env(self) -> dict[str, str]:
        """Every child's environment, but its heartbeat file."""
        env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0")
        # Eight processes import the same modules: let the first compile them for the others.
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env.setdefault("NUMBA_NUM_THREADS", str(self.numba_threads()))
        if self.params.trace is not None:
            env[TRACE_ENV] = str(self.params.trace)
        return env

    def _zygote_for(self, child: Child) -> Zygote | None:
        """The host's zygote (deploy/runtime/zygote.py), started for the first child it can
        fork (an agent, the world server); None: start the child plainly."""
        if child.argv[0] not in ZYGOTE_MODULES or not zygote_enabled():
            return None
        if self.zygote is None and not self._zygote_failed:
            scenario = Path(child.argv[child.argv.index("--scenario") + 1])
            self.zygote = Zygote(scenario, self.logs / "zygote.log", self._env())
            try:
                self.zygote.start(self.params.start_timeout_s)
            except ZygoteError as e:
                say(f"{e}; starting the agents without it")
                self._zygote_failed = True
        if self.zygote is not None and not self.zygote.alive:
            if not self._zygote_failed:
                say("the zygote is gone; starting the agents without it from now on")
            self._zygote_failed = True
        return None if self._zygote_failed else self.zygote

    def _spawn(self, child: Child) -> None:
        beat = self._heartbeat(child)
        beat.unlink(missing_ok=True)
        child.started_at = time.monotonic()
        zygote = self._zygote_for(child)
        if zygote is not None:
            try:
                child.proc = zygote.spawn(child.argv, {HEARTBEAT_ENV: str(beat)}, child.log_path)
                self._write_processes()
                return
            except ZygoteError as e:
                say(f"{e}; starting the agents without it")
                self._zygote_failed = True
        env = self._env()
        env[HEARTBEAT_ENV] = str(beat)
        out = open(child.log_path, "ab") if child.log_path else None  # noqa: SIM115
        try:
            child.proc = subprocess.Popen(
                [sys.executable, "-m", *child.argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT if out else None,
                env=env,
                start_new_session=True,
            )
        finally:
            if out:
                out.close()
        self._write_processes()

    def _write_processes(self) -> None:
        rows = [{"name": "supervisor", "pid": os.getpid(), "restarts": 0}]
        if self.zygote is not None and self.zygote.proc is not None:
            rows.append({"name": ZYGOTE, "pid": self.zygote.proc.pid, "restarts": 0})
        rows += [
            {"name": c.name, "pid": c.proc.pid, "restarts": c.restarts}
            for c in self.children.values()
            if c.proc is not None
        ]
        self._write_json(PROCESSES_FILE, rows)

    def _write_json(self, name: str, data: object) -> None:
        """DIR/`name` written whole or not at all (readers may look at any moment)."""
        tmp = self.out / (name + ".tmp")
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        tmp.replace(self.out / name)

    def _stop_all(self) -> None:
        """SIGTERM every child's group, then SIGKILL whatever is left after the grace time."""
        live = [c.proc for c in self.children.values() if c.proc and c.proc.poll() is None]
        for proc in live:
            _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in live:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait()

    def _common(self, scenario: Path, endpoint: str, run_id: str) -> list[str]:
        """The arguments every child of this supervisor takes (deploy.runtime.child)."""
        common = ["--scenario", str(scenario), "--endpoint", endpoint, "--run", run_id]
        common += ["--instance", self.instance]
        if self.params.secure is not None:
            common += ["--secure", str(self.params.secure)]
        return common

    def _agent_child(self, common: list[str], name: str) -> Child:
        argv = [AGENT_MODULE, *common, "--name", name]
        argv += ["--checkpoints", str(self.out / CHECKPOINTS_DIR)]
        return Child(name, argv, self.logs / f"{name}.log")

    def _supervised(self, body) -> None:
        """Run `body()` with SIGTERM turned into KeyboardInterrupt; always stop every child."""
        previous = {s: signal.getsignal(s) for s in (signal.SIGTERM,)}
        in_main = _in_main_thread()
        if in_main:
            signal.signal(signal.SIGTERM, _interrupt)
        try:
            body()
        except SupervisorError as e:
            if self.on_give_up is not None:
                self.on_give_up(e)
            raise
        finally:
            self._stop_all()
            if self.zygote is not None:
                self.zygote.close()
            if in_main:
                for s, handler in previous.items():
                    signal.signal(s, handler)

    def _tend(self, child: Child) -> None:
        """Restart a crashed agent after its backoff; fail the run after max_restarts restarts."""
        now = time.monotonic()
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restart_at = None
                child.restarts += 1
                say(f"restarting {child.name} ({child.restarts}/{self.params.max_restarts})")
                self._spawn(child)
            return
        rc = child.proc.poll()
        if rc is None:
            if now - child.heart_checked >= HEART_CHECK_S:
                child.heart_checked = now
                self._check_heart(child, now)
            return
        if rc == 0:
            return
        if rc == WORLD_LOST:  # a restart would only wait again
            raise _failed(child, f"{child.name} lost the world before the run ended")
        if rc == AGENT_OUTPUT:  # a restart would step the same way again
            raise _stopped(child, f"{child.name}'s output cannot go on the wire")
        if rc == STOPPED:  # the world: a restart would wait for the same processes again
            raise _stopped(child, f"{child.name} stopped the run")
        child.exits.append(rc)
        if child.restarts >= self.params.max_restarts:  # a run without it would mean nothing
            raise _failed(child, f"{child.name} kept failing ({child.restarts} restarts)")
        child.restart_at = now + self.params.backoff_s * 2**child.restarts
        say(f"{child.name} exited with code {rc} (log: {child.log_path})")

    def _check_heart(self, child: Child, now: float) -> None:
        """Kill a child that stopped beating and is not working either (its restart then follows
        as for a crash). A process that holds the GIL in a long kernel, on a machine with many
        more processes than cores, may not beat for longer than HANG_S: its CPU time still grows.
        A stopped one (SIGSTOP) or a deadlocked one uses none."""
        try:
            age, limit = time.time() - self._heartbeat(child).stat().st_mtime, HANG_S
        except FileNotFoundError:  # not beating yet: still importing, on a busy machine maybe
            age, limit = now - child.started_at, START_GRACE_S
        state, ticks = cpu_state(child.proc.pid)
        if ticks is not None and ticks != child.cpu[0]:
            child.cpu = (ticks, now)
        idle = now - child.cpu[1] if ticks is not None else age
        if age > limit and (state == "T" or idle > limit):
            say(f"{child.name} has not moved for {age:.0f} s (stopped or hung): killing it")
            _signal_group(child.proc, signal.SIGKILL)
            child.proc.wait()

    def _prepare_out(self, stale: tuple[str, ...]) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(exist_ok=True)
        for name in stale:
            (self.out / name).unlink(missing_ok=True)


class Supervisor(ProcessGroup):
    """The world host's supervisor (`vpm world`, and `vpm run`, which is the same with every
    agent local): the world server, the coordinator, and the agents placed on this host."""

    def __init__(self, sc: Scenario, out_dir: Path, endpoint: str, run_id: str,
                 params: SupervisorParams = SupervisorParams(),
                 local_agents: Sequence[str] | None = None) -> None:  # fmt: skip
        super().__init__(out_dir, params)
        self.sc = sc
        self.endpoint = endpoint
        self.run_id = run_id
        names = agent_names(sc)
        self.local_agents = list(names if local_agents is None else local_agents)
        unknown = sorted(set(self.local_agents) - set(names))
        if unknown:
            raise SupervisorError(
                f"no agent {', '.join(unknown)} in scenario {sc.name} (it has {', '.join(names)})"
            )

    def run(self, resume: dict | None = None) -> dict:
        """Carry out the run; returns summary.json's content. Raises SupervisorError.

        `resume` is the run.json of a run that stopped before its end: every process goes on from
        what it left in DIR (checkpoints, report log, sealed segments) instead of starting anew."""
        t0 = time.time()
        self._prepare_out((READY_FILE, STATS_FILE, "summary.json"))
        if resume is None:
            self.instance = uuid.uuid4().hex
            shutil.rmtree(self.out / CHECKPOINTS_DIR, ignore_errors=True)  # a fresh run
            shutil.rmtree(self.out / SEGMENTS_DIR, ignore_errors=True)
        else:
            self.instance = resume["instance"]
        self.resumes = 0 if resume is None else resume.get("resumes", 0) + 1
        self._write_run_file()
        scenario = write_scenario(self.sc, self.out)
        start_positions(self.sc, build_map(self.sc))  # a bad map or start fails here, at once
        p = self.params
        world_args = ["--out", str(self.out), "--deadline", str(p.deadline_s)]
        world_args += ["--start-timeout", str(p.start_timeout_s), "--on-fault", p.on_fault]
        if p.rate_hz:
            world_args += ["--rate", str(p.rate_hz)]
        common = self._common(scenario, self.endpoint, self.run_id)
        self.children["world"] = Child(
            "world", ["deploy.runtime.world_main", *common, *world_args], self.logs / "world.log"
        )
        coord_args = ["--out", str(self.out), "--t0", repr(t0)]
        if not p.progress:
            coord_args.append("--no-progress")
        if p.live:
            coord_args += ["--live", p.live]
        # With a progress bar the coordinator's bar is on this terminal, with its warnings; what
        # it logs goes to its log either way.
        coord_log = None if p.progress else self.logs / "coordinator.log"
        if p.progress:
            coord_args += ["--log", str(self.logs / "coordinator.log")]
        self.children["coordinator"] = Child(
            "coordinator", ["deploy.runtime.coordinator", *common, *coord_args], coord_log
        )
        for name in self.local_agents:
            self.children[name] = self._agent_child(common, name)
        self._supervised(lambda: (self._start(), self._watch()))
        return self._finish(t0)

    def _write_run_file(self) -> None:
        params = dataclasses.asdict(self.params)
        for path in ("secure", "trace"):
            value = getattr(self.params, path)
            params[path] = None if value is None else str(value)
        record = {
            "run": self.run_id,
            "instance": self.instance,
            "endpoint": self.endpoint,
            "local_agents": self.local_agents,
            "params": params,
            "resumes": self.resumes,
        }
        self._write_json(RUN_FILE, record)

    def _start(self) -> None:
        """Start everyone at once (clients keep trying to connect while the world comes up), then
        wait for the world to say it listens."""
        # The coordinator first: its imports go on while the zygote prepares the world's.
        for child in sorted(self.children.values(), key=lambda c: c.name != "coordinator"):
            self._spawn(child)
        world = self.children["world"]
        deadline = time.monotonic() + self.params.start_timeout_s
        while not (self.out / READY_FILE).is_file():
            if world.proc.poll() is not None:
                raise _failed(world, "the world server could not start")
            if time.monotonic() > deadline:
                raise SupervisorError(
                    f"the world server did not start within {self.params.start_timeout_s:g} s "
                    f"(log: {world.log_path})"
                )
            time.sleep(0.02)
        remote = [n for n in agent_names(self.sc) if n not in self.local_agents]
        if remote:
            secure = self.params.secure
            shown = tls_endpoint(self.endpoint) if secure else self.endpoint
            how = f" --secure {secure} --name HOST" if secure else ""
            say(
                f"world of run {self.run_id} listens on {shown}; waiting for "
                f"{', '.join(remote)} to join (on each machine: vpm host --connect "
                f"{self.endpoint} --agents NAMES|all{how})"
            )

    def _watch(self) -> None:
        world, coord = self.children["world"], self.children["coordinator"]

        def done(child: Child) -> bool:
            return child.restart_at is None and child.proc.poll() == 0

        def tend_coordinator() -> None:
            if coord.restart_at is None and coord.proc.poll() == INCOMPLETE:
                raise _failed(coord, "the coordinator could not record every tick")
            self._tend(coord)  # a crashed one goes on from its sealed segments

        while not done(world):
            self._tend(world)  # a crashed world goes on from its checkpoint
            tend_coordinator()
            for name in self.local_agents:
                self._tend(self.children[name])
            _pause(world.proc, 0.05)
        deadline = time.monotonic() + COORDINATOR_FINISH_S
        while not done(coord):
            if time.monotonic() > deadline:
                raise SupervisorError(
                    f"the coordinator did not finish within {COORDINATOR_FINISH_S:g} s of the world"
                )
            tend_coordinator()
            _pause(coord.proc, 0.05)
        deadline = time.monotonic() + STOP_GRACE_S
        for child in self.children.values():
            if child.proc.poll() is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.proc.wait(max(0.0, deadline - time.monotonic()))

    def _finish(self, t0: float) -> dict:
        path = self.out / "summary.json"
        if not path.is_file():
            raise SupervisorError(f"the coordinator wrote no summary (log: {self.logs})")
        summary = json.loads(path.read_text())
        summary["processes"] = [{"name": "supervisor", "pid": os.getpid()}] + [
            {"name": c.name, "pid": c.proc.pid} for c in self.children.values()
        ]
        if self.zygote is not None and self.zygote.proc is not None:
            summary["processes"].append({"name": ZYGOTE, "pid": self.zygote.proc.pid})
            summary["zygote_prepare_s"] = self.zygote.prepare_s
        summary["restarts"] = sum(c.restarts for c in self.children.values())
        summary["resumes"] = self.resumes
        summary["restarts_by_agent"] = {
            c.name: c.restarts for c in self.children.values() if c.restarts
        }
        try:
            world = json.loads((self.out / STATS_FILE).read_text())
            summary["startup_s"] = round(world["first_tick_at"] - t0, 3)
            summary["rejoined"] = world["rejoined"]
            summary["late_commands"] = world["late"]
            summary["deadline_misses_by_agent"] = world["misses"]
            summary["hosts_gave_up"] = world.get("gave_up", [])
        except (OSError, ValueError, KeyError):
            pass
        summary["wall_s"] = round(time.time() - t0, 3)
        path.write_text(json.dumps(summary, indent=2) + "\n")
        return summary


class HostSupervisor(ProcessGroup):
    """An agent host's supervisor (`vpm host`): the agents placed on this machine, as clients of
    the host's own router at `endpoint`. Done when every agent has finished the run."""

    def __init__(self, sc: Scenario, out_dir: Path, endpoint: str, run_id: str,
                 agents: Sequence[str], params: SupervisorParams = SupervisorParams(),
                 instance: str = "") -> None:  # fmt: skip
        super().__init__(out_dir, params)
        self.sc = sc
        self.endpoint = endpoint
        self.run_id = run_id
        self.agents = list(agents)
        self.instance = instance  # the world's: a restarted host resumes its agents' checkpoints

    def run(self) -> dict:
        """Run the agents until each has seen the run end; returns what host.json records."""
        t0 = time.time()
        self._prepare_out(("host.json",))
        scenario = write_scenario(self.sc, self.out)
        common = self._common(scenario, self.endpoint, self.run_id)
        for name in self.agents:
            self.children[name] = self._agent_child(common, name)
        self._supervised(self._watch)
        record = {
            "run": self.run_id,
            "agents": self.agents,
            "processes": [{"name": "host", "pid": os.getpid()}]
            + [{"name": c.name, "pid": c.proc.pid} for c in self.children.values()],
            "restarts": sum(c.restarts for c in self.children.values()),
            "restarts_by_agent": {c.name: c.restarts for c in self.children.values() if c.restarts},
            "wall_s": round(time.time() - t0, 3),
        }
        (self.out / "host.json").write_text(json.dumps(record, indent=2) + "\n")
        return record

    def _watch(self) -> None:
        for child in self.children.values():
            self._spawn(child)
        while True:
            for child in self.children.values():
                self._tend(child)
            if all(c.proc.poll() == 0 and c.restart_at is None for c in self.children.values()):
                return
            time.sleep(0.05)


def _pause(proc: subprocess.Popen | Forked, seconds: float) -> None:
    """Sleep `seconds`, or less if `proc` ends meanwhile: the end of a run is noticed when it
    comes, not up to a poll later (twice, the world's end and then the coordinator's: about 0.05
    s of every run)."""
    if proc.poll() is not None:  # ended already (a crash the supervisor has yet to restart)
        time.sleep(seconds)
        return
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(seconds)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def say(text: str) -> None:
    print(f"vpm: {text}", file=sys.stderr, flush=True)
