"""`vpm diff`: whether two runs are the same run, and if not, what differs."""

from __future__ import annotations

import json
import shutil

import pytest

from deploy.cli import main
from deploy.output.diff import results_differ

QUICK = ["--set", 'ugv.planner="random"', "--ticks", "20", "--inprocess", "--no-progress"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three in-process runs: two of seed 3 (the same run) and one of seed 4."""
    base = tmp_path_factory.mktemp("diff")
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        assert main(["run", *QUICK, "--seed", seed, "--out", str(base / name)]) == 0
    return base


@pytest.mark.timeout(180)
def test_the_same_run_twice_is_the_same(runs, capsys):
    assert main(["diff", str(runs / "a"), str(runs / "b")]) == 0
    assert capsys.readouterr().out.startswith("the same run: results bit-identical, recordings")
    # Two recordings alone: only they are compared, and the line says so.
    assert main(["diff", str(runs / "a" / "run.rrd"), str(runs / "b" / "run.rrd")]) == 0
    assert capsys.readouterr().out.startswith("the same run: recordings the same")


@pytest.mark.timeout(180)
def test_another_seed_is_another_run_and_says_where(runs, capsys):
    assert main(["diff", str(runs / "a"), str(runs / "c")]) == 1
    said = capsys.readouterr().out.splitlines()
    assert said[0] == "different runs:"
    assert any(line.startswith("  latency_per_tick differs from tick ") for line in said)
    assert any("/world/latency" in line for line in said if "recorded differently" in line)
    assert main(["diff", str(runs / "a"), str(runs / "c"), "--json"]) == 1
    found = json.loads(capsys.readouterr().out)
    assert found["same"] is False and found["results_compared"] is True
    assert "/metrics/avg_latency" in found["entities"]


@pytest.mark.timeout(180)
def test_what_cannot_be_compared_is_one_line_and_exit_code_2(runs, tmp_path, capsys):
    assert main(["diff", str(runs / "a"), str(tmp_path / "none")]) == 2
    assert "no such run folder or recording" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["diff", str(runs / "a"), str(empty)]) == 2
    assert "holds no run.rrd" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(runs / "a", broken)
    (broken / "run.rrd").write_bytes(b"not a recording")
    assert main(["diff", str(runs / "a"), str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vpm: error: rerun rrd ") and len(err.splitlines()) == 1


def test_results_are_compared_bit_for_bit():
    a = {"latency_per_tick": [0.5, 0.25, 0.125], "messages": {"sent": 3}}
    assert results_differ(a, dict(a)) == []
    nudged = {**a, "latency_per_tick": [0.5, 0.25 + 2**-52, 0.125]}
    assert results_differ(a, nudged) == [
        f"latency_per_tick differs from tick 2 on (0.25 against {0.25 + 2**-52!r}; at most 2.22e-16 apart)"
    ]
    longer = {**a, "latency_per_tick": [0.5, 0.25, 0.125, 1.0]}
    assert results_differ(a, longer) == ["latency_per_tick: 3 ticks against 4 (the first 3 equal)"]
    assert results_differ(a, {**a, "messages": {"sent": 4}}) == ["radio counts differ: sent"]
    assert results_differ(a, {"messages": {"sent": 3}}) == ["a summary has no latency_per_tick"]
