"""For tests that compare two recordings (`.rrd`) of runs, through the `rerun rrd` commands."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# What the agents' clocks measured: the only entities that differ between two runs of a scenario.
WALL_CLOCK = ("/metrics/planning/max_ms", "/metrics/planning/mean_ms")
UNLIMITED = str(1 << 40)


def rrd(*args: str | Path) -> subprocess.CompletedProcess:
    rerun = Path(sys.executable).with_name("rerun")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    return subprocess.run(
        [str(rerun), "rrd", *map(str, args)], capture_output=True, text=True, timeout=60, env=env
    )


def recording_differs(a: Path, b: Path, measured: tuple[str, ...] = ()) -> str:
    """'' where two recordings hold the same data, the agents' own timings and the entities
    `measured` (of the machine, not the simulation) aside; else what `rerun rrd compare` says. Each is first compacted into one chunk per entity (`rerun
    rrd optimize` without limits): where a recording was cut into batches and segments depends
    on its run's timing and faults, and the comparison matches chunks."""
    whole = ("--max-size", "64GiB", "--max-rows", UNLIMITED, "--max-rows-if-unsorted", UNLIMITED)
    drops = [arg for entity in (*WALL_CLOCK, *measured) for arg in ("--drop-entity", entity)]
    canonical = []
    for path in (a, b):
        kept, canon = path.with_suffix(".timeless.rrd"), path.with_suffix(".canonical.rrd")
        done = rrd("filter", *drops, path, "-o", kept)
        assert done.returncode == 0, done.stderr
        done = rrd("optimize", *whole, kept, "-o", canon)
        assert done.returncode == 0, done.stderr
        canonical.append(canon)
    compared = rrd("compare", "--unordered", *canonical)
    if compared.returncode == 0:
        return ""
    said = compared.stdout + compared.stderr
    lines = [line.split("entity_path:")[1] for line in said.splitlines() if "entity_path:" in line]
    entities = sorted({line.split()[0] for line in lines})
    return f"entities that differ: {entities}\n{said[:2000]}"
