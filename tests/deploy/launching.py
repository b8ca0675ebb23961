"""For tests that start `vpm` as real processes: the command, and a cleanup that leaves nothing."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path


def vpm_command() -> list[str]:
    """`vpm` as installed beside this Python, or the CLI module where it is not."""
    script = Path(sys.executable).with_name("vpm")
    return [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]


def kill_run(proc: subprocess.Popen, out: Path) -> None:
    """Whatever happened, leave no process of the run in `out` behind (processes.json names
    them, each in its own process group)."""
    pids = [proc.pid]
    with contextlib.suppress(OSError, ValueError):
        pids += [p["pid"] for p in json.loads((out / "processes.json").read_text())]
    for pid in pids:
        for kill in (os.killpg, os.kill):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                kill(pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


def same_as_inprocess(run: Path, summary: dict, sets: list[str], here: Path) -> dict:
    """Assert that the run in `run` (its summary `summary`) is the in-process run of paper-ugv
    with `sets`, made in `here` (`vpm diff`): its result bit for bit, its radio's counts, and its
    recording tick by tick. Returns the in-process run's summary."""
    from deploy.output.diff import diff_runs
    from deploy.runtime.local import run_inprocess
    from deploy.scenario.config import load_scenario

    local = run_inprocess(load_scenario("paper-ugv", sets), here, progress=False)
    assert summary["latency_per_tick"] == local["latency_per_tick"]
    found = diff_runs(run, here)
    assert found.same, f"{found}\n{found.detail}"
    return local
