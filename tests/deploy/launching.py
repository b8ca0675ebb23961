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
