"""The in-process runner: summary.json as docs/design.md (Run summary) says, and a valid Rerun
recording."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.runtime.local import run_inprocess
from deploy.scenario.config import load_scenario

os.environ.setdefault("RERUN_ANALYTICS", "0")


@pytest.mark.timeout(300)
def test_inprocess_run_writes_summary_and_recording(tmp_path):
    sc = load_scenario("paper-ugv", ["ticks=30", "map.rows=30", "map.cols=30", "map.obstacles=3"])
    summary = run_inprocess(sc, tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in (
        "scenario",
        "seed",
        "mode",
        "ticks",
        "avg_latency",
        "latency_per_tick",
        "messages",
        "deadline_misses",
        "restarts",
        "processes",
        "wall_s",
    ):
        assert key in on_disk
    assert on_disk["mode"] == "inprocess" and on_disk["ticks"] == 30
    assert len(on_disk["latency_per_tick"]) == 30
    assert on_disk["avg_latency"] == pytest.approx(sum(on_disk["latency_per_tick"]) / 30)
    msgs = on_disk["messages"]
    assert set(msgs) == {"sent", "delivered", "dropped_range", "dropped_other", "rejected_bad"}
    assert msgs["sent"] == msgs["delivered"] + msgs["dropped_range"] + msgs["dropped_other"]
    rrd = tmp_path / "run.rrd"
    rerun = str(Path(sys.executable).with_name("rerun"))  # this environment's, not PATH's
    verify = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    stats = subprocess.run(
        [rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120
    ).stdout
    for path in (
        "/world/occupancy",
        "/world/latency",
        "/ugv/0/trail",
        "/ugv/0/belief",
        "/uav/particles",
        "/uav/heatmap",
        "/uav/trail",
        "/metrics/avg_latency",
        "/metrics/belief_error",
    ):
        assert path in stats
