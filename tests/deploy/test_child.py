"""What every child process shares (deploy/runtime/child.py): the profile hook, /proc reading and
lowering a process's priority."""

from __future__ import annotations

import os
import pstats
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.runtime.child import PROFILE_ENV, cpu_state, run_main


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
