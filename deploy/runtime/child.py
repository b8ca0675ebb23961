"""What every process spawned by the supervisor shares: its scenario file, signals, and an orphan guard."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agents.base import UAV_NAME, ugv_name
from comms import trace
from comms.secure import Credentials
from deploy.scenario.config import Scenario, scenario_from_dict, scenario_to_dict

SCENARIO_FILE = "scenario.json"
SWITCH_INTERVAL_S = 0.0005
CONNECT_TIMEOUT_MS = 180_000  # children start with the world and keep trying to reach it
PROCESSES_FILE = "processes.json"  # written by the supervisor: who runs now
READY_FILE = "world.ready"  # written by the world server once it listens
STATS_FILE = "world.json"  # written by the world server at the end: its timings
CHECKPOINTS_DIR = "checkpoints"  # each process's checkpoints (deploy/runtime/checkpoint.py)
HEARTBEAT_ENV = "VPM_HEARTBEAT"  # the file a child touches to say it is alive
PROFILE_ENV = "VPM_PROFILE"  # a folder: each child writes its cProfile stats there, NAME.prof
HEARTBEAT_S = 0.5
ORPHAN_GRACE_S = 5.0  # an orphan that has not stopped on its own this long after SIGTERM exits
INCOMPLETE = 4  # coordinator exit code: done, but some ticks never came (a restart would not help)
# World exit code: the run cannot go on (world.server.ServerError: someone never came up, or a host
# gave up on its agents); a restart would wait for the same processes again.
STOPPED = 6


def agent_names(sc: Scenario) -> list[str]:
    """The agents of a run, as deploy.scenario.team.Team.names has them, without building the team."""
    return [ugv_name(i) for i in range(sc.ugv.count)] + ([UAV_NAME] if sc.uav.enabled else [])


CGROUP_ROOT = Path("/sys/fs/cgroup")


def usable_cores() -> int:
    """The cores this process may use: its CPU affinity (where the OS has one), or fewer where
    its cgroup's CPU quota says so (a container's `--cpus`), rounded up."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    quota = cpu_quota()
    if quota is not None:
        cores = min(cores or 1, math.ceil(quota))
    return max(1, cores or 1)


def cpu_quota(
    root: Path = CGROUP_ROOT, membership: Path = Path("/proc/self/cgroup")
) -> float | None:
    """CPUs' worth of time a period this process's cgroup and its ancestors allow (the least
    of them), from cgroup v2's `cpu.max` or v1's `cpu.cfs_quota_us` over `cpu.cfs_period_us`;
    None where none is set or none can be read."""
    try:
        lines = membership.read_text().splitlines()
    except OSError:
        return None
    quotas = []
    for line in lines:
        _, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        if controllers == "":  # v2: one hierarchy, mounted at the root
            quotas += _quotas_up(root, path, _v2_quota)
        elif "cpu" in controllers.split(","):  # v1: the cpu controller's own hierarchy
            for mount in (root / controllers, root / "cpu", root / "cpu,cpuacct"):
                if mount.is_dir():
                    quotas += _quotas_up(mount, path, _v1_quota)
                    break
    return min(quotas) if quotas else None


def _quotas_up(mount: Path, path: str, read: Callable[[Path], float | None]) -> list[float]:
    """The quota of `path`'s cgroup and of each one above it, up to the mount (a container
    sees its own cgroup as the mount's root)."""
    out = []
    folder = mount / path.strip("/")
    while True:
        quota = read(folder)
        if quota is not None:
            out.append(quota)
        if folder == mount or mount not in folder.parents:
            return out
        folder = folder.parent


def _v2_quota(folder: Path) -> float | None:
    try:
        quota, period = (folder / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        return None


def _v1_quota(folder: Path) -> float | None:
    try:
        quota = int((folder / "cpu.cfs_quota_us").read_text())
        period = int((folder / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return None if quota <= 0 or period <= 0 else quota / period


def write_scenario(sc: Scenario, out_dir: Path) -> Path:
    """The scenario as every child process will rebuild it (with the file it came from)."""
    path = Path(out_dir) / SCENARIO_FILE
    data = {"source": str(sc.source) if sc.source else None, "scenario": scenario_to_dict(sc)}
    path.write_text(json.dumps(data, indent=1) + "\n")
    return path


def read_scenario(path: str | Path) -> Scenario:
    data = json.loads(Path(path).read_text())
    source = Path(data["source"]) if data.get("source") else None
    return scenario_from_dict(data["scenario"], source)


def add_child_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario.json written by the supervisor")
    parser.add_argument("--endpoint", required=True, help="the world server's endpoint")
    parser.add_argument("--run", required=True, help="run id (the key prefix)")
    parser.add_argument("--secure", type=Path, help="the run's certificates (vpm certs)")
    parser.add_argument("--instance", default="", help="this run's instance id (checkpoints)")


def credentials(args: argparse.Namespace, name: str) -> Credentials | None:
    """This process's credentials when the run is secure, else None."""
    return Credentials(args.secure, name) if args.secure else None


def log_tail(path: Path, lines: int = 3) -> str | None:
    """The last `lines` lines of a child's log, joined by " | " for an error message; None when
    there is no log file."""
    if not path.is_file():
        return None
    return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])


def cpu_state(pid: int) -> tuple[str | None, int | None]:
    """(state letter, user + system CPU ticks) of `pid` from /proc; (None, None) where there is
    no /proc or the process is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            # The fields after the command name, which may hold spaces.
            fields = f.read().rsplit(b")", 1)[1].split()
        return fields[0].decode(), int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return None, None


SIGNAL_AGAIN_S = 0.05  # a signal that came inside a numba call is taken this much later
_NUMBA_PATH = f"{os.sep}numba{os.sep}"


def outside_numba(signum: int, frame: types.FrameType | None) -> bool:
    """Whether the handler of `signum`, running in `frame`, may raise now. Python runs a
    handler between bytecodes, and numba's dispatcher runs some Python of its own as a kernel
    returns (unpickling what it boxes): an exception raised there comes out of the kernel as a
    SystemError, and sometimes crashes the interpreter (a Ctrl-C of `vpm run --inprocess` at 40
    UGVs, while the sight lists were built, 3 times in 10; a stop of a 40-UGV distributed run
    during a round start left a traceback in every planning agent's log). There, the signal is
    sent again SIGNAL_AGAIN_S later, when the kernel has returned, and this returns False."""
    if frame is not None and _NUMBA_PATH in frame.f_code.co_filename:
        threading.Timer(SIGNAL_AGAIN_S, os.kill, (os.getpid(), signum)).start()
        return False
    return True


def _terminate(signum: int, frame: types.FrameType | None) -> None:
    """SIGTERM as a clean exit (SystemExit), but not inside a numba call (`outside_numba`)."""
    if outside_numba(signum, frame):
        raise SystemExit(128 + signum)


def lower_priority(by: int) -> None:
    """Lower this process's priority by `by` nice steps, in every thread it has. On Linux a nice
    value belongs to a thread (`os.nice` changes the caller's alone), and threads take their
    starter's when they start: those Zenoh and Rerun have started by now would keep theirs."""
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():  # not Linux: the nice value is the process's
        os.nice(by)
        return
    target = os.getpriority(os.PRIO_PROCESS, 0) + by
    for _ in range(2):  # again, for a thread started while the first pass ran
        for tid in os.listdir(tasks):
            with contextlib.suppress(OSError):  # a thread that has ended since
                if os.getpriority(os.PRIO_PROCESS, int(tid)) < target:
                    os.setpriority(os.PRIO_PROCESS, int(tid), target)


def start_child(name: str, log: Path | None = None) -> None:
    """Log to stderr (or to the file `log`, with warnings and errors on stderr as well), turn
    SIGTERM into a clean exit, exit if the supervisor dies, and beat the heart the supervisor
    watches (a file touched every HEARTBEAT_S; a stopped or hung process stops touching it)."""
    form = logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s")
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log is not None:
        handlers[0].setLevel(logging.WARNING)
        handlers.append(logging.FileHandler(log))
    for handler in handlers:
        handler.setFormatter(form)
    logging.basicConfig(level=logging.INFO, handlers=handlers)
    signal.signal(signal.SIGTERM, _terminate)
    # Zenoh's callbacks need the GIL: a busy main thread should hand it over quickly.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    parent = os.getppid()
    heartbeat = os.environ.get(HEARTBEAT_ENV)

    def guard() -> None:
        while os.getppid() == parent:
            if heartbeat:  # the supervisor's sign that this process still runs (not stopped)
                with contextlib.suppress(OSError):
                    Path(heartbeat).touch()
            time.sleep(HEARTBEAT_S)
        os.kill(os.getpid(), signal.SIGTERM)  # the supervisor is gone: do not outlive it
        # The handler runs only once the main thread is back in Python; one blocked in a call
        # (connecting to a world that is not there) is not waited for.
        time.sleep(ORPHAN_GRACE_S)
        os._exit(128 + signal.SIGTERM)

    threading.Thread(target=guard, name="orphan-guard", daemon=True).start()


def run_main(main: Callable[..., int], name: str, *args: Any, **kwargs: Any) -> int:
    """`main(*args, **kwargs)`, under cProfile when VPM_PROFILE names a folder: the stats go to
    FOLDER/`name`-PID.prof (read them with `python -m pstats`), also when main raises. The
    marks of a traced process (comms.trace, started by `main`) are written at its end too."""
    try:
        folder = os.environ.get(PROFILE_ENV)
        if not folder:
            return main(*args, **kwargs)
        import cProfile

        profile = cProfile.Profile()
        try:
            return profile.runcall(main, *args, **kwargs)
        finally:
            Path(folder).mkdir(parents=True, exist_ok=True)
            profile.dump_stats(str(Path(folder) / f"{name}-{os.getpid()}.prof"))
    finally:
        try:
            trace.write()
        except OSError as e:  # a full disk: the run's own result stands
            logging.getLogger(__name__).warning("could not write the trace: %s", e)


def exit_now(rc: int) -> None:
    """End this process with `rc` once its logs and output are flushed, without the interpreter's
    teardown: collecting a heap of numba kernels, Rerun and a built team took the zygote 0.27 s
    and the coordinator about 0.2 s at the end of every run, each waited for by its supervisor.
    For a process whose work is done and written (files closed, sessions closed)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(rc)
