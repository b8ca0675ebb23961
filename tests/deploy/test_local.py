"""The in-process runner: summary.json as docs/design.md (Run summary) says, and a valid Rerun
recording."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

os.environ.setdefault("RERUN_ANALYTICS", "0")


@pytest.mark.timeout(300)
def test_inprocess_run_writes_summary_and_recording(tmp_path):
    sc = load_scenario("paper-ugv", ["ticks=30", "map.rows=30", "map.cols=30", "map.obstacles=3"])
    summary = run_inprocess(sc, tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in (
        "scenario",
        "seed",
        "mode",
        "ticks",
        "avg_latency",
        "latency_per_tick",
        "messages",
        "deadline_misses",
        "restarts",
        "processes",
        "wall_s",
    ):
        assert key in on_disk
    assert on_disk["mode"] == "inprocess" and on_disk["ticks"] == 30
    assert len(on_disk["latency_per_tick"]) == 30
    assert on_disk["avg_latency"] == pytest.approx(sum(on_disk["latency_per_tick"]) / 30)
    msgs = on_disk["messages"]
    assert set(msgs) == {"sent", "delivered", "dropped_range", "dropped_other", "rejected_bad"}
    assert msgs["sent"] == msgs["delivered"] + msgs["dropped_range"] + msgs["dropped_other"]
    rrd = tmp_path / "run.rrd"
    rerun = str(Path(sys.executable).with_name("rerun"))  # this environment's, not PATH's
    verify = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    stats = subprocess.run(
        [rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120
    ).stdout
    for path in (
        "/world/occupancy",
        "/world/latency",
        "/ugv/0/trail",
        "/ugv/0/belief",
        "/uav/particles",
        "/uav/heatmap",
        "/uav/trail",
        "/metrics/avg_latency",
        "/metrics/belief_error",
    ):
        assert path in stats


def _small_team(ticks: int = 21):
    from deploy.scenario.team import build_team, make_agent, make_lockstep

    sc = load_scenario("paper-ugv", [f"ticks={ticks}", "ugv.count=6"])
    team = build_team(sc)
    lock = make_lockstep(team)
    return lock, {n: make_agent(team, n) for n in lock.names}


def _commands_of_a_run(threads: int, ticks: int = 21) -> tuple[list[bytes], set[str]]:
    """Every command of a run stepped by a Stepper, encoded, and the threads the planning steps
    ran in."""
    import threading

    from comms.messages import encode
    from deploy.runtime.local import Stepper

    lock, agents = _small_team(ticks)
    where: set[str] = set()
    for agent in agents.values():
        if hasattr(agent, "plans"):
            step = agent.step

            def traced(obs, step=step, agent=agent):
                if agent.plans(obs.tick):
                    where.add(threading.current_thread().name)
                return step(obs)

            agent.step = traced
    stepper = Stepper(agents, lock.names, threads)
    sent = []
    try:
        for _ in range(ticks):
            outputs = stepper.step([lock.observation(n) for n in lock.names])
            sent += [encode(c) for c in outputs]
            lock.advance(dict(zip(lock.names, outputs, strict=True)))
    finally:
        stepper.close()
    return sent, where


@pytest.mark.timeout(300)
def test_planning_rounds_stepped_in_threads_send_the_bits_of_one_thread():
    alone, here = _commands_of_a_run(1)
    threaded, away = _commands_of_a_run(2)
    assert here == {"MainThread"}
    # Every round was handed out: 6 plans, whole rounds of 2 (which thread took each is the
    # scheduler's choice).
    assert away and away <= {"vpm-step-0", "vpm-step-1"}
    assert threaded == alone


@pytest.mark.timeout(120)
def test_a_step_that_raises_in_a_thread_is_raised_in_agent_order():
    from deploy.runtime.local import Stepper

    lock, agents = _small_team()
    for name in ("ugv-1", "ugv-4"):

        def broken(obs, name=name):
            raise RuntimeError(f"{name} broke")

        agents[name].step = broken
    stepper = Stepper(agents, lock.names, 2)
    try:
        with pytest.raises(RuntimeError, match="ugv-1 broke"):
            stepper.step([lock.observation(n) for n in lock.names])
    finally:
        stepper.close()


def test_without_a_thread_safe_numba_layer_everything_steps_on_the_calling_thread(monkeypatch):
    from deploy.runtime import local

    monkeypatch.setattr(local, "_threadsafe_numba", lambda: False)
    lock, agents = _small_team()
    stepper = local.Stepper(agents, lock.names, 2)
    assert stepper._threads == []
    assert len(stepper.step([lock.observation(n) for n in lock.names])) == len(lock.names)


@pytest.fixture
def python_sigint():
    """SIGINT as Python has it at a terminal (a suite run as a background job inherits it
    ignored), restored after the test."""
    import signal

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _ctrl_c_in(seconds: float):
    import signal
    import threading

    timer = threading.Timer(seconds, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    return timer


@pytest.mark.timeout(120)
def test_a_ctrl_c_during_a_kernel_waits_for_it_to_return(python_sigint):
    """Raised inside the kernel's call (numba runs Python of its own as it returns), the
    KeyboardInterrupt came out as a SystemError, or crashed the interpreter."""
    import time

    from busy_kernel import LONG, busy

    from deploy.runtime import local

    busy(10)
    result = None
    with local._interrupts_outside_numba(), pytest.raises(KeyboardInterrupt):
        timer = _ctrl_c_in(0.05)
        result = busy(LONG)
        time.sleep(5)
        pytest.fail("the Ctrl-C was never raised")
    timer.join()
    assert result is not None and (result[0] == result[1]).all()


@pytest.mark.timeout(60)
def test_a_ctrl_c_outside_a_kernel_interrupts_at_once_and_the_handler_is_put_back(python_sigint):
    import signal
    import time

    from deploy.runtime import local

    with local._interrupts_outside_numba(), pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # what a plug-in's step that never returns would do
        pytest.fail("the Ctrl-C did not interrupt")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_ignored_sigint_is_left_ignored():
    import signal

    from deploy.runtime import local

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with local._interrupts_outside_numba():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("threads", [1, 2])
def test_a_ctrl_c_stops_an_inprocess_run_at_the_step_it_came_in(
    tmp_path, monkeypatch, python_sigint, threads
):
    """Sent from inside a planning step (on the main thread, or a stepping thread's with two):
    the run stops there, before the next tick, and the recording is closed."""
    import signal

    from agents.ugv.agent import VPMAgent
    from deploy.runtime import local

    monkeypatch.setattr(local, "_fit_threads", lambda: threads)
    ticks: list[int] = []
    step = VPMAgent.step

    def step_once_interrupted(self, obs):
        ticks.append(obs.tick)
        if obs.tick == 10 and self.name == "ugv-0":
            os.kill(os.getpid(), signal.SIGINT)
        return step(self, obs)

    monkeypatch.setattr(VPMAgent, "step", step_once_interrupted)
    sc = load_scenario("paper-ugv", ["ticks=40", "ugv.count=4"])
    with pytest.raises(KeyboardInterrupt):
        run_inprocess(sc, tmp_path, progress=False)
    assert max(ticks) == 10
    rrd = tmp_path / "run.rrd"
    rerun = str(Path(sys.executable).with_name("rerun"))
    verify = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
