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
    ((), "220b75eeef929c551a9b1dfe59cac7b006cf3a7215eef1b017977a71e03229f4"),
    (("ugv.rollout=false",), "eb1ac586a4b404c8a4356db2123316b182a3b35d22940ad4e5cbf3c9114eed29"),
    (('ugv.planner="vpm-o"',), "4fb27dd98fad022c7728ed588e17cd9be088eea3c71989c2c792e2ddfb0b0347"),
]


@pytest.mark.parametrize("sets,digest", PINNED)
def test_paper_ugv_seed_0_latency_per_tick_is_pinned(sets, digest):
    sc = load_scenario("paper-ugv", ["ticks=60", *sets])
    summary = run_inprocess(sc, None, progress=False, record=False)
    got = np.asarray(summary["latency_per_tick"], dtype=np.float64).tobytes()
    assert hashlib.sha256(got).hexdigest() == digest
