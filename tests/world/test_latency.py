"""Latency invariants (docs/design.md, Latency) and the compiled tick against the numpy
statement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from world.errors import ParamError
from world.latency import (
    LatencyField,
    LatencyParams,
    average_latency,
    initial_latency,
    step_latency,
)
from world.maps import random_map
from world.visibility import VisibilityTable


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    rate=st.sampled_from([0.0, 0.02, 0.1, 0.3, 1.0]),
    l_max=st.sampled_from([1.0, 0.5, 3.0]),
    ticks=st.integers(1, 40),
    n_ugvs=st.integers(0, 4),
)
def test_tick_invariants_and_agreement(seed, rate, l_max, ticks, n_ugvs):
    rng = np.random.default_rng(seed)
    occ = random_map(20, 20, 3, (2, 6), rng)
    params = LatencyParams(l_max=l_max, initial=l_max * 0.7, rate=rate)
    table = VisibilityTable.build(occ, 4)
    field = LatencyField(table, params)
    ref = initial_latency(occ, params)
    free = np.argwhere(~occ)
    for _ in range(ticks):
        pos = free[rng.integers(0, len(free), n_ugvs)]
        prev = field.values.copy()
        field.tick(pos)
        visible = table.union(pos)
        ref = step_latency(ref, visible, occ, params)
        lat = field.values
        np.testing.assert_array_equal(lat, ref)  # bit for bit
        assert ((lat >= 0) & (lat <= l_max)).all()
        assert (lat[visible] == 0).all()
        others = ~visible & ~occ
        np.testing.assert_array_equal(lat[others], np.minimum(l_max, prev[others] + rate))
        assert (lat[occ] == 0).all()
        assert field.average() == pytest.approx(average_latency(lat, occ), rel=1e-12)


def test_start_observation_zeroes_without_growth():
    occ = np.zeros((5, 5), dtype=bool)
    field = LatencyField(VisibilityTable.build(occ, 1), LatencyParams(initial=0.5))
    field.observe(np.array([[2, 2]]))
    assert field.values[2, 2] == 0 and field.values[2, 3] == 0 and field.values[3, 3] == 0.5


def test_saturation_at_l_max():
    occ = np.zeros((1, 8), dtype=bool)
    params = LatencyParams(l_max=1.0, initial=0.0, rate=0.3)
    field = LatencyField(VisibilityTable.build(occ, 0), params)
    for _ in range(5):
        field.tick(np.array([[0, 0]]))
    assert field.values[0, 0] == 0
    assert field.values[0, 7] == 1.0  # 0.3 * 5 capped


@pytest.mark.parametrize(
    "kwargs", [{"l_max": 0}, {"initial": 2.0}, {"initial": -0.1}, {"rate": -1}]
)
def test_bad_params(kwargs):
    with pytest.raises(ParamError):
        LatencyParams(**kwargs)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    rate=st.sampled_from([0.02, 0.07, 0.5]),
    initial=st.sampled_from([0.0, 0.33, 1.0]),
)
def test_random_walks_over_many_ticks(seed, rate, initial):
    """Unit steps (the incremental path) past the saturation time, with a start observation."""
    from world.grid import apply_move

    rng = np.random.default_rng(seed)
    occ = random_map(24, 24, 4, (2, 6), rng)
    params = LatencyParams(l_max=1.0, initial=initial, rate=rate)
    table = VisibilityTable.build(occ, 3.5)
    free = np.argwhere(~occ)
    pos = [tuple(p) for p in free[rng.integers(0, len(free), 3)]]
    field = LatencyField(table, params)
    field.observe(np.array(pos))
    ref = np.where(occ | table.union(np.array(pos)), 0.0, initial)
    np.testing.assert_array_equal(field.values, ref)
    for _ in range(130):
        pos = [apply_move(occ, p, int(rng.integers(0, 5))) for p in pos]
        field.tick(np.array(pos))
        ref = step_latency(ref, table.union(np.array(pos)), occ, params)
        np.testing.assert_array_equal(field.values, ref)
        assert field.average() == pytest.approx(average_latency(ref, occ), rel=1e-12, abs=1e-15)


def test_a_pickled_field_goes_on_identically_and_stays_small():
    """What a world checkpoint holds: the copy continues bit for bit, past the point where the
    bucket counts grow, and its size does not grow with the tick."""
    import pickle

    from world.grid import apply_move

    rng = np.random.default_rng(3)
    occ = random_map(24, 24, 4, (2, 6), rng)
    table = VisibilityTable.build(occ, 3.5)
    field = LatencyField(table, LatencyParams(l_max=1.0, initial=0.5, rate=0.05))
    free = np.argwhere(~occ)
    pos = [tuple(p) for p in free[rng.integers(0, len(free), 3)]]
    sizes = []
    for tick in range(1, 1300):
        pos = [apply_move(occ, p, int(rng.integers(0, 5))) for p in pos]
        field.tick(np.array(pos))
        if tick in (100, 1299):
            sizes.append(len(pickle.dumps(field)))
    copy = pickle.loads(pickle.dumps(field))
    for _ in range(40):
        pos = [apply_move(occ, p, int(rng.integers(0, 5))) for p in pos]
        field.tick(np.array(pos))
        copy.tick(np.array(pos))
        assert copy.average() == field.average()
        np.testing.assert_array_equal(copy.values, field.values)
    assert len(field.cnt) > 1024 and sizes[1] <= sizes[0] + 64
