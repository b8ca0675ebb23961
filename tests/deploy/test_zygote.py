"""The host's zygote: it forks agent processes on request and reports how each one ended."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from comms.session import free_port, loopback_endpoint
from deploy.runtime.child import HEARTBEAT_ENV, write_scenario
from deploy.runtime.zygote import Zygote, ZygoteError
from deploy.scenario.config import load_scenario

SMALL = ["map.rows=20", "map.cols=20", "map.obstacles=2", "ugv.count=2", "uav.enabled=false"]


@pytest.fixture
def zygote(tmp_path):
    sc = load_scenario("paper-ugv", [*SMALL, 'ugv.planner="random"'])
    z = Zygote(write_scenario(sc, tmp_path), tmp_path / "zygote.log", dict(os.environ))
    z.start(120)
    yield z
    z.close()


def _agent(tmp_path, name: str) -> list[str]:
    # An endpoint nobody listens on: the agent keeps trying to connect until it is stopped.
    return ["deploy.runtime.agent_main", "--scenario", str(tmp_path / "scenario.json"),
            "--endpoint", loopback_endpoint(free_port()), "--run", "z", "--name", name]  # fmt: skip


@pytest.mark.timeout(120)
def test_a_forked_agent_gets_its_log_heartbeat_and_session_and_its_end_is_reported(
    zygote, tmp_path
):
    beat = tmp_path / "ugv-0.heartbeat"
    log = tmp_path / "ugv-0.log"
    child = zygote.spawn(_agent(tmp_path, "ugv-0"), {HEARTBEAT_ENV: str(beat)}, log)
    deadline = time.monotonic() + 60
    while not beat.exists():  # the env reached it: its heart beats into the file
        assert time.monotonic() < deadline and child.poll() is None
        time.sleep(0.05)
    assert os.getpgid(child.pid) == child.pid  # its own process group, as plain children have
    os.kill(child.pid, signal.SIGKILL)
    assert child.wait(30) == -signal.SIGKILL
    assert zygote.prepare_s is not None and zygote.alive


@pytest.mark.timeout(120)
def test_exit_codes_come_back_as_subprocess_gives_them(zygote, tmp_path):
    bad = zygote.spawn([*_agent(tmp_path, "ugv-1"), "--no-such-option"], {}, tmp_path / "bad.log")
    assert bad.wait(30) == 2  # argparse
    assert "unrecognized arguments" in (tmp_path / "bad.log").read_text()
    unknown = zygote.spawn(_agent(tmp_path, "ugv-7"), {}, tmp_path / "unknown.log")
    assert unknown.wait(30) == 1  # no such agent: the traceback is in its log
    assert "no agent 'ugv-7'" in (tmp_path / "unknown.log").read_text()


@pytest.mark.timeout(120)
def test_children_stop_when_the_zygote_goes_and_are_reported_ended(zygote, tmp_path):
    child = zygote.spawn(_agent(tmp_path, "ugv-0"), {}, tmp_path / "ugv-0.log")
    time.sleep(1.0)
    os.kill(zygote.proc.pid, signal.SIGKILL)
    assert child.wait(30) == -signal.SIGKILL  # gone with its parent; its exit is not ours to read
    assert not zygote.alive
    with pytest.raises(ZygoteError):
        zygote.spawn(_agent(tmp_path, "ugv-1"), {}, None)


@pytest.mark.timeout(60)
def test_a_zygote_that_cannot_prepare_says_why(tmp_path):
    (tmp_path / "scenario.json").write_text("{not json")
    z = Zygote(tmp_path / "scenario.json", tmp_path / "zygote.log", dict(os.environ))
    with pytest.raises(ZygoteError, match="zygote ended before it was ready"):
        z.start(60)
    z.close()


# A process whose numba lock is held by a child killed while holding it, then two more children:
# one that takes a lock of its own after the fork (as the zygote's children do), one that does
# not. Prints how each ended: "ok", or "hung" after 3 s.
_HELD_BY_THE_DEAD = """
import os, signal, time
import numba
from numba.np.ufunc import parallel
from deploy.runtime.zygote import _own_numba_lock

numba.get_num_threads()  # makes numba's lock, as the zygote's planning step does

def fork(body):
    pid = os.fork()
    if pid == 0:
        body()
        os._exit(0)
    return pid

def dies_holding_it():
    parallel._backend_init_process_lock.acquire()
    os.kill(os.getpid(), signal.SIGKILL)

def asks(own):
    def body():
        if own:
            _own_numba_lock()
        numba.get_num_threads()
    return body

os.waitpid(fork(dies_holding_it), 0)
for own in (True, False):
    pid = fork(asks(own))
    deadline = time.monotonic() + 3
    while os.waitpid(pid, os.WNOHANG) == (0, 0) and time.monotonic() < deadline:
        time.sleep(0.05)
    if time.monotonic() >= deadline:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        print("hung", flush=True)
    else:
        print("ok", flush=True)
"""


@pytest.mark.timeout(60)
def test_a_forked_child_does_not_share_numba_s_lock_with_its_siblings():
    """numba takes a multiprocessing lock on every `get_num_threads()` from Python; made in the
    zygote, every child shared it, and one killed while holding it hung the rest. A child that
    takes its own (deploy.runtime.zygote._own_numba_lock) carries on; one that does not hangs."""
    done = subprocess.run(
        [sys.executable, "-c", _HELD_BY_THE_DEAD],
        env={**os.environ, "NUMBA_THREADING_LAYER": "workqueue"},
        capture_output=True,
        text=True,
        timeout=45,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["ok", "hung"]
