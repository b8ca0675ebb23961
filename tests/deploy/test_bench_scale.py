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
    assert set(figures["met"]) == set(figures["targets"])
    assert figures["met"]["inprocess_ticks_s"] is (figures["inprocess_ticks_s"] >= 10)
    assert figures["met"]["agent_pss_mb_peak_max"] is (figures["agent_pss_mb_peak_max"] <= 150)


def test_a_target_is_met_from_below_for_a_floor_and_unknown_without_its_figure():
    from deploy.bench import met

    figures = {"ticks_s": 4.0, "ms": 1.5, "median": 1.2, "own": 1.6}
    targets = {"ticks_s": 5.0, "ms": 2.0, "ratio": 1.3, "gone": 1.0}
    got = met(figures, targets, floors=("ticks_s",), judged={"ratio": "median"})
    assert got == {"ticks_s": False, "ms": True, "ratio": True, "gone": None}
