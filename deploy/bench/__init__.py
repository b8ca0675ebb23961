"""`vpm bench NAME`: benchmark figures printed as JSON (never asserted: figures, not flaky tests).

Each benchmark lives in its own module and is imported only when asked for, so that
`vpm bench visibility` needs neither torch nor Zenoh.
"""

from __future__ import annotations

import importlib
import json
import sys

# name -> (module, function); the function takes no arguments and returns the figures.
BENCHMARKS: dict[str, tuple[str, str]] = {
    "visibility": ("deploy.bench.visibility", "bench_visibility"),
    "planner": ("deploy.bench.planner", "bench_planner"),
    "uav": ("deploy.bench.uav", "bench_uav"),
    "transport": ("deploy.bench.transport", "bench_transport"),
}


def main(name: str, args=None) -> int:
    if name not in BENCHMARKS:
        print(
            f"vpm: error: unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})",
            file=sys.stderr,
        )
        return 2
    if args:
        print(
            f"vpm: error: benchmark {name!r} takes no arguments, got {' '.join(args)}",
            file=sys.stderr,
        )
        return 2
    module, function = BENCHMARKS[name]
    print(json.dumps(getattr(importlib.import_module(module), function)(), indent=2))
    return 0
