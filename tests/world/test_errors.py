"""world/errors.py: every parameter class of the core refuses a bad value with ParamError."""

from __future__ import annotations

import numpy as np
import pytest

from agents.uav.env import UAVSearchConfig
from agents.uav.lpf import LPFConfig
from agents.uav.policies import make_policy
from agents.ugv.agent import UGVParams
from agents.ugv.planner import PlannerParams
from world.errors import ParamError
from world.latency import LatencyParams

BAD = [
    (LatencyParams, {"rate": -1.0}),
    (PlannerParams, {"tq": 64}),
    (PlannerParams, {"simulations": 0}),
    (UGVParams, {"planner": "teleport"}),
    (UGVParams, {"speed": 2}),
    (LPFConfig, {"particles": 0}),
    (LPFConfig, {"scatter": 2.0}),
    (UAVSearchConfig, {"fov": 0}),
    (UAVSearchConfig, {"n_ugvs": 0}),
]


@pytest.mark.parametrize(("cls", "kwargs"), BAD, ids=lambda v: getattr(v, "__name__", str(v)))
def test_parameter_classes_raise_param_error(cls, kwargs):
    with pytest.raises(ParamError):
        cls(**kwargs)


def test_param_error_is_a_value_error():
    # Callers that catch ValueError (the runners, older scripts) keep working.
    with pytest.raises(ValueError, match="unknown UAV policy"):
        make_policy("teleport", (10, 10), np.random.default_rng(0))
