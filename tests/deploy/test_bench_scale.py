"""`vpm bench scale` run small: every figure is there and the two runs agree."""

from __future__ import annotations

import pytest


@pytest.mark.timeout(300)
def test_bench_scale_smoke():
    from deploy.bench.scale import bench_scale

    small = ["ugv.count=3", "map.rows=40", "map.cols=40", "map.obstacles=5"]
    figures = bench_scale(ticks=5, overrides=small)
    assert figures["same_latency"] is True
    # UGVs, the UAV; world, coordinator, supervisor, zygote
    assert figures["processes"] == 3 + 1 + 4
    for key in ("inprocess_ticks_s", "distributed_ticks_s", "distributed_startup_s",
                "agent_rss_mb_peak_max", "world_ms_per_tick", "zygote_prepare_s"):  # fmt: skip
        assert figures[key] is not None and figures[key] > 0, key
    assert len(figures["world_costliest_ms_per_tick"]) > 0
