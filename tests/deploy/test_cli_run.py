"""`vpm run`, `vpm replay`, `vpm experiment` and `vpm train-uav` from the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
from launching import vpm_command

from comms.session import EndpointError
from deploy import cli
from deploy.cli import main
from world.errors import ParamError

QUICK = ["--set", 'ugv.planner="random"', "--ticks", "20"]


@pytest.mark.timeout(120)
def test_run_inprocess(tmp_path, capsys):
    out = tmp_path / "ip"
    assert (
        main(["run", *QUICK, "--seed", "3", "--inprocess", "--out", str(out), "--no-progress"]) == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "inprocess" and summary["ticks"] == 20 and summary["seed"] == 3
    assert (out / "run.rrd").is_file()
    assert str(out / "summary.json") in capsys.readouterr().out


def _vpm_run(*args: str) -> subprocess.CompletedProcess:
    """`vpm run QUICK ARGS` in a process of its own, its output captured."""
    return subprocess.run(
        [*vpm_command(), "run", *QUICK, *args],
        capture_output=True,
        text=True,
        timeout=150,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
        start_new_session=True,
    )


@pytest.mark.timeout(180)
def test_run_distributed_as_a_process(tmp_path):
    """It also keeps nothing in /dev/shm: a run's sessions have Zenoh's shared memory off
    (comms.session.SHARED_MEMORY), which put a 16 MB pool there for each process that sent."""
    out = tmp_path / "dist"
    shm = Path("/dev/shm")
    before = set(shm.glob("*.zenoh"))
    done = _vpm_run("--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "listening on tcp/127.0.0.1:" in done.stdout and str(out / "run.rrd") in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "distributed" and summary["ticks"] == 20
    assert summary["listen"].startswith("tcp/127.0.0.1:")
    assert set(shm.glob("*.zenoh")) <= before


@pytest.mark.timeout(180)
def test_a_run_with_progress_shows_the_bar_not_the_coordinator_s_log(tmp_path):
    """With a progress bar the coordinator writes to the terminal; its "up" line used to come
    with it, in the middle of the main job's output. What it logs goes to its log file, and
    only its warnings and errors to the terminal."""
    out = tmp_path / "dist"
    done = _vpm_run("--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "tick/s" in done.stderr  # the bar
    assert " coordinator INFO " not in done.stdout + done.stderr
    assert "coordinator INFO up: recording to" in (out / "logs" / "coordinator.log").read_text()


def test_run_default_out_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", *QUICK, "--ticks", "3", "--inprocess", "--no-progress"]) == 0
    (made,) = (tmp_path / "runs").iterdir()
    assert made.name.startswith("paper-ugv-") and (made / "summary.json").is_file()


def test_run_bad_scenario_and_endpoint(capsys):
    assert main(["run", "--set", "ugv.tq=1", "--inprocess"]) == 2
    assert "ugv.tq" in capsys.readouterr().err
    assert main(["run", *QUICK, "--listen", "udp/nowhere"]) == 2
    assert "--listen" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("error", "says"),
    [
        (EndpointError("expected an endpoint like tcp/127.0.0.1:7447"), "--listen: expected"),
        (ParamError("need 1 <= tp <= tq"), "ParamError: need 1 <= tp <= tq"),
    ],
)
def test_distributed_run_names_only_an_endpoint_error_as_listen(
    tmp_path, monkeypatch, capsys, error, says
):
    def refuse(*args, **kwargs):
        raise error

    monkeypatch.setattr("deploy.runtime.distributed.run_distributed", refuse)
    assert main(["run", *QUICK, "--no-progress", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert says in err
    assert ("--listen" in err) == isinstance(error, EndpointError)


def test_replay_missing_file(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "none.rrd")]) == 2
    assert "none.rrd: no such recording" in capsys.readouterr().err


def test_replay_opens_the_viewer(tmp_path, monkeypatch):
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"x")
    calls = []
    monkeypatch.setattr("deploy.output.net.rerun_binary", lambda: "/bin/rerun-viewer")
    monkeypatch.setattr(cli.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    assert main(["replay", str(rrd)]) == 0
    assert main(["replay", str(rrd), "--web"]) == 0
    assert calls == [
        ["/bin/rerun-viewer", str(rrd)],
        ["/bin/rerun-viewer", "--web-viewer", str(rrd)],
    ]


def test_rerun_binary_is_found():
    from deploy.output.net import rerun_binary

    assert rerun_binary() is not None


def _fake_module(monkeypatch, name: str, seen: dict) -> None:
    module = types.ModuleType(name)
    module.add_arguments = lambda p: p.add_argument("--seeds", type=int, default=1)
    module.main = lambda args: seen.update(module=name, seeds=args.seeds) or 0
    monkeypatch.setitem(sys.modules, name, module)


@pytest.mark.parametrize(
    ("argv", "module"),
    [
        (["experiment", "horizon", "--seeds", "4"], "deploy.experiments.horizon"),
        (["experiment", "uav", "--seeds", "4"], "deploy.experiments.uav"),
        (["train-uav", "--seeds", "4"], "deploy.experiments.train_uav"),
    ],
)
def test_lazy_commands_dispatch(monkeypatch, argv, module):
    seen = {}
    _fake_module(monkeypatch, module, seen)
    assert main(argv) == 0
    assert seen == {"module": module, "seeds": 4}


def test_missing_experiment_module(monkeypatch, capsys):
    monkeypatch.setitem(cli.EXPERIMENTS, "horizon", "deploy.no_such_experiment")
    assert main(["experiment", "horizon"]) == 2
    assert "not available" in capsys.readouterr().err
    assert main(["experiment", "nope"]) == 2
    assert "unknown experiment" in capsys.readouterr().err


def _numba_interrupted() -> SystemError:
    """What a Ctrl-C inside a numba kernel comes out as: a SystemError around the interrupt."""
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set")  # noqa: B904
    except SystemError as e:
        return e


@pytest.mark.parametrize("raised", [KeyboardInterrupt(), _numba_interrupted()], ids=repr)
def test_an_interrupted_inprocess_run_says_so_and_exits_130(tmp_path, monkeypatch, capsys, raised):
    def interrupted(sc, out, **kwargs):
        (out / "run.rrd").parent.mkdir(parents=True, exist_ok=True)
        (out / "run.rrd").write_bytes(b"")
        raise raised

    monkeypatch.setattr("deploy.runtime.local.run_inprocess", interrupted)
    out = tmp_path / "ip"
    assert main(["run", *QUICK, "--inprocess", "--out", str(out), "--no-progress"]) == 130
    assert (
        f"vpm: interrupted; {out / 'run.rrd'} holds the ticks run so far" in capsys.readouterr().err
    )


def test_a_system_error_not_from_an_interrupt_is_not_taken_for_one(tmp_path, monkeypatch):
    def broken(sc, out, **kwargs):
        raise SystemError("something else")

    monkeypatch.setattr("deploy.runtime.local.run_inprocess", broken)
    with pytest.raises(SystemError, match="something else"):
        main(["run", *QUICK, "--inprocess", "--out", str(tmp_path), "--no-progress"])


@pytest.mark.timeout(180)
def test_a_distributed_run_s_own_process_imports_neither_numba_nor_rerun(tmp_path):
    """The processes start as soon as the scenario is read: importing numba first took 0.2 s of
    every distributed start (agents/params.py), cryptography 40 ms of every one without --secure.
    The VPM planner's scenario is the one checked: its parameters come from the planner's
    modules."""
    out = tmp_path / "dist"
    argv = ["run", "--ticks", "3", "--out", str(out), "--no-progress"]
    code = (
        "import sys\nfrom deploy.cli import main\n"
        f"rc = main({argv!r})\n"
        "print('result', rc, *(m in sys.modules for m in ('numba', 'rerun', 'cryptography')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=170,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
        start_new_session=True,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "result 0 False False False", done.stdout


def test_the_world_server_imports_cryptography_only_for_a_secure_run():
    """Its module reads the run's names file (deploy.runtime.certs.read_names), which needs no
    cryptography: importing it took 40 ms of every world's start-up, on the way to tick 0."""
    code = "import sys\nimport deploy.runtime.world_main\nprint('cryptography' in sys.modules)\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False"]


def test_the_coordinator_s_module_imports_neither_numba_nor_rerun():
    """It declares its presence, which the world's tick 0 waits for, before it makes its
    recorder (Rerun)."""
    code = (
        "import sys\nimport deploy.runtime.coordinator\n"
        "print('numba' in sys.modules, 'rerun' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "False"]


def test_the_recorder_draws_the_uav_s_heatmap_without_numba():
    """The coordinator needs no kernel: importing numba for the heatmap's sums took 0.25 s of its
    CPU during every distributed run's first ticks."""
    code = (
        "import sys\nimport numpy as np\nfrom deploy.output.recorder import heatmap_image\n"
        "img = heatmap_image(np.zeros((2, 3, 2), np.int32), np.ones(2), 10, (50, 50))\n"
        "print(img.shape, 'numba' in sys.modules)\n"
    )
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["(50,", "50,", "4)", "False"]
