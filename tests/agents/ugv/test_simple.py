"""The random baseline and the UAV's L-PF share one UGV motion model (world.grid's random walk:
each unit move uniform over stay, N, S, E, W, a blocked move a stay): the moves each makes are
checked against that model's probabilities with a chi-square bound that a wrong model fails."""

from __future__ import annotations

import numpy as np
import pytest

from agents.uav.lpf import LatencyParticleFilter, LPFConfig
from agents.ugv.simple import RandomWalkUGV, StayUGV
from comms.messages import Observation
from world.grid import DELTAS, apply_move
from world.maps import random_map

CHI2_4DF_999 = 18.467  # the 0.999 quantile of chi-square with 4 degrees of freedom
_CODE = {(int(dr), int(dc)): m for m, (dr, dc) in enumerate(DELTAS)}


def _realised(a: tuple[int, int], b: tuple[int, int]) -> int:
    """The move (0 stay .. 4 west) that took a robot from a to b."""
    return _CODE[(b[0] - a[0], b[1] - a[1])]


def _model(occ: np.ndarray, pos: tuple[int, int]) -> np.ndarray:
    """The model's probability of each realised move from `pos`: 1/5 per free neighbour, and
    stay takes 1/5 plus 1/5 per blocked direction."""
    p = np.zeros(len(DELTAS))
    for move in range(len(DELTAS)):
        p[_realised(pos, apply_move(occ, pos, move))] += 1 / len(DELTAS)
    return p


def _chi2(observed: np.ndarray, expected: np.ndarray) -> float:
    keep = expected > 0
    assert observed[~keep].sum() == 0  # never a move the model rules out
    return float(((observed[keep] - expected[keep]) ** 2 / expected[keep]).sum())


def _walk(occ: np.ndarray, step, start: tuple[int, int], ticks: int) -> tuple[np.ndarray, ...]:
    """Observed and expected counts of realised unit moves of a walker's `ticks` ticks; `step`
    maps (tick, position) to the tick's unit moves."""
    observed, expected = np.zeros(len(DELTAS)), np.zeros(len(DELTAS))
    pos = start
    for t in range(ticks):
        for move in step(t, pos):
            new = apply_move(occ, pos, move)
            observed[_realised(pos, new)] += 1
            expected += _model(occ, pos)
            pos = new
    return observed, expected


@pytest.fixture(scope="module")
def cluttered() -> tuple[np.ndarray, tuple[int, int]]:
    occ = random_map(20, 20, 12, (2, 5), np.random.default_rng(5))
    start = tuple(int(x) for x in np.argwhere(~occ)[0])
    return occ, start


def test_random_walk_ugv_moves_as_the_model_says(cluttered):
    occ, start = cluttered
    walker = RandomWalkUGV("ugv-0", occ, 3, np.random.default_rng(11))
    observed, expected = _walk(
        occ, lambda t, pos: walker.step(Observation("ugv-0", t, pos)).moves, start, 2000
    )
    assert observed.sum() == 6000
    assert observed[0] > 0.2 * observed.sum()  # it does stay: 1/5 plus the blocked moves
    assert _chi2(observed, expected) < CHI2_4DF_999


def test_a_walker_that_never_stays_fails_the_same_bound(cluttered):
    # The model the baseline had: each unit move uniform over the directions to a free cell.
    occ, start = cluttered
    rng = np.random.default_rng(11)

    def never_stays(t, pos):
        options = [m for m in range(1, len(DELTAS)) if apply_move(occ, pos, m) != pos]
        return [int(rng.choice(options))]

    observed, expected = _walk(occ, never_stays, start, 2000)
    assert observed[0] == 0 and _chi2(observed, expected) > 10 * CHI2_4DF_999


def test_random_walk_ugv_sends_no_move_the_world_would_refuse(cluttered):
    occ, start = cluttered
    walker = RandomWalkUGV("ugv-0", occ, 3, np.random.default_rng(2))
    pos = start
    for t in range(300):
        for move in walker.step(Observation("ugv-0", t, pos)).moves:
            new = apply_move(occ, pos, move)
            assert move == 0 or new != pos
            pos = new


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_lpf_particles_move_as_the_model_says(cluttered, backend):
    occ, _ = cluttered
    free = [tuple(int(x) for x in c) for c in np.argwhere(~occ)]
    # A corner-like cell, a cell against a wall, an open one: as many blocked directions as
    # possible, and none.
    blocked = sorted(free, key=lambda c: -_model(occ, c)[0])
    for cell in (blocked[0], blocked[len(blocked) // 3], blocked[-1]):
        lpf = LatencyParticleFilter(occ, 1, np.random.default_rng(3), LPFConfig(particles=3000,
                                    ugv_speed=1), initial_positions=np.array([cell]),
                                    backend=backend)  # fmt: skip
        lpf.predict()
        observed = np.zeros(len(DELTAS))
        for r, c in lpf.particles[0]:
            observed[_realised(cell, (int(r), int(c)))] += 1
        assert _chi2(observed, 3000 * _model(occ, cell)) < CHI2_4DF_999


def test_stay_ugv_never_moves_and_beacons():
    cmd = StayUGV("ugv-1").step(Observation("ugv-1", 4, (2, 3)))
    assert cmd.moves == () and cmd.outbox[0].body.position == (2, 3)
