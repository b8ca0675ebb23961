"""What every child process shares (deploy/runtime/child.py): the profile hook, /proc reading,
lowering a process's priority, and the cores it may use (affinity and cgroup CPU quota)."""

from __future__ import annotations

import os
import pstats
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.runtime import child
from deploy.runtime.child import PROFILE_ENV, cpu_quota, cpu_state, run_main


def _work(n: int, fail: bool = False) -> int:
    if fail:
        raise RuntimeError("boom")
    return sum(range(n)) % 7


def test_run_main_profiles_into_the_folder_only_when_asked(tmp_path, monkeypatch):
    monkeypatch.delenv(PROFILE_ENV, raising=False)
    assert run_main(_work, "plain", 1000) == _work(1000)
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path / "prof"))
    assert run_main(_work, "world_main", 1000) == _work(1000)
    (path,) = (tmp_path / "prof").iterdir()
    assert path.name == f"world_main-{os.getpid()}.prof"
    assert any(name == "_work" for _, _, name in pstats.Stats(str(path)).stats)
    with pytest.raises(RuntimeError):  # a main that raises still leaves its profile
        run_main(_work, "again", 10, fail=True)
    assert len(list((tmp_path / "prof").iterdir())) == 2


def test_cpu_state_reads_this_process_and_knows_a_gone_one():
    state, ticks = cpu_state(os.getpid())
    assert state in ("R", "S") and ticks is not None and ticks >= 0
    assert cpu_state(2**22 + 12345) == (None, None)


LOWERED = """
import os, threading, time
from pathlib import Path
from deploy.runtime.child import lower_priority

stop = threading.Event()
threads = [threading.Thread(target=stop.wait, daemon=True) for _ in range(3)]
for t in threads:
    t.start()
lower_priority(4)
late = threading.Thread(target=stop.wait, daemon=True)  # started after: it takes its starter's
late.start()
print(sorted({os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir("/proc/self/task")}))
stop.set()
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="threads' nice values: Linux")
def test_lower_priority_lowers_every_thread_not_only_the_caller():
    """os.nice changes the calling thread's alone: the coordinator niced after its sessions are
    open left Zenoh's and Rerun's threads at their first priority."""
    base = os.getpriority(os.PRIO_PROCESS, 0)
    done = subprocess.run(
        [sys.executable, "-c", LOWERED], capture_output=True, text=True, timeout=60, check=True,
        cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    assert done.stdout.strip() == f"[{min(base + 4, 19)}]"


def _cgroup(tmp_path, membership: str, files: dict[str, str]):
    """A fake /sys/fs/cgroup under tmp_path and a /proc/self/cgroup naming the process's place."""
    for name, text in files.items():
        path = tmp_path / "cg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (tmp_path / "cgroup").write_text(membership)
    return tmp_path / "cg", tmp_path / "cgroup"


@pytest.mark.parametrize(
    "membership, files, quota",
    [
        ("0::/\n", {"cpu.max": "max 100000\n"}, None),  # v2, no limit
        ("0::/\n", {"cpu.max": "150000 100000\n"}, 1.5),  # v2 in a container (--cpus 1.5)
        # v2 on a host: the least of the process's cgroup and those above it
        ("0::/a/b\n", {"a/cpu.max": "300000 100000", "a/b/cpu.max": "max 100000"}, 3.0),
        ("0::/a/b\n", {"a/cpu.max": "300000 100000", "a/b/cpu.max": "50000 100000"}, 0.5),
        # v1: the cpu controller's hierarchy, under the name it is mounted with
        (
            "4:memory:/x\n2:cpu,cpuacct:/d\n",
            {
                "cpu,cpuacct/d/cpu.cfs_quota_us": "200000",
                "cpu,cpuacct/d/cpu.cfs_period_us": "100000",
            },
            2.0,
        ),
        (
            "1:cpu:/d\n",
            {"cpu/d/cpu.cfs_quota_us": "-1", "cpu/d/cpu.cfs_period_us": "100000"},
            None,
        ),
        ("0::/\n", {}, None),  # nothing to read
        ("0::/\n", {"cpu.max": "garbage"}, None),
    ],
)
def test_cpu_quota_reads_cgroup_v1_and_v2(tmp_path, membership, files, quota):
    root, member = _cgroup(tmp_path, membership, files)
    assert cpu_quota(root, member) == quota


def test_cpu_quota_without_cgroups_is_none(tmp_path):
    assert cpu_quota(tmp_path / "none", tmp_path / "no-such-file") is None


def test_usable_cores_takes_the_quota_rounded_up(monkeypatch):
    affinity = len(os.sched_getaffinity(0))
    monkeypatch.setattr(child, "cpu_quota", lambda: None)
    assert child.usable_cores() == affinity
    monkeypatch.setattr(child, "cpu_quota", lambda: 0.5)
    assert child.usable_cores() == 1
    monkeypatch.setattr(child, "cpu_quota", lambda: 1000.0)
    assert child.usable_cores() == affinity


_SIGTERM_IN_A_KERNEL = """
import os, signal, threading, time
from busy_kernel import LONG, busy
from deploy.runtime import child

busy(10)
signal.signal(signal.SIGTERM, child._terminate)
threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGTERM)).start()
try:
    result = busy(LONG)
    print("returned", flush=True)
    time.sleep(10)
finally:
    print("stopped", flush=True)
"""


@pytest.mark.timeout(120)
def test_a_sigterm_during_a_kernel_stops_the_child_once_the_kernel_returns():
    """Raised inside the kernel's call (numba runs Python of its own as it returns), the
    SystemExit came out as a SystemError and a traceback in the child's log."""
    path = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    done = subprocess.run(
        [sys.executable, "-c", _SIGTERM_IN_A_KERNEL],
        capture_output=True,
        text=True,
        timeout=100,
        env={**os.environ, "PYTHONPATH": path},
    )
    assert done.stdout.split() == ["returned", "stopped"], done.stderr
    assert done.returncode == 128 + 15 and "Error" not in done.stderr
