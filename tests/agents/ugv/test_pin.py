"""A short paper-ugv run, pinned to the bit: refactors of the planner must not change a result.

The digest is sha256 of the float64 bytes of `latency_per_tick`, taken before the reshaping of
issue 16. A change meant to alter behaviour updates it, and says so in its commit.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

PINNED = [  # (overrides on top of ticks=60, digest)
    ((), "1db4b2ce67d62efddfce59f00e27e44c177ad170c3ebc8474b1edfc4785c1ffa"),
    (("ugv.rollout=false",), "0eda977891a99f1a4b7698f93ef614b72c2068873d6ba89db0026fb1b9055eae"),
    (('ugv.planner="vpm-o"',), "4fb27dd98fad022c7728ed588e17cd9be088eea3c71989c2c792e2ddfb0b0347"),
]


@pytest.mark.parametrize("sets,digest", PINNED)
def test_paper_ugv_seed_0_latency_per_tick_is_pinned(sets, digest):
    sc = load_scenario("paper-ugv", ["ticks=60", *sets])
    summary = run_inprocess(sc, None, progress=False, record=False)
    got = np.asarray(summary["latency_per_tick"], dtype=np.float64).tobytes()
    assert hashlib.sha256(got).hexdigest() == digest
