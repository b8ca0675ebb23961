"""Plug-in UGV planners: `ugv.planner = "package.module:factory"` in a scenario.

The factory is any callable `factory(ctx: agents.base.UGVContext, rng: numpy.random.Generator)`
returning an agent (`name`, `step(observation) -> command`, `telemetry()`); a class whose
`__init__` takes those two arguments is one. It is imported by name in every process that runs
an agent, so it must be importable there too: an installed package, or a module or package in the
working directory (distributed runs start their processes in the directory `vpm` was started in).

A restarted agent process is stepped again through the observations logged since its last whole
save (deploy.runtime.checkpoint.StepStore), so `step` must be a function of the agent's state and
the observation, and `telemetry()` must leave the state alone; an agent that cannot promise it
sets the class attribute `checkpoint_every = 1` and is saved whole after every step.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import os
import sys
from collections.abc import Callable
from types import ModuleType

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
    try:
        module = import_plugin_module(module_name)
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


def import_plugin_module(name: str) -> ModuleType:
    """Import the plug-in module `name` ("mod" or "package.mod"), looking for its top-level
    module or package in the working directory first, and then where Python looks.

    That is the order `python -m` gives every process of a distributed run, but without putting
    the working directory on sys.path (the `vpm` console script puts its bin folder there
    instead): the top-level module is loaded from its file, and a package's own modules are
    found through it. What a single-file plug-in imports beside itself must be importable
    anyway (make it a package, or put its folder on PYTHONPATH). A namespace package (a folder
    without __init__.py) is not taken from the working directory.
    """
    top = name.partition(".")[0]
    if top not in sys.modules:
        spec = importlib.machinery.PathFinder.find_spec(top, [os.getcwd()])
        if spec is not None and spec.loader is not None and spec.origin is not None:
            module = importlib.util.module_from_spec(spec)
            sys.modules[top] = module  # as the import system does, before running its code
            try:
                spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[top]
                raise
    return importlib.import_module(name)
