"""Watching a run live: the recording streamed to a viewer's gRPC server while run.rrd is written."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comms.session import free_port, wait_listening

RERUN = Path(sys.executable).with_name("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def _sigint_default() -> None:
    """In the child: SIGINT as at a terminal (a suite run as a background job ignores it, the
    child would inherit that, and the saver below would never stop)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_port(port: int, timeout: float = 30) -> None:
    assert wait_listening(port, timeout), f"nothing listens on {port}"


@pytest.fixture
def grpc_server():
    """A headless Rerun gRPC server on loopback (what a viewer listens with); always stopped."""
    port = free_port()
    proc = subprocess.Popen(
        [RERUN, "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1"],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        _wait_port(port)
        yield f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


def _received(url: str, out: Path, wait_s: float = 5.0) -> str:
    """What the server holds, saved by a second client, as `rerun rrd print -v` lists it."""
    saver = subprocess.Popen([RERUN, url, "--save", str(out)], env=ENV, start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             preexec_fn=_sigint_default)  # fmt: skip
    time.sleep(wait_s)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(saver.pid, signal.SIGINT)
    try:
        saver.wait(20)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(saver.pid, signal.SIGKILL)  # whatever happened, nothing is left running
    done = subprocess.run([RERUN, "rrd", "print", "-v", str(out)], env=ENV, capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    return done.stdout


def _rows(listing: str, entity: str = "/metrics/avg_latency") -> int:
    column = f"- {entity} - data columns: [{entity}@Scalars"
    return sum(int(x.split(" with ")[1].split()[0]) for x in listing.splitlines() if column in x)


QUICK = ["--set", 'ugv.planner="random"', "--set", 'uav.policy="greedy"', "--no-progress"]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("mode", ["--inprocess", "distributed"])
def test_a_run_streams_to_a_viewer_and_writes_its_file(grpc_server, tmp_path, mode):
    from deploy.cli import main

    ticks = 30 if mode == "--inprocess" else 300  # past a segment: the stream follows rotations
    args = ["run", *QUICK, "--ticks", str(ticks), "--out", str(tmp_path / "run")]
    args += [mode] if mode.startswith("--") else []
    assert main([*args, "--connect", grpc_server]) == 0
    assert _rows(_received(grpc_server, tmp_path / "got.rrd")) == ticks
    listing = subprocess.run([RERUN, "rrd", "print", "-v", str(tmp_path / "run" / "run.rrd")],
                             env=ENV, capture_output=True, text=True).stdout  # fmt: skip
    assert _rows(listing) == ticks


def test_view_without_a_display_says_what_to_do(tmp_path, monkeypatch, capsys):
    from deploy.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--inprocess", "--view", "--ticks", "5", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "--connect" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_an_emulated_run_streams_to_a_viewer_on_this_machine(grpc_server, tmp_path):
    """The coordinator runs on h0, whose loopback is its own: the stream goes through the relay."""
    from deploy.runtime import netns

    try:
        netns.check_support()
    except netns.NetnsError as e:
        pytest.skip(str(e))
    ticks = 40
    cmd = [sys.executable, "-m", "deploy.cli", "emulate", "paper-ugv", "--hosts", "2", *QUICK,
           "--ticks", str(ticks), "--out", str(tmp_path / "emu"), "--connect", grpc_server]  # fmt: skip
    done = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=240,
                          stdin=subprocess.DEVNULL)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert _rows(_received(grpc_server, tmp_path / "got.rrd")) == ticks
    assert not netns.leftovers()
