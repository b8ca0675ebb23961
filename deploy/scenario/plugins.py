"""Plug-in UGV planners: `ugv.planner = "package.module:factory"` in a scenario.

The factory is any callable `factory(ctx: agents.base.UGVContext, rng: numpy.random.Generator)`
returning an agent (`name`, `step(observation) -> command`, `telemetry()`); a class whose
`__init__` takes those two arguments is one. It is imported by name in every process that runs
an agent, so it must be importable there too: an installed package, or a module in the working
directory (distributed runs start their processes in the directory `vpm` was started in).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable

from deploy.scenario.config import PLUGIN_SPEC, Scenario, ScenarioError


def is_plugin(planner: str) -> bool:
    """`planner` names a factory ("module:attribute") rather than a built-in planner."""
    return bool(PLUGIN_SPEC.match(planner))


def source_prefix(sc: Scenario) -> str:
    """ "FILE: " for a scenario read from a file, "" for one built in code."""
    return f"{sc.source}: " if sc.source else ""


def load_factory(sc: Scenario) -> Callable:
    """Import the factory the scenario's `ugv.planner` names; a ScenarioError (one line naming
    the file, the key and what went wrong) if it cannot be imported or is not callable."""
    spec = sc.ugv.planner
    module_name, _, attr = spec.partition(":")
    where = source_prefix(sc)
    # As `python -m` does for every process of a distributed run: the working directory first.
    # (The `vpm` console script puts its own bin folder there instead.)
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # an import runs arbitrary code: report whatever it raised
        raise ScenarioError(
            f"{where}ugv.planner: cannot import {module_name!r} for {spec!r}: "
            f"{type(e).__name__}: {e}"
        ) from e
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ScenarioError(
            f"{where}ugv.planner: {module_name!r} has no callable {attr!r} (from {spec!r})"
        )
    return factory
