"""The L-PF (Algorithm 2): invariants, the numba kernels against the numpy oracle, the heatmap."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.uav.lpf import UAV_CELL_VALUE, LatencyParticleFilter, LPFConfig
from world.fov import in_fov
from world.maps import random_map

BACKENDS = ("numba", "numpy")


def make_filter(seed=0, n_ugvs=3, backend="numba", shape=(40, 40), obstacles=6, **cfg):
    occ = random_map(*shape, obstacles, (3, 6), np.random.default_rng(seed))
    config = LPFConfig(**{"fov": 10, "heatmap_cell": 5, **cfg})
    return LatencyParticleFilter(occ, n_ugvs, np.random.default_rng(seed), config, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_detected_ugv_particles_collapse_and_weight_resets(backend):
    lpf = make_filter(backend=backend)
    for _ in range(5):
        lpf.step((0, 0), {})
    assert np.all(lpf.weights == 5.0)
    target = tuple(int(x) for x in lpf.free[len(lpf.free) // 2])
    lpf.step(target, {1: target})
    assert np.all(lpf.particles[1] == target)
    assert lpf.weights[1] == 0.0
    assert np.all(lpf.weights[[0, 2]] == 6.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_weights_grow_by_d(backend):
    lpf = make_filter(backend=backend, weight_gain=2.5)
    for t in range(1, 4):
        lpf.step((0, 0), {})
        np.testing.assert_allclose(lpf.weights, 2.5 * t)
    assert lpf.reward == pytest.approx(-3 * 7.5)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    row=st.integers(0, 39),
    col=st.integers(0, 39),
    fov=st.integers(1, 30),
    backend=st.sampled_from(BACKENDS),
)
def test_undetected_ugv_particles_leave_the_fov(seed, row, col, fov, backend):
    lpf = make_filter(seed=seed, backend=backend, fov=fov)
    lpf.predict()
    before = lpf.particles.copy()
    lpf.observe((row, col), {0: tuple(before[0, 0])})
    outside_free = ~in_fov(lpf.free, (row, col), fov)
    for r in (1, 2):
        inside = in_fov(lpf.particles[r], (row, col), fov)
        # Negative information: no particle of an unseen UGV may stay in view (unless nowhere else).
        assert not inside.any() or not outside_free.any()
        # Particles that were already outside stay where they were.
        kept = ~in_fov(before[r], (row, col), fov)
        np.testing.assert_array_equal(lpf.particles[r][kept], before[r][kept])
    assert np.all(lpf.particles[0] == before[0, 0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n_ugvs=st.integers(1, 5), ticks=st.integers(1, 8))
def test_particles_stay_on_free_cells(seed, n_ugvs, ticks):
    lpf = make_filter(seed=seed, n_ugvs=n_ugvs)
    rng = np.random.default_rng(seed)
    for _ in range(ticks):
        lpf.step(tuple(int(x) for x in rng.integers(0, 40, 2)), {})
        pts = lpf.particles.reshape(-1, 2)
        assert np.all((pts >= 0) & (pts < 40))
        assert not lpf.occupancy[pts[:, 0], pts[:, 1]].any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_scatter_sends_pushed_particles_anywhere_outside(backend):
    lpf = make_filter(n_ugvs=1, shape=(30, 30), obstacles=0, fov=10, particles=60, scatter=1.0,
                      backend=backend)  # fmt: skip
    lpf.particles[0, :30] = (15, 15)  # inside the FOV
    lpf.particles[0, 30:] = (2, 2)  # the only survivor cell
    lpf.observe((15, 15), {})
    moved = lpf.particles[0, :30]
    assert not in_fov(moved, (15, 15), 10).any()
    assert len({tuple(p) for p in moved}) > 10  # scattered, not copies of (2, 2)
    lpf = make_filter(n_ugvs=1, shape=(30, 30), obstacles=0, fov=10, particles=60, backend=backend)
    lpf.particles[0, :30] = (15, 15)
    lpf.particles[0, 30:] = (2, 2)
    lpf.observe((15, 15), {})
    assert np.all(lpf.particles[0] == (2, 2))  # scatter = 0: copies of the survivors


def test_no_survivor_goes_to_a_free_cell_outside_the_fov():
    lpf = make_filter(n_ugvs=1, shape=(20, 20), obstacles=0, fov=10, particles=50)
    lpf.particles[:] = (10, 10)
    lpf.observe((10, 10), {})
    assert not in_fov(lpf.particles[0], (10, 10), 10).any()
    assert len({tuple(p) for p in lpf.particles[0]}) > 10  # spread, not piled on one cell


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_ugvs=st.integers(1, 4),
    fov=st.integers(1, 40),
    scatter=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_numba_kernels_match_numpy_reference(seed, n_ugvs, fov, scatter):
    a = make_filter(seed=seed, n_ugvs=n_ugvs, backend="numba", fov=fov, scatter=scatter)
    b = make_filter(seed=seed, n_ugvs=n_ugvs, backend="numpy", fov=fov, scatter=scatter)
    walk = np.random.default_rng(seed + 1)
    for _ in range(6):
        uav = tuple(int(x) for x in walk.integers(0, 40, 2))
        seen = {0: tuple(int(x) for x in a.free[walk.integers(len(a.free))])}
        seen = seen if walk.random() < 0.3 else {}
        np.testing.assert_array_equal(a.step(uav, seen), b.step(uav, seen))
        np.testing.assert_array_equal(a.particles, b.particles)
        np.testing.assert_array_equal(a.weights, b.weights)


def test_heatmap_sums_particle_weights_and_marks_the_uav():
    lpf = make_filter(n_ugvs=2)
    for _ in range(3):
        lpf.step((0, 0), {})
    uav = (37, 2)
    heat = lpf.heatmap(uav)
    assert heat.shape == (8, 8)
    assert heat[37 // 5, 2 // 5] == UAV_CELL_VALUE
    counts = np.zeros((8, 8))
    for r in range(2):
        for p in lpf.particles[r]:
            counts[p[0] // 5, p[1] // 5] += lpf.weights[r]
    mask = np.ones((8, 8), bool)
    mask[37 // 5, 0] = False
    np.testing.assert_allclose(heat[mask], counts[mask])


def test_seeded_runs_are_identical():
    runs = []
    for _ in range(2):
        lpf = make_filter(seed=7)
        for t in range(10):
            lpf.step((t * 3, 20), {})
        runs.append(lpf.particles.copy())
    np.testing.assert_array_equal(*runs)


def test_initial_positions_and_validation():
    occ = np.zeros((10, 10), bool)
    occ[5, 5] = True
    lpf = LatencyParticleFilter(
        occ, 2, np.random.default_rng(0), initial_positions=[(1, 1), (2, 3)]
    )
    assert lpf.particles.shape == (2, 10, 2)
    assert np.all(lpf.particles[1] == (2, 3))
    with pytest.raises(ValueError, match="free cells"):
        LatencyParticleFilter(occ, 1, np.random.default_rng(0), initial_positions=[(5, 5)])
    with pytest.raises(ValueError, match="unknown UGV"):
        lpf.observe((0, 0), {3: (1, 1)})
    with pytest.raises(ValueError, match="off the"):
        lpf.observe((10, 0), {})
    with pytest.raises(ValueError, match="bool"):
        LatencyParticleFilter(occ.astype(int), 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="particles"):
        LPFConfig(particles=0)
