"""A zygote per host: one process that imports the agents' and the world's code, builds the team
(map, visibility table, planner map) and loads their kernels once, then forks each agent process
(and, on the world's host, the world server) from itself.

Started plainly, each of a host's N agent processes spent about 2 s of CPU on the same work before
its first tick (imports 0.7 s, the 250x250 map's tables 1.1 s, kernels from numba's cache 0.25 s),
so start-up grew as N x that over the host's cores: 34-48 s for 43 processes on 2 cores. A fork
of the zygote starts with all of it done, sharing the tables' pages until it writes them.

The zygote never opens a Zenoh session (each child opens its own after the fork) and runs numba's
`workqueue` threading layer, which survives a fork where GNU OpenMP does not. It is one thread, so
a fork never copies a lock another thread holds. The supervisor talks to it in JSON lines: it
writes `{"module": M, "argv": [...], "env": {...}, "log": PATH}` on the zygote's stdin, and reads `{"ready":
...}` once, then `{"pid": N}` for each request and `{"exit": N, "rc": RC}` when a child ends (RC
as `subprocess` gives it: negative for a signal). The zygote exits when its stdin closes or its
parent dies; its children, which watch their parent, follow it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

from deploy.runtime.child import cpu_state, exit_now, log_tail, run_main

ZYGOTE_ENV = "VPM_ZYGOTE"  # "0": start every process plainly, without a zygote
READY_TIMEOUT_S = 180.0
POLL_S = 0.5


# --- The zygote process --------------------------------------------------------------------------


# The process mains a zygote forks: each has main(argv, team=...).
MODULES = ("deploy.runtime.agent_main", "deploy.runtime.world_main")


def _prepare(scenario: Path):
    """Import the children's code, build the team, and run one UGV step and one world tick (which
    loads the planner's and the world's kernels and builds the shared planner map); returns the
    team. The UAV's filter kernels load in its own process: its policy may need torch, which is
    best not imported here."""
    from deploy.runtime import agent_main, world_main  # noqa: F401  (what every child imports)
    from deploy.runtime.child import read_scenario
    from deploy.scenario.team import build_team, make_agent, make_lockstep

    team = build_team(read_scenario(scenario))
    lock = make_lockstep(team)
    commands = {}
    if team.ugv_names:
        name = team.ugv_names[0]
        agent = make_agent(team, name)
        commands[name] = agent.step(lock.observation(name))
        if hasattr(agent, "load_kernels"):  # the VPM planner: what its later steps need
            agent.load_kernels()
    lock.advance(commands)
    return team


def _own_numba_lock() -> None:
    """Give this forked child a numba start-up lock of its own. numba makes a multiprocessing
    lock (a semaphore) the first time its threading layer is asked for, and takes it on every
    `numba.get_num_threads()` from Python, as the planner does once a round. Made in the zygote,
    it was one semaphore for every agent of the host: at a 40-UGV round start their planners
    waited for it 8 ms a call, and an agent killed while holding it would have hung every other
    at its next round. Cleared here, numba makes a new one in this process when next asked."""
    from numba.np.ufunc import parallel

    if getattr(parallel, "_backend_init_process_lock", None) is not None:
        parallel._backend_init_process_lock = None


def _child(request: dict, team, fds: tuple[int, ...]) -> int:
    """In the forked child: become the agent process the request describes; returns its exit code."""
    os.setsid()
    _own_numba_lock()
    signal.set_wakeup_fd(-1)
    for fd in fds:
        os.close(fd)
    for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_DFL)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    if request.get("log"):
        out = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(out, 1)
        os.dup2(out, 2)
        os.close(out)
    os.environ.update(request.get("env", {}))
    module = importlib.import_module(request["module"])
    try:
        return run_main(module.main, module.__name__.rsplit(".", 1)[-1], request["argv"], team=team)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
        return 1


def serve(scenario: Path) -> int:
    """The zygote's loop: prepare, say ready, then fork on request and report exits."""
    replies = os.dup(1)  # the supervisor's pipe; fd 1 itself goes to the zygote's log
    os.dup2(2, 1)
    parent = os.getppid()
    t0 = time.perf_counter()
    team = _prepare(scenario)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda signum, frame: None)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))

    def reply(message: dict) -> None:
        os.write(replies, (json.dumps(message) + "\n").encode())

    reply({"ready": True, "prepare_s": round(time.perf_counter() - t0, 3)})
    pending = b""
    stdin = sys.stdin.fileno()
    while os.getppid() == parent:
        readable, _, _ = select.select([stdin, wake_r], [], [], POLL_S)
        if wake_r in readable:
            with contextlib.suppress(BlockingIOError):
                os.read(wake_r, 4096)
        _reap(reply)
        if stdin not in readable:
            continue
        data = os.read(stdin, 65536)
        if not data:
            return 0
        pending += data
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            request = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                rc = 1
                try:
                    rc = _child(request, team, (replies, wake_r, wake_w))
                finally:
                    with contextlib.suppress(Exception):
                        sys.stdout.flush()
                        sys.stderr.flush()
                    os._exit(rc)
            reply({"pid": pid})
    return 0


def _reap(reply) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        reply({"exit": pid, "rc": os.waitstatus_to_exitcode(status)})


def zygote_enabled() -> bool:
    return os.environ.get(ZYGOTE_ENV, "1") != "0"


# --- The supervisor's side -----------------------------------------------------------------------


def _running(pid: int) -> bool:
    """`pid` is a process that has not ended (a zombie has: no one may be there to reap it)."""
    return cpu_state(pid)[0] not in (None, "Z")


class ZygoteError(RuntimeError):
    """The zygote could not start; the message ends with its log."""


class Forked:
    """A child forked by the zygote, with what the supervisor uses of `subprocess.Popen`."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._done = threading.Event()

    def _exited(self, rc: int) -> None:
        self.returncode = rc
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
        return self.returncode


class Zygote:
    """The supervisor's handle on its host's zygote: start it, fork children from it, stop it.

    A child whose zygote died is reported ended once its process is gone (its own guard stops it
    when its parent goes), with the exit code of a kill."""

    def __init__(self, scenario: Path, log_path: Path, env: dict[str, str]) -> None:
        self.scenario = Path(scenario)
        self.log_path = Path(log_path)
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.prepare_s: float | None = None
        self._children: dict[int, Forked] = {}
        self._replies: list[dict] = []
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None and self._reader.is_alive()

    def start(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        env = dict(self.env)
        env.setdefault("NUMBA_THREADING_LAYER", "workqueue")  # fork-safe (module docstring)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "deploy.runtime.zygote", "--scenario", str(self.scenario)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                env=env,
                start_new_session=True,
            )
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()
        ready = self._next_reply("ready", timeout_s)
        self.prepare_s = ready["prepare_s"]

    def spawn(self, argv: list[str], env: dict[str, str], log_path: Path | None) -> Forked:
        """Fork `python -m argv` (a command line of one of MODULES) from the zygote."""
        module, *args = argv
        if module not in MODULES:
            raise ValueError(f"the zygote forks {', '.join(MODULES)}, not {module}")
        log = str(log_path) if log_path else None
        request = {"module": module, "argv": args, "env": env, "log": log}
        with self._cond:  # one request in flight, so the next "pid" reply is this one's
            try:
                self.proc.stdin.write((json.dumps(request) + "\n").encode())
                self.proc.stdin.flush()
            except OSError as e:
                raise ZygoteError(f"the zygote is gone ({e})") from None
            return self._next_reply("pid", 30.0, locked=True)["child"]

    def close(self) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        if self._reader is not None:
            self._reader.join(5.0)

    def _read(self) -> None:
        for line in self.proc.stdout:
            message = json.loads(line)
            with self._cond:
                if "exit" in message:
                    child = self._children.pop(message["exit"], None)
                    if child is not None:
                        child._exited(message["rc"])
                elif "pid" in message:  # registered here, before its exit can be read
                    message["child"] = self._children[message["pid"]] = Forked(message["pid"])
                    self._replies.append(message)
                else:
                    self._replies.append(message)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()
        # The zygote is gone: its children stop themselves (their parent died); report each
        # one ended once its process has.
        while self._children:
            for pid, child in list(self._children.items()):
                if not _running(pid):
                    child._exited(-signal.SIGKILL)
                    del self._children[pid]
            time.sleep(0.1)

    def _next_reply(self, kind: str, timeout_s: float, locked: bool = False) -> dict:
        deadline = time.monotonic() + timeout_s
        with contextlib.nullcontext() if locked else self._cond:
            while True:
                for i, message in enumerate(self._replies):
                    if kind in message:
                        return self._replies.pop(i)
                if not self._reader.is_alive() or self.proc.poll() is not None:
                    raise ZygoteError(f"the zygote ended before it was {kind}: {self._tail()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ZygoteError(f"the zygote was not {kind} within {timeout_s:g} s")
                self._cond.wait(min(left, POLL_S))

    def _tail(self) -> str:
        tail = log_tail(self.log_path)
        return "(no log)" if tail is None else f"{tail} (log: {self.log_path})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.zygote")
    parser.add_argument("--scenario", required=True, type=Path, help="the run's scenario.json")
    args = parser.parse_args(argv)
    return serve(args.scenario)


if __name__ == "__main__":
    exit_now(main())
