"""The UAV agent: its filter follows sightings, it flies, and it radios what it saw."""

from __future__ import annotations

import numpy as np

from agents.uav.agent import UAVAgent
from agents.uav.lpf import LPFConfig
from agents.uav.policies import make_policy
from comms.messages import Beacon, Detections, Observation


def test_uav_agent_relays_sightings_and_tracks_them():
    occ = np.zeros((40, 40), dtype=bool)
    starts = np.array([[5, 5], [30, 30]])
    rng = np.random.default_rng(0)
    policy = make_policy("greedy", shape=occ.shape, rng=rng, fov=10, speed=3, heatmap_cell=5)
    uav = UAVAgent("uav", occ, starts, policy, LPFConfig(fov=10, ugv_speed=1, heatmap_cell=5),
                   np.random.default_rng(1))
    cmd = uav.step(Observation("uav", 0, (6, 6), detections=((0, 7, 7),)))
    assert len(cmd.moves) == 1 and 1 <= cmd.moves[0] <= 4
    bodies = [e.body for e in cmd.outbox]
    assert any(isinstance(b, Beacon) for b in bodies)
    sightings = [b for b in bodies if isinstance(b, Detections)]
    assert sightings == [Detections(0, ((0, 7, 7),))]
    telemetry = uav.telemetry()
    assert telemetry.particles.shape == (2, 10, 2)
    assert (telemetry.particles[0] == [7, 7]).all()  # the seen UGV's particles collapsed
    assert telemetry.weights[0] == 0 and telemetry.weights[1] > 0  # the unseen one's grew
    cmd = uav.step(Observation("uav", 1, (6, 9)))
    assert not any(isinstance(e.body, Detections) for e in cmd.outbox)  # nothing new to say
