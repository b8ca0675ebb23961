"""Plug-in UGV planners: `ugv.planner = "module:factory"`, in-process and distributed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from deploy.cli import main
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import ScenarioError, load_scenario
from deploy.scenario.plugins import load_factory
from deploy.scenario.team import build_team, make_agent

EXAMPLE = "agents.ugv.examples:GreedyLatencyUGV"
SMALL = ["map.rows=24", "map.cols=24", "map.obstacles=3", "ugv.count=3", "ticks=40"]

# A user's planner in a module of their own: walks east until it cannot, then west, and so on.
USER_MODULE = """
from comms.messages import Beacon, Command, Envelope, Telemetry
from world.grid import apply_move

EAST, WEST = 3, 4


class Pendulum:
    def __init__(self, ctx, rng):
        self.name = ctx.name
        self.occupancy = ctx.occupancy
        self.move = EAST if rng.random() < 0.5 else WEST
        self.tick = 0

    def step(self, obs):
        self.tick = obs.tick
        if apply_move(self.occupancy, obs.position, self.move) == obs.position:
            self.move = WEST if self.move == EAST else EAST
        beacon = Envelope(self.name, obs.tick, Beacon(obs.position))
        return Command(self.name, obs.tick, (self.move,), (beacon,))

    def telemetry(self):
        return Telemetry(self.name, self.tick)


def one_argument(ctx):
    return Pendulum(ctx, None)


def nameless(ctx, rng):
    agent = Pendulum(ctx, rng)
    agent.name = "someone-else"
    return agent


class Scribbler(Pendulum):  # its plan is not a list of (row, col) cells
    def telemetry(self):
        import numpy as np

        return Telemetry(self.name, self.tick, path=np.zeros((3, 3), np.int32))


class Leaper(Pendulum):  # moves past the five there are, from tick 5
    def step(self, obs):
        command = super().step(obs)
        return Command(self.name, obs.tick, (7,)) if obs.tick >= 5 else command


class Setter(Pendulum):  # its moves are a set, which msgpack cannot encode
    def step(self, obs):
        return Command(self.name, obs.tick, {super().step(obs).moves[0]})


class Laggard(Pendulum):  # answers for the tick before, from tick 5
    def step(self, obs):
        command = super().step(obs)
        return Command(self.name, obs.tick - 1, command.moves) if obs.tick >= 5 else command


class Mute(Pendulum):  # its telemetry is not a Telemetry
    def telemetry(self):
        return None


class Sprinter(Pendulum):  # two moves a tick, from tick 5, at ugv.speed 1
    def step(self, obs):
        command = super().step(obs)
        return Command(self.name, obs.tick, command.moves * 2) if obs.tick >= 5 else command


class Forger(Pendulum):  # radios a beacon in a teammate's name, from tick 5
    def step(self, obs):
        command = super().step(obs)
        if obs.tick < 5:
            return command
        forged = Envelope("ugv-9", obs.tick, Beacon(obs.position))
        return Command(self.name, obs.tick, command.moves, (forged,))
"""

# What each faulty planner above is stopped with, in-process and distributed alike.
REFUSED = [
    ("Scribbler", "ugv-0, tick 0: its Telemetry is refused: Telemetry: path and particles"),
    ("Leaper", "ugv-0, tick 5: its Command is refused: Command.moves: expected an integer"),
    ("Setter", "ugv-0, tick 0: its Command cannot be encoded: TypeError: can not serialize"),
    ("Laggard", "ugv-0, tick 5: its Command is for ugv-0 at tick 4"),
    ("Mute", "ugv-0, tick 0: it gave a NoneType, not a Telemetry"),
    ("Sprinter", "ugv-0, tick 5: its Command has 2 moves, and ugv-0 makes at most 1 a tick"),
    ("Forger", "ugv-0, tick 5: its outbox holds an envelope from ugv-9 at tick 5"),
]


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """`user_planner` importable here and in every process a run starts."""
    (tmp_path / "user_planner.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    yield "user_planner"
    sys.modules.pop("user_planner", None)


@pytest.mark.parametrize("spec", ["user.mod", "a:b:c", "1x:Y", "mod:", ":Y", "mod:a.b"])
def test_malformed_specs_are_scenario_errors(spec, capsys):
    assert main(["check", "paper-ugv", "--set", f'ugv.planner="{spec}"']) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ugv.planner" in err and "module:factory" in err


@pytest.mark.parametrize(
    ("spec", "says"),
    [("no_such_module_here:Planner", "cannot import"), ("agents.ugv.examples:Nope", "no callable")],
)
def test_unimportable_planner_fails_check_in_one_line(spec, says, capsys):
    assert main(["check", "paper-ugv", "--set", f'ugv.planner="{spec}"']) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ugv.planner" in err and says in err


def test_check_names_the_plugin_and_its_file(capsys):
    assert main(["check", "paper-ugv", "--set", f'ugv.planner="{EXAMPLE}"']) == 0
    out = capsys.readouterr().out
    assert "plug-in" in out and "examples.py" in out


def test_agent_with_the_wrong_name_is_refused(user_module):
    sc = load_scenario("paper-ugv", [*SMALL, f'ugv.planner="{user_module}:nameless"'])
    with pytest.raises(ScenarioError, match="name == 'ugv-0'"):
        make_agent(build_team(sc), "ugv-0")


def test_example_planner_runs_deterministically_and_patrols():
    sc = load_scenario("paper-ugv", [*SMALL, f'ugv.planner="{EXAMPLE}"', "uav.enabled=false"])
    first = run_inprocess(sc, None, progress=False, record=False)
    again = run_inprocess(sc, None, progress=False, record=False)
    assert first["latency_per_tick"] == again["latency_per_tick"]
    # It sees new ground: far below staying put (latency at l_max nearly everywhere unseen).
    still = load_scenario("paper-ugv", [*SMALL, 'ugv.planner="stay"', "uav.enabled=false"])
    stay = run_inprocess(still, None, progress=False, record=False)
    assert first["avg_latency"] < stay["avg_latency"]


@pytest.mark.timeout(240)
def test_user_planner_distributed_equals_in_process(user_module, tmp_path):
    from deploy.runtime.distributed import run_distributed

    sc = load_scenario("paper-ugv", [*SMALL, f'ugv.planner="{user_module}:Pendulum"'])
    local = run_inprocess(sc, None, progress=False, record=False)
    dist = run_distributed(sc, tmp_path / "run", progress=False)
    assert dist["latency_per_tick"] == local["latency_per_tick"]
    assert dist["restarts"] == 0
    assert np.isfinite(dist["avg_latency"])


@pytest.mark.parametrize(("factory", "says"), REFUSED)
def test_in_process_what_the_wire_refuses_stops_the_run_in_one_line(
    user_module, factory, says, tmp_path, capsys
):
    """In-process, where a plug-in is tried first, the run stops with the agent, the tick and
    what is wrong, not numpy's error from deep in the recorder (telemetry), the codec's with no
    agent named or msgpack's traceback (a command), nor a robot that silently stays."""
    args = ["run", "paper-ugv", "--inprocess", "--no-progress", "--out", str(tmp_path / "o")]
    sets = [*SMALL, f'ugv.planner="{user_module}:{factory}"', "uav.enabled=false"]
    assert main([*args, *(a for s in sets for a in ("--set", s))]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"vpm: error: {says}"), err


def test_factory_that_raises_is_one_scenario_error(user_module):
    sc = load_scenario("paper-ugv", [*SMALL, f'ugv.planner="{user_module}:one_argument"'])
    with pytest.raises(ScenarioError, match="building ugv-0 failed: TypeError") as info:
        make_agent(build_team(sc), "ugv-0")
    assert len(str(info.value).splitlines()) == 1


def test_plugin_gets_copies_not_the_worlds_arrays():
    from deploy.scenario.team import _make_plugin

    team = build_team(load_scenario("paper-ugv", [*SMALL, f'ugv.planner="{EXAMPLE}"']))
    agent = _make_plugin(team, "ugv-0", 0, np.random.default_rng(0))
    assert agent.occupancy is not team.occupancy and not agent.occupancy.flags.writeable
    assert agent.table is not team.table and agent.table.masks is not team.table.masks


@pytest.fixture
def in_empty_dir(tmp_path, monkeypatch):
    """The working directory is an empty folder; what a test imports from it is forgotten after."""
    monkeypatch.chdir(tmp_path)
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        if name.split(".")[0] in ("cwd_planner", "cwd_pkg"):
            del sys.modules[name]


def test_plugin_from_the_working_directory_leaves_sys_path_alone(in_empty_dir):
    (in_empty_dir / "cwd_planner.py").write_text(textwrap.dedent(USER_MODULE))
    path = list(sys.path)
    sc = load_scenario("paper-ugv", [*SMALL, 'ugv.planner="cwd_planner:Pendulum"'])
    factory = load_factory(sc)
    assert sys.path == path
    assert factory.__module__ == "cwd_planner"
    assert Path(sys.modules["cwd_planner"].__file__) == in_empty_dir / "cwd_planner.py"


def test_plugin_package_in_the_working_directory_imports_its_own_modules(in_empty_dir):
    package = in_empty_dir / "cwd_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "walk.py").write_text(textwrap.dedent(USER_MODULE))
    (package / "planners.py").write_text("from .walk import Pendulum\n")
    path = list(sys.path)
    sc = load_scenario("paper-ugv", [*SMALL, 'ugv.planner="cwd_pkg.planners:Pendulum"'])
    agent = make_agent(build_team(sc), "ugv-0")
    assert sys.path == path
    assert type(agent).__module__ == "cwd_pkg.walk"


def _cli(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("vpm")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["RERUN_ANALYTICS"] = "0"
    return subprocess.run(
        [*command, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=env
    )


def test_module_in_the_working_directory_is_found_by_the_vpm_command(tmp_path):
    (tmp_path / "my_planner_here.py").write_text(textwrap.dedent(USER_MODULE))
    done = _cli(tmp_path, "check", "paper-ugv", "--set", 'ugv.planner="my_planner_here:Pendulum"')
    assert done.returncode == 0, done.stderr
    assert str(tmp_path / "my_planner_here.py") in done.stdout


def test_distributed_run_with_a_bad_plugin_is_a_scenario_error(tmp_path):
    done = _cli(tmp_path, "run", "--no-progress", "--out", str(tmp_path / "run"), "--set",
                'ugv.planner="no_such_planner_module:P"')  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "ugv.planner" in done.stderr and "--listen" not in done.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("factory", "says"), REFUSED)
def test_distributed_what_the_wire_refuses_stops_the_run_in_one_line(
    user_module, factory, says, tmp_path, capsys
):
    """The same, distributed: the plug-in's process checks its output as the world and the
    coordinator would decode it, and the run stops at once. The world drops a command it
    refuses, and waited for another that never came (120 s a tick); a command that cannot be
    encoded crashed the agent at every restart."""
    args = ["run", "paper-ugv", "--no-progress", "--out", str(tmp_path / "o")]
    # One UGV: with three, each fails at the same tick, and whichever exits first is named.
    sets = [*SMALL, "ugv.count=1", f'ugv.planner="{user_module}:{factory}"', "uav.enabled=false"]
    assert main([*args, *(a for s in sets for a in ("--set", s))]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"vpm: error: {says}"), err
    assert "(log: " in err and "restarting" not in err
