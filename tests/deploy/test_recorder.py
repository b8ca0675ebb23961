"""The recorder on its own: what each report and telemetry message becomes in the .rrd."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from comms.messages import Telemetry, TickReport
from deploy.output.recorder import Recorder, belief_error, latency_image


def _rrd(*args) -> str:
    rerun = Path(sys.executable).with_name("rerun")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    done = subprocess.run([rerun, "rrd", *map(str, args)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _report(tick: int, positions) -> TickReport:
    return TickReport(
        tick, 0.25 * tick, np.array(positions, np.int32), (1, 1), np.zeros((6, 6), np.uint8),
        (("ugv-0", "ugv-1"),), sent=tick, delivered=tick, dropped_range=0, dropped_other=0,
    )  # fmt: skip


def test_belief_error_is_the_mean_distance_to_the_other_robots():
    truth = np.array([[0, 0], [3, 4]])
    # ugv-0 believes itself at (0, 0) and ugv-1 at (0, 0) and (6, 8): 5 cells off on average;
    # its own row does not count.
    particles = np.array([[[9, 9], [9, 9]], [[0, 0], [6, 8]]])
    assert belief_error(Telemetry("ugv-0", 1, particles=particles), truth) == 5.0
    # The UAV tracks every UGV: both rows count.
    uav = belief_error(Telemetry("uav", 1, particles=particles), truth)
    assert uav == pytest.approx((np.hypot(9, 9) + 5.0) / 2)
    assert belief_error(Telemetry("uav", 1, belief_error=2.5), truth) == 2.5
    assert belief_error(Telemetry("ugv-0", 1), truth) == -1.0  # no position belief


def test_latency_image_greens_free_cells_and_reds_obstacles():
    occupancy = np.array([[False, True]])
    img = latency_image(np.array([[255, 0]], np.uint8), occupancy)
    assert img.tolist() == [[[0, 0, 0], [200, 30, 30]]]


def test_a_recording_holds_every_entity_once_a_tick(tmp_path):
    occupancy = np.zeros((6, 6), bool)
    occupancy[2, 2] = True
    rec = Recorder(tmp_path / "r.rrd", "run-r", occupancy, ["ugv-0", "ugv-1", "uav"], 2.0, 3)
    tel = [
        Telemetry("ugv-0", 0, 0.01, path=np.array([[0, 0], [0, 1]], np.int32),
                  particles=np.zeros((2, 4, 2), np.int32)),
        Telemetry("uav", 0, 0.002, particles=np.ones((2, 4, 2), np.int32),
                  weights=np.full(2, 0.5)),
    ]  # fmt: skip
    rec.log_tick(_report(1, [[0, 0], [5, 5]]), tel)
    rec.log_tick(_report(2, [[0, 1], [5, 5]]))  # ugv-1 held still: not logged again
    rec.close()
    _rrd("verify", tmp_path / "r.rrd")
    listing = _rrd("print", "-v", tmp_path / "r.rrd")

    def rows(entity: str, component: str) -> int:
        column = f"- {entity} - data columns: [{entity}@{component}"
        return sum(int(line.split(" with ")[1].split()[0]) for line in listing.splitlines()
                   if column in line)  # fmt: skip

    assert rows("/metrics/avg_latency", "Scalars") == 2
    assert rows("/world/latency", "Image") == 2
    assert rows("/ugv/0", "Points2D:positions") == 2 and rows("/ugv/1", "Points2D:positions") == 1
    assert rows("/ugv/0/plan", "LineStrips2D:strips") == 1
    assert rows("/uav/particles", "Points2D:positions") == 1
    for static in ("/world/occupancy", "/ugv/1/vision", "/uav/fov", "/comms/links"):
        assert static in listing, static
