"""`--seed-start K`: experiments on seeds K.., so figures can be rerun on seeds nothing was tuned on."""

from __future__ import annotations

import csv

import pytest

from deploy.cli import main
from deploy.experiments.horizon import horizon_sweep, markdown_table, seed_range, summarise
from deploy.experiments.uav import markdown, tasks
from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

SMALL = ["map.rows=20", "map.cols=20", "map.obstacles=2", "ugv.count=2"]


def test_sweeps_take_the_seeds_from_the_start_given():
    sweep = horizon_sweep(seeds=3, tqs=(10,), planners=("vpm",), extra=SMALL, seed_start=10)
    assert [job["seed"] for job in sweep.jobs] == [10, 11, 12]
    jobs = tasks(2, ("random",), (10,), (2,), seed_start=5)
    assert {job["seed"] for job in jobs} == {5, 6}


def test_the_tables_say_which_seeds_they_are_over():
    rows = [{"planner": "vpm", "tq": 10, "seed": s, "avg_latency": 0.5 + s / 100} for s in (4, 5)]
    assert seed_range(rows) == "4..5"
    assert seed_range([*rows, {**rows[0], "seed": 9}]) == "4,5,9"
    assert "over 2 seeds, seeds 4..5;" in markdown_table(summarise(rows), seed_range(rows))
    assert "seeds 50..99;" in markdown({}, ("random",), 50, 50)


@pytest.mark.timeout(300)
def test_experiment_horizon_from_seed_k_runs_the_scenario_at_those_seeds(tmp_path, capsys):
    out = tmp_path / "h"
    args = ["experiment", "horizon", "--seeds", "2", "--seed-start", "7", "--tq", "10",
            "--planners", "vpm-o", "--ticks", "12", "--workers", "1", "--no-progress",
            "--out", str(out), *(a for s in SMALL for a in ("--set", s))]  # fmt: skip
    assert main(args) == 0
    rows = list(csv.DictReader((out / "horizon.csv").open()))
    assert [int(r["seed"]) for r in rows] == [7, 8]
    sc = load_scenario(
        "paper-ugv", [*SMALL, "uav.enabled=false", "ticks=12", 'ugv.planner="vpm-o"', "seed=7"]
    )
    assert float(rows[0]["avg_latency"]) == run_inprocess(sc, None, progress=False)["avg_latency"]
    assert "seeds 7..8" in capsys.readouterr().out
