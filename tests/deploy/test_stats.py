"""deploy/experiments/stats.py: one Student t interval for every experiment, and its figures."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from deploy.experiments import horizon, uav
from deploy.experiments.stats import mean_ci, t_quantile

# Two-sided Student t quantiles from the published tables.
KNOWN = [
    (1, 0.95, 12.706),
    (2, 0.95, 4.303),
    (3, 0.95, 3.182),
    (5, 0.95, 2.571),
    (9, 0.95, 2.262),
    (10, 0.95, 2.228),
    (29, 0.95, 2.045),
    (100, 0.95, 1.984),
    (1000, 0.95, 1.962),
    (10, 0.99, 3.169),
    (4, 0.90, 2.132),
]


@pytest.mark.parametrize(("dof", "confidence", "t"), KNOWN)
def test_t_quantile_matches_the_tables(dof, confidence, t):
    assert t_quantile(dof, confidence) == pytest.approx(t, abs=6e-4)


def test_t_quantile_without_degrees_of_freedom_is_nan():
    assert math.isnan(t_quantile(0))
    with pytest.raises(ValueError, match="confidence"):
        t_quantile(3, 1.0)


def test_mean_ci():
    mean, half = mean_ci([1.0, 2.0, 3.0, 4.0])
    # sd = 1.291, t(3) = 3.182: 3.182 * 1.291 / 2
    assert mean == 2.5 and half == pytest.approx(2.054, abs=1e-3)
    mean, half = mean_ci([7.0])
    assert mean == 7.0 and math.isnan(half)


def test_both_experiments_use_the_same_interval():
    values = [0.61, 0.64, 0.60]
    rows_h = [{"planner": "vpm", "tq": 10, "avg_latency": v} for v in values]
    rows_u = [{"figure": "fig8", "obstacles": 10, "n_ugvs": 4, "policy": "greedy",
               "episodic_reward": v} for v in values]  # fmt: skip
    expected = (*mean_ci(values), 3)
    assert horizon.summarise(rows_h) == {("vpm", 10): expected}
    assert uav.summarise(rows_u) == {("fig8", 10, "greedy"): expected}


def test_figures_are_drawn_without_pyplot(tmp_path):
    # In a process of its own: another test may have imported pyplot into this one.
    script = f"""
import sys
from pathlib import Path
from deploy.experiments import horizon, train_uav, uav
out = Path({str(tmp_path)!r})
horizon.plot({{("vpm", 10): (0.6, 0.01, 3), ("vpm", 15): (0.59, 0.02, 3)}}, out / "h.png")
uav.plot({{("fig8", 10, "greedy"): (5.0, 1.0, 3), ("fig9", 4, "greedy"): (6.0, 1.0, 3)}},
         ("greedy",), out / "u.png")
(out / "p.csv").write_text("global_step,episodic_reward\\n1,0.5\\n2,0.7\\n")
train_uav.plot_learning_curve(out / "p.csv", out / "t.png", {{"greedy": 0.6}})
assert "matplotlib.pyplot" not in sys.modules
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert all((tmp_path / name).stat().st_size > 0 for name in ("h.png", "u.png", "t.png"))
