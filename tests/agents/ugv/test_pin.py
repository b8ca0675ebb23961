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
    ((), "d0a8afadf4ecaf70df46033d3db1a8aa8b81ac5892e9251a85873353232b127c"),
    (("ugv.rollout=false",), "3451853797d9408aef51123075be16b386d5d900e4035e4689c200a848d7ae2f"),
    (('ugv.planner="vpm-o"',), "4fb27dd98fad022c7728ed588e17cd9be088eea3c71989c2c792e2ddfb0b0347"),
]


@pytest.mark.parametrize("sets,digest", PINNED)
def test_paper_ugv_seed_0_latency_per_tick_is_pinned(sets, digest):
    sc = load_scenario("paper-ugv", ["ticks=60", *sets])
    summary = run_inprocess(sc, None, progress=False, record=False)
    got = np.asarray(summary["latency_per_tick"], dtype=np.float64).tobytes()
    assert hashlib.sha256(got).hexdigest() == digest
