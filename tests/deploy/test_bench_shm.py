"""`vpm bench shm` run small: every way delivers every payload whole, the way with shared memory
off never uses it and the way with the sender's own buffer always does."""

from __future__ import annotations

import pytest


@pytest.mark.timeout(120)
def test_bench_shm_smoke():
    from deploy.bench.shm import WAYS, bench_shm

    figures = bench_shm(rounds=3, sizes=(3_000, 300_000))  # raises if a payload comes short
    ways = [w for w in WAYS if isinstance(figures[w], dict)]
    assert "off" in ways
    for way in ways:
        assert set(figures[way]) == {"3000", "300000"}
        for size in figures[way].values():
            assert size["round_trip_us"] > 0 and size["sender_cpu_us"] >= 0
    assert all(f["through_shm"] == 0 for f in figures["off"].values())
    if "buffer" not in ways:
        pytest.skip(f"no shared memory here: {figures['buffer']}")
    assert all(f["through_shm"] == 1 for f in figures["buffer"].values())
    assert set(figures["round_trip_over_off"]) == set(ways) - {"off"}
