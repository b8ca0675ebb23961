"""agents/uav imports: no circle among its modules (lazy imports included), none of private names."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import agents.uav

PACKAGE = "agents.uav"
UAV_DIR = Path(agents.uav.__file__).parent
MODULES = sorted(p.stem for p in UAV_DIR.glob("*.py") if p.stem != "__init__")
# The modules below the env, the policies and PPO: importing one must not pull those in.
LEAVES = {"observation": {"env", "policies", "ppo", "agent"}, "lpf": {"env", "policies", "ppo"}}


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(absolute module, imported names) of every import in the file, at any depth.

    `ast.walk` reaches the imports inside functions too: a lazy import still closes a circle, it
    only moves the failure from import time to the first call.
    """
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # Relative to this file's package; level 1 is the package itself.
                base = PACKAGE.split(".")[: len(PACKAGE.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.append((module, [alias.name for alias in node.names]))
    return found


def module_graph(directory: Path) -> dict[str, set[str]]:
    """For each module of the package in `directory`, the sibling modules it imports."""
    names = {p.stem for p in directory.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name in names:
        deps = set()
        for module, imported in _imports(directory / f"{name}.py"):
            if module.startswith(PACKAGE + "."):
                deps.add(module[len(PACKAGE) + 1 :].split(".")[0])
            elif module == PACKAGE:  # `from agents.uav import env`
                deps.update(n for n in imported if n in names)
        graph[name] = (deps & names) - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as [a, b, ..., a], or None when it is acyclic."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return path[path.index(dep) :] + [dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def private_imports(directory: Path) -> list[str]:
    """`module: from sibling import _name` for every private name taken from a sibling module."""
    found = []
    for path in sorted(directory.glob("*.py")):
        for module, imported in _imports(path):
            if module.startswith(PACKAGE):
                found += [f"{path.stem}: from {module} import {n}" for n in imported if n[0] == "_"]
    return found


def test_find_cycle_sees_a_lazy_circle():
    assert find_cycle({"env": {"policies"}, "policies": {"ppo"}, "ppo": {"env"}}) == [
        "env",
        "policies",
        "ppo",
        "env",
    ]
    assert find_cycle({"env": {"lpf", "observation"}, "policies": {"observation"}}) is None


def test_uav_modules_import_no_circle():
    graph = module_graph(UAV_DIR)
    assert set(graph) == set(MODULES)
    assert find_cycle(graph) is None, f"import circle in {PACKAGE}: {find_cycle(graph)}"


def test_uav_modules_import_no_private_names_of_each_other():
    assert private_imports(UAV_DIR) == []


@pytest.mark.parametrize("name", MODULES)
def test_each_uav_module_imports_first_in_a_fresh_interpreter(name):
    # A fresh interpreter so that no module is already loaded: each one must stand as the first
    # import, and the leaves must not drag in the modules built on top of them.
    code = (
        f"import sys, {PACKAGE}.{name}\n"
        f"print(sorted(m.rsplit('.', 1)[1] for m in sys.modules if m.startswith('{PACKAGE}.')))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=UAV_DIR.parents[1]
    )
    assert done.returncode == 0, done.stderr
    loaded = set(ast.literal_eval(done.stdout.strip().splitlines()[-1]))
    assert name in loaded
    assert not loaded & LEAVES.get(name, set()), f"{name} pulls in {loaded & LEAVES[name]}"
