"""`vpm bench shm` run small: both ways deliver every payload whole, and every figure is there."""

from __future__ import annotations

import pytest


@pytest.mark.timeout(120)
def test_bench_shm_smoke():
    from deploy.bench.shm import bench_shm

    figures = bench_shm(rounds=3, sizes=(3_000, 300_000))  # raises if a payload comes short
    ways = ["plain"] if isinstance(figures["shm"], str) else ["plain", "shm"]
    for way in ways:
        assert set(figures[way]) == {"3000", "300000"}
        for size in figures[way].values():
            assert size["round_trip_us"] > 0 and size["sender_cpu_us"] >= 0
    if ways == ["plain"]:
        pytest.skip(f"no shared memory here: {figures['shm']}")
    assert set(figures["shm_over_plain_round_trip"]) == {"3000", "300000"}
