"""The UAV as an agent: its L-PF tracks the UGVs, its policy flies, its radio relays sightings."""

from __future__ import annotations

import time

import numpy as np

from agents.uav.lpf import LatencyParticleFilter, LPFConfig
from agents.uav.observation import UAVState
from agents.uav.policies import Policy
from comms.messages import Beacon, Command, Detections, Envelope, Observation, Telemetry


class UAVAgent:
    # Read-only knowledge a fresh build holds too (the map and its free cells, a trained policy's
    # weights): not copied into checkpoints.
    checkpoint_static = ("occupancy", "lpf.free", "policy.agent", "policy._actor")

    def __init__(
        self,
        name: str,
        occupancy: np.ndarray,
        ugv_starts: np.ndarray,
        policy: Policy,
        lpf_config: LPFConfig,
        rng: np.random.Generator,
    ) -> None:
        self.name = name
        self.occupancy = occupancy
        self.policy = policy
        self.lpf = LatencyParticleFilter(
            occupancy, len(ugv_starts), rng, lpf_config, initial_positions=ugv_starts
        )
        self._tick = 0
        self._plan_s = 0.0

    def step(self, obs: Observation) -> Command:
        t0 = time.perf_counter()
        self._tick = obs.tick
        sightings = {i: (r, c) for i, r, c in obs.detections}
        # One definition of a tick, the env's (the shipped PPO policy was trained on it): tick 0
        # is the start, no UGV has moved yet, so only the measurement; every later tick runs
        # motion, measurement, resample and updateLatency (docs/uav.md, Tick order).
        if obs.tick == 0:
            self.lpf.start(obs.position, sightings)
        else:
            self.lpf.step(obs.position, sightings)
        state = UAVState(obs.position, self.lpf.particles, self.lpf.weights, self.occupancy)
        move = int(self.policy.act(state))
        outbox = [Envelope(self.name, obs.tick, Beacon(obs.position))]
        if obs.detections:
            outbox.append(Envelope(self.name, obs.tick, Detections(obs.tick, obs.detections)))
        self._plan_s = time.perf_counter() - t0
        return Command(self.name, obs.tick, (move,), tuple(outbox))

    def telemetry(self) -> Telemetry:
        return Telemetry(
            self.name,
            self._tick,
            plan_s=self._plan_s,
            particles=self.lpf.particles.astype(np.int32),
            weights=self.lpf.weights.astype(np.float64),
        )
