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
    uav = UAVAgent(
        "uav",
        occ,
        starts,
        policy,
        LPFConfig(fov=10, ugv_speed=1, heatmap_cell=5),
        np.random.default_rng(1),
    )
    cmd = uav.step(Observation("uav", 0, (6, 6), detections=((0, 7, 7),)))
    assert len(cmd.moves) == 1 and 1 <= cmd.moves[0] <= 4
    bodies = [e.body for e in cmd.outbox]
    assert any(isinstance(b, Beacon) for b in bodies)
    sightings = [b for b in bodies if isinstance(b, Detections)]
    assert sightings == [Detections(0, ((0, 7, 7),))]
    telemetry = uav.telemetry()
    assert telemetry.particles.shape == (2, 10, 2)
    assert (telemetry.particles[0] == [7, 7]).all()  # the seen UGV's particles collapsed
    assert (telemetry.weights == 0).all()  # tick 0 is the start: no latency grows yet
    cmd = uav.step(Observation("uav", 1, (6, 9)))
    assert not any(isinstance(e.body, Detections) for e in cmd.outbox)  # nothing new to say
    assert uav.telemetry().weights.tolist() == [1.0, 1.0]  # neither seen at tick 1: both grew


class _Recording:
    """A generator that records every draw it hands out (the env's, to replay to the agent)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.draws: list[tuple[str, np.ndarray]] = []

    def __getattr__(self, name):
        method = getattr(self._rng, name)

        def call(*args, **kwargs):
            out = method(*args, **kwargs)
            self.draws.append((name, np.array(out, copy=True)))
            return out

        return call


class _Replay:
    """Hands the agent's filter the draws the env's L-PF used, in order, checking their kind."""

    def __init__(self) -> None:
        self.queue: list[tuple[str, np.ndarray]] = []

    def _next(self, name: str, size) -> np.ndarray:
        kind, out = self.queue.pop(0)
        assert kind == name and out.size == np.prod(size)
        return out.reshape(size)

    def integers(self, low, high=None, size=None, dtype=np.int64):
        return self._next("integers", size).astype(dtype)

    def random(self, size=None):
        return self._next("random", size)


def test_agent_and_env_run_one_tick_definition():
    # The same world driven both ways: the env steps its UGVs and its own L-PF; a UAVAgent flies
    # the env's UAV (its moves are the env's actions) on the detections the env made, its filter
    # fed the very draws the env's filter used. Particles and weights agree at every tick, tick 0
    # included (measurement only: no motion, W still 0).
    from agents.uav.env import UAVSearchEnv

    env = UAVSearchEnv(rows=40, cols=40, obstacles=8, n_ugvs=3, fov=10, speed=3, ugv_speed=2,
                       heatmap_cell=5, episode_ticks=200)  # fmt: skip
    recording = _Recording(np.random.default_rng(7))
    env.np_random = recording
    env.reset()
    # The env's reset draws the uniform first belief, then one tick's draws: the UGV moves and
    # the particle moves (unused at reset), pick and exits (its measurement).
    (_, first), (_, _), (_, _), pick, exits = recording.draws[-5:]
    replay = _Replay()
    replay.queue += [pick, exits]
    config = env.config
    policy = make_policy("greedy", shape=(40, 40), rng=np.random.default_rng(3), fov=config.fov,
                         speed=config.speed, heatmap_cell=config.heatmap_cell)  # fmt: skip
    world = env._worlds
    uav = UAVAgent("uav", env.occupancy.copy(), world.ugv[0].copy(), policy, config.lpf(), replay)
    uav.lpf.particles[...] = world.free[0, : world.n_free[0]][first]  # it too knows nothing
    seen = 0
    for t in range(120):
        detections = tuple(
            (i, int(r), int(c)) for i, (r, c) in enumerate(world.ugv[0]) if world.detected[0, i]
        )
        seen += len(detections)
        cmd = uav.step(Observation("uav", t, env.uav_position, detections=detections))
        np.testing.assert_array_equal(uav.lpf.particles, env.particles, err_msg=f"tick {t}")
        np.testing.assert_array_equal(uav.lpf.weights, env.weights, err_msg=f"tick {t}")
        if t == 0:
            assert (uav.lpf.weights == 0).all()
        n = len(recording.draws)
        env.step(np.array([cmd.moves[0] - 1]))
        _, particle_moves, pick, exits = recording.draws[n:]  # the UGVs' own moves stay the env's
        replay.queue += [particle_moves, pick, exits]
    assert seen > 0 and not replay.queue[3:]
