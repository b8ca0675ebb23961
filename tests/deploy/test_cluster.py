"""Experiment sweeps on a Dask cluster (`--cluster`): the same CSV as a serial run, through dead
workers and interrupted sweeps; clear failures for unreachable schedulers and bad plug-ins."""

from __future__ import annotations

import csv
import logging
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

import dask  # noqa: E402
from distributed import Client, LocalCluster  # noqa: E402
from launching import vpm_command  # noqa: E402

from deploy.cli import main  # noqa: E402
from deploy.experiments.executor import (  # noqa: E402
    LOST_WORKER_TIMEOUT,
    Backend,
    SweepError,
    nannies_kept,
    open_backend,
    parse_cluster,
)
from deploy.experiments.horizon import run_horizon  # noqa: E402
from deploy.experiments.uav import run_uav_experiment  # noqa: E402

# The small sweep: 2 planners, 2 tq, 3 seeds, 60 ticks (12 runs, a few seconds serially).
PLANNERS = ("random", "vpm")
TQS = (10, 15)
SEEDS = 3
TICKS = 60
SWEEP = ["--planners", ",".join(PLANNERS), "--tq", "10,15", "--seeds", "3", "--ticks", "60"]
N_RUNS = len(PLANNERS) * len(TQS) * SEEDS


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> bytes:
    """horizon.csv of the small sweep run serially, in this process."""
    out = tmp_path_factory.mktemp("serial")
    run_horizon(out, "paper-ugv", SEEDS, TQS, PLANNERS, TICKS, workers=1, progress=False)
    return (out / "horizon.csv").read_bytes()


@pytest.fixture(scope="module")
def dask_cluster():
    """A 2-worker LocalCluster on loopback, shared by the tests that point --cluster at an
    address; closed whatever happens."""
    # The kill tests remove the same worker names again and again: without nannies_kept, a
    # LocalCluster's check left over from one kill can fall while a nanny restarts from a later
    # one, and the cluster stays a worker short.
    with nannies_kept():
        cluster = LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.CRITICAL,
        )
        client = None
        try:
            client = Client(cluster, set_as_default=False)
            yield cluster, client
        finally:
            if client is not None:
                client.close()
            cluster.close()


@pytest.mark.timeout(120)
def test_local_cluster_and_pool_give_the_serial_csv(reference, tmp_path, capsys):
    # The CLI's own --cluster local:2 (a LocalCluster started and closed for the sweep).
    out = tmp_path / "cluster"
    argv = ["experiment", "horizon", *SWEEP, "--cluster", "local:2", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    assert (out / "horizon.csv").read_bytes() == reference
    assert (out / "horizon.md").is_file() and (out / "horizon.png").is_file()
    workers = {r["worker"] for r in _rows(out / "horizon-timing.csv")}
    assert len(workers) == 2 and all(w.startswith("worker tcp://127.0.0.1:") for w in workers)
    # And the local process pool (--workers).
    pool = tmp_path / "pool"
    run_horizon(pool, "paper-ugv", SEEDS, TQS, PLANNERS, TICKS, workers=2, progress=False)
    assert (pool / "horizon.csv").read_bytes() == reference


@pytest.mark.timeout(60)
def test_local_cluster_keeps_its_nannies_for_the_sweep_only():
    # A sweep's own LocalCluster must not close a nanny that is restarting its worker (see the
    # dask_cluster fixture): the timeout that would is put off while the sweep's backend is open,
    # and the user's own Dask setting is back after it. (Before the tests that start the module's
    # cluster, whose scheduler holds port 8787, which this one would ask for, with a warning.)
    key = LOST_WORKER_TIMEOUT
    with dask.config.set({key: "17s"}):  # the user's, not the default nor the fixture's
        with open_backend(Backend(cluster="local:1"), shared=None) as runner:
            assert dask.config.get(key) == "1h"
            assert len(runner.client.scheduler_info()["workers"]) == 1
        assert dask.config.get(key) == "17s"


@pytest.mark.timeout(120)
def test_worker_killed_mid_episode_is_retried_elsewhere(reference, dask_cluster, tmp_path):
    cluster, client = dask_cluster
    out = tmp_path / "killed"
    result: dict = {}

    def sweep() -> None:
        try:
            result["rows"] = run_horizon(
                out,
                "paper-ugv",
                SEEDS,
                TQS,
                PLANNERS,
                TICKS,
                progress=False,
                cluster=cluster.scheduler_address,
            )
        except BaseException as e:  # reported by the assertions below
            result["error"] = e

    pids = client.run(os.getpid)
    thread = threading.Thread(target=sweep)
    thread.start()
    try:
        # Wait for a worker to start a vpm run (index >= 6; its first takes over a second, so
        # the kill lands mid-episode), then kill that worker's process outright.
        victim = index = None
        deadline = time.monotonic() + 60
        while victim is None and time.monotonic() < deadline and thread.is_alive():
            for worker, keys in client.processing().items():
                for key in map(str, keys):
                    parts = key.split("-")
                    if parts[:2] == ["horizon", "episode"] and int(parts[2]) >= 6:
                        victim, index = worker, int(parts[2])
            time.sleep(0.01)
        assert victim is not None, "no worker ever ran a vpm episode"
        os.kill(pids[victim], signal.SIGKILL)
        done_at_kill = {(r["planner"], r["tq"], r["seed"]) for r in _rows(out / "horizon.csv")}
    finally:
        thread.join(timeout=90)
    assert not thread.is_alive()
    assert "error" not in result, result.get("error")
    assert (out / "horizon.csv").read_bytes() == reference
    planner, tq, seed = PLANNERS[index // 6], TQS[index // 3 % 2], index % 3
    key = (planner, str(tq), str(seed))
    assert key not in done_at_kill  # it was still running when its worker died ...
    ran = [
        r for r in _rows(out / "horizon-timing.csv") if (r["planner"], r["tq"], r["seed"]) == key
    ]
    assert len(ran) == 1 and victim not in ran[0]["worker"]  # ... and ran again on another


@pytest.mark.timeout(120)
def test_resume_runs_only_the_missing_episodes(reference, dask_cluster, tmp_path, capsys):
    cluster, _ = dask_cluster
    out = tmp_path / "resumed"
    csv_path = out / "horizon.csv"
    # A serial sweep in its own process, killed (as a lost node or job limit would) mid-sweep.
    argv = ["experiment", "horizon", *SWEEP, "--workers", "1", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(
        [*vpm_command(), *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.exists() and len(csv_path.read_bytes().splitlines()) >= 1 + 3:
                break
            time.sleep(0.01)
    finally:
        proc.kill()
        proc.wait()
    done = _rows(csv_path)
    assert 3 <= len(done) < N_RUNS, "the sweep was not interrupted mid-way"
    timed_before = len(_rows(out / "horizon-timing.csv"))
    assert not (out / "horizon.md").exists()

    # Resumed on the cluster: the missing runs only, and the same file as an uninterrupted run.
    capsys.readouterr()
    resume = ["experiment", "horizon", *SWEEP, "--resume", str(out), "--no-progress"]
    assert main([*resume, "--cluster", cluster.scheduler_address]) == 0
    err = capsys.readouterr().err
    assert f"{len(done)} of {N_RUNS} episodes done, {N_RUNS - len(done)} to run" in err
    assert csv_path.read_bytes() == reference
    assert len(_rows(out / "horizon-timing.csv")) == timed_before + N_RUNS - len(done)

    # Resuming a finished sweep runs nothing and changes nothing.
    assert main([*resume, "--workers", "1"]) == 0
    assert csv_path.read_bytes() == reference
    assert len(_rows(out / "horizon-timing.csv")) == timed_before + N_RUNS - len(done)


@pytest.mark.timeout(60)
def test_resume_keeps_whole_rows_and_refuses_other_settings(tmp_path, capsys):
    small = ["--planners", "random", "--tq", "10", "--seeds", "3", "--ticks", "8", "--no-progress"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["experiment", "horizon", *small, "--workers", "1", "--out", str(full)]) == 0
    assert main(["experiment", "horizon", *small, "--workers", "1", "--out", str(cut)]) == 0
    # A crash mid-write: the last row cut short (its number still parses, so it must not count).
    data = (cut / "horizon.csv").read_bytes()
    (cut / "horizon.csv").write_bytes(data[: len(data) - 6])
    capsys.readouterr()
    assert main(["experiment", "horizon", *small, "--workers", "1", "--resume", str(cut)]) == 0
    assert "2 of 3 episodes done, 1 to run" in capsys.readouterr().err
    assert (cut / "horizon.csv").read_bytes() == (full / "horizon.csv").read_bytes()
    # A power cut: the last row cut short and a zeroed block after it (no newline: left out too).
    (cut / "horizon.csv").write_bytes(data[: len(data) - 6] + b"\x00" * 4096)
    assert main(["experiment", "horizon", *small, "--workers", "1", "--resume", str(cut)]) == 0
    assert "2 of 3 episodes done, 1 to run" in capsys.readouterr().err
    assert (cut / "horizon.csv").read_bytes() == (full / "horizon.csv").read_bytes()
    # Other settings than the sweep in the folder had: refused, naming the setting.
    other = [*small[:-2], "12", "--no-progress"]  # --ticks 12
    assert main(["experiment", "horizon", *other, "--resume", str(cut)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ticks=8" in err and "ticks=12" in err
    assert (cut / "horizon.csv").read_bytes() == (full / "horizon.csv").read_bytes()


@pytest.mark.timeout(30)
def test_unreachable_scheduler_is_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as s:  # a loopback port that nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "never"
    address = f"tcp://127.0.0.1:{port}"
    argv = ["experiment", "horizon", *SWEEP, "--out", str(out), "--no-progress"]
    t0 = time.monotonic()
    assert main([*argv, "--cluster", address, "--connect-timeout", "2"]) == 2
    assert time.monotonic() - t0 < 15
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("vpm: error: --cluster") and address in err and "2 s" in err
    assert not out.exists()  # nothing written, so an earlier sweep there would be untouched


PLUGIN = '''
class Broken:
    """A plug-in planner that fails the same way on every run."""

    def __init__(self, ctx, rng):
        self.name = ctx.name

    def step(self, obs):
        raise RuntimeError("broken on purpose")

    def telemetry(self):
        return None
'''


@pytest.mark.timeout(60)
def test_plugin_missing_on_the_workers_names_worker_and_module(dask_cluster, tmp_path, capsys):
    cluster, _ = dask_cluster
    # Importable here (the driver), not where the workers run.
    (tmp_path / "vpm_lab_only_planner.py").write_text(textwrap.dedent(PLUGIN))
    sys.path.insert(0, str(tmp_path))
    try:
        planners = "random,vpm_lab_only_planner:Broken"
        argv = ["experiment", "horizon", "--planners", planners, "--tq", "10", "--seeds", "1"]
        rc = main([*argv, "--ticks", "5", "--out", str(tmp_path / "o"), "--no-progress",
                   "--cluster", cluster.scheduler_address])  # fmt: skip
    finally:
        sys.path.remove(str(tmp_path))
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "worker tcp://127.0.0.1:" in err and "cannot import plug-in module" in err
    assert "'vpm_lab_only_planner'" in err and "No module named" in err


@pytest.mark.timeout(60)
def test_plugin_that_fails_stops_the_sweep_once(dask_cluster, tmp_path, capsys):
    cluster, client = dask_cluster
    path = tmp_path / "vpm_broken_planner.py"
    path.write_text(textwrap.dedent(PLUGIN))
    client.upload_file(str(path))  # importable on every worker
    argv = ["experiment", "horizon", "--planners", "vpm_broken_planner:Broken", "--tq", "10"]
    out = tmp_path / "o"
    t0 = time.monotonic()
    rc = main([*argv, "--seeds", "2", "--ticks", "5", "--out", str(out), "--no-progress",
               "--cluster", cluster.scheduler_address])  # fmt: skip
    assert rc == 2 and time.monotonic() - t0 < 30  # failed, not retried on and on
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "episode planner=vpm_broken_planner:Broken tq=10 seed=" in err and "paper-ugv" in err
    assert "RuntimeError: broken on purpose" in err and "worker tcp://127.0.0.1:" in err
    assert "broken on purpose" in (out / "horizon-error.txt").read_text()  # the traceback


CRASHER = """
import os
import signal


def Crasher(ctx, rng):
    os.kill(os.getpid(), signal.SIGKILL)  # takes down whichever worker builds it
"""


@pytest.mark.timeout(90)
def test_episode_that_kills_every_worker_is_given_up(dask_cluster, tmp_path, capsys):
    cluster, client = dask_cluster
    path = tmp_path / "vpm_crashing_planner.py"
    path.write_text(CRASHER)
    client.upload_file(str(path))
    argv = ["experiment", "horizon", "--planners", "vpm_crashing_planner:Crasher", "--tq", "10"]
    rc = main([*argv, "--seeds", "1", "--ticks", "5", "--out", str(tmp_path / "o"),
               "--no-progress", "--cluster", cluster.scheduler_address])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "planner=vpm_crashing_planner:Crasher tq=10 seed=0" in err
    assert "killed every worker that ran it" in err
    client.wait_for_workers(2, timeout=60)  # the nannies bring the cluster back


@pytest.mark.timeout(120)
def test_uav_sweep_on_the_cluster_gives_the_serial_csv(dask_cluster, tmp_path):
    cluster, _ = dask_cluster
    small = dict(policies=("random", "greedy"), obstacles=(10,), ugvs=(2,), episode_ticks=20)
    run_uav_experiment(tmp_path / "serial", 2, 1, progress=False, **small)
    run_uav_experiment(
        tmp_path / "cluster", 2, progress=False, cluster=cluster.scheduler_address, **small
    )
    serial = (tmp_path / "serial" / "uav.csv").read_bytes()
    assert serial == (tmp_path / "cluster" / "uav.csv").read_bytes()
    assert b"wall_s" not in serial  # timings vary run to run: they live in uav-timing.csv
    assert len(_rows(tmp_path / "cluster" / "uav-timing.csv")) == 8


@pytest.mark.parametrize(
    ("text", "parsed"),
    [
        ("local", "local"),
        ("local:3", "local:3"),
        ("tcp://10.0.0.5:8786", "tcp://10.0.0.5:8786"),
        ("tls://sched.lab:8786", "tls://sched.lab:8786"),
        ("sched.lab:8786", "tcp://sched.lab:8786"),
    ],
)
def test_cluster_addresses(text, parsed):
    assert parse_cluster(text) == parsed


@pytest.mark.parametrize("text", ["local:0", "local:x", "sched.lab", "", "tcp:/x"])
def test_bad_cluster_addresses(text):
    with pytest.raises(SweepError, match="--cluster"):
        parse_cluster(text)
