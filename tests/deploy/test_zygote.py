"""The host's zygote: it forks agent processes on request and reports how each one ended."""

from __future__ import annotations

import os
import signal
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
