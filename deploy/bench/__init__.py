"""`vpm bench NAME`: benchmark figures printed as JSON (never asserted: figures, not flaky tests).

Each benchmark lives in its own module and is imported only when asked for, so that
`vpm bench visibility` needs neither torch nor Zenoh. A module that defines
`add_arguments(parser)` takes arguments (`vpm bench soak --ticks N`): its function is called with
the parsed ones as keywords; the others take none.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

# name -> (module, function); the function returns the figures.
BENCHMARKS: dict[str, tuple[str, str]] = {
    "visibility": ("deploy.bench.visibility", "bench_visibility"),
    "planner": ("deploy.bench.planner", "bench_planner"),
    "uav": ("deploy.bench.uav", "bench_uav"),
    "transport": ("deploy.bench.transport", "bench_transport"),
    "soak": ("deploy.bench.soak", "bench_soak"),
    "scale": ("deploy.bench.scale", "bench_scale"),
    "marl": ("deploy.bench.marl", "bench_marl"),
    "shm": ("deploy.bench.shm", "bench_shm"),
}


# The optional extra (pyproject.toml) a benchmark needs; the others need none but dev's tools.
_EXTRAS = {"marl": "marl", "uav": "rl"}


def met(
    figures: dict,
    targets: dict[str, float],
    floors: tuple[str, ...] = (),
    judged: dict[str, str] | None = None,
) -> dict[str, bool | None]:
    """Whether each target is met: the figure of the same name (or the one `judged` names for
    it) at most the target, or, for the names in `floors`, at least it; None where the figure is
    missing (a run too short to tell)."""
    out: dict[str, bool | None] = {}
    for name, target in targets.items():
        value = figures.get((judged or {}).get(name, name))
        if value is None:
            out[name] = None
        else:
            out[name] = value >= target if name in floors else value <= target
    return out


def add_run_arguments(parser: argparse.ArgumentParser, ticks: int, before: str) -> None:
    """--ticks N and repeated --set KEY=VALUE (as `overrides`): what a benchmark of a whole run
    takes; `before` says which of the benchmark's own settings the --set come after."""
    parser.add_argument("--ticks", type=int, default=ticks, metavar="N", help="ticks to run")
    add_set_argument(parser, before)


def add_set_argument(parser: argparse.ArgumentParser, before: str) -> None:
    """Repeated --set KEY=VALUE (as `overrides`), applied after `before`, the benchmark's own."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a scenario key (after {before}); repeatable",
    )


def main(name: str, args=None) -> int:
    if name not in BENCHMARKS:
        print(
            f"vpm: error: unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})",
            file=sys.stderr,
        )
        return 2
    module_name, function = BENCHMARKS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:  # an optional dependency (torch, pettingzoo) not installed
        if e.name is None or e.name.split(".")[0] in ("deploy", "agents", "world", "comms"):
            raise
        print(
            f"vpm: error: benchmark {name!r} needs {e.name}, which is not installed "
            f"(pip install -e '.[{_EXTRAS.get(name, 'dev')}]')",
            file=sys.stderr,
        )
        return 2
    kwargs = {}
    if hasattr(module, "add_arguments"):
        parser = argparse.ArgumentParser(prog=f"vpm bench {name}")
        module.add_arguments(parser)
        kwargs = vars(parser.parse_args(list(args or [])))  # exits 2 on bad arguments
    elif args:
        print(
            f"vpm: error: benchmark {name!r} takes no arguments, got {' '.join(args)}",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(getattr(module, function)(**kwargs), indent=2))
    return 0
