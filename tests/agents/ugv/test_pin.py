"""A short paper-ugv run, pinned to the bit: refactors of the planner must not change a result.

The digest is sha256 of the float64 bytes of `latency_per_tick`, taken before the reshaping of
issue 16, and again when the simulations' RRT samples came to be drawn for the simulated robots
alone (agents/ugv/planner.py simulation_samples), which changed the random numbers of every VPM
round. A change meant to alter behaviour updates it, and says so in its commit.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

PINNED = [  # (overrides on top of ticks=60, digest)
    ((), "74f0790feb722a37a26966bc9296b000cf0ed237cb5424e6537059d16bf9eb23"),
    (("ugv.rollout=false",), "b7f152ede39e661ddfef78300dfcd8f12b672a1a21c774d6832c73d8bc3c3655"),
    (('ugv.planner="vpm-o"',), "4fb27dd98fad022c7728ed588e17cd9be088eea3c71989c2c792e2ddfb0b0347"),
]


@pytest.mark.parametrize("sets,digest", PINNED)
def test_paper_ugv_seed_0_latency_per_tick_is_pinned(sets, digest):
    sc = load_scenario("paper-ugv", ["ticks=60", *sets])
    summary = run_inprocess(sc, None, progress=False, record=False)
    got = np.asarray(summary["latency_per_tick"], dtype=np.float64).tobytes()
    assert hashlib.sha256(got).hexdigest() == digest
