"""The supervisor's hang detection on its own: a child that neither beats nor works is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

import deploy.runtime.supervisor as sup


def _child(tmp_path, code: str) -> sup.Child:
    child = sup.Child("c", [], None)
    child.proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    child.started_at = time.monotonic()
    (tmp_path / "logs").mkdir(exist_ok=True)
    (tmp_path / "logs" / "c.heartbeat").touch()  # it beat once, then never again
    return child


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "code, stop, killed",
    [
        ("while True: pass", False, False),  # busy without beating (a long kernel): it works
        ("import time; time.sleep(60)", False, True),  # no beat, no CPU: hung
        ("while True: pass", True, True),  # stopped (SIGSTOP): neither
    ],
)
def test_a_child_is_killed_only_when_it_neither_beats_nor_works(
    tmp_path, monkeypatch, code, stop, killed
):
    monkeypatch.setattr(sup, "HANG_S", 1.0)
    group = sup.ProcessGroup(tmp_path, sup.SupervisorParams())
    child = _child(tmp_path, code)
    try:
        if stop:
            time.sleep(0.3)
            os.kill(child.proc.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline and child.proc.poll() is None:
            group._check_heart(child, time.monotonic())
            time.sleep(0.1)
        assert (child.proc.poll() is not None) == killed
    finally:
        if child.proc.poll() is None:
            os.killpg(child.proc.pid, signal.SIGKILL)
            child.proc.wait()
