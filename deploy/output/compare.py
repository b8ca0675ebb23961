"""Runs side by side: a small recording of their per-tick metrics on shared plots.

Rerun plots one recording at a time, so `vpm replay A.rrd B.rrd` opens both runs and, beside
them, a third recording holding each run's average latency per tick and its running mean under
`compare/<quantity>/<label>`, one plot per quantity. The figures come from each run's
summary.json, written beside its run.rrd (`latency_per_tick` is the recorded series, exactly).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "0")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402


class CompareError(RuntimeError):
    """A run cannot be compared (no summary beside its recording, say)."""


@dataclass(frozen=True)
class RunSeries:
    label: str
    latency: np.ndarray  # average latency of each tick 1..T
    l_max: float


def read_run(recording: Path) -> RunSeries:
    """A run's series from the summary.json beside its recording."""
    path = Path(recording).with_name("summary.json")
    try:
        summary = json.loads(path.read_text())
        latency = np.asarray(summary["latency_per_tick"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise CompareError(f"{recording}: no usable summary.json beside it ({e})") from None
    config = summary.get("scenario_config", {})
    l_max = float(config.get("latency", {}).get("l_max", 1.0))
    planner = config.get("ugv", {}).get("planner", "?")
    label = f"{Path(recording).parent.name} ({summary.get('scenario', '?')}, {planner}, " + (
        f"seed {summary.get('seed', '?')})"
    )
    return RunSeries(label, latency, l_max)


def _unique(labels: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label} #{seen[label]}")
    return out


def compare_blueprint(l_max: float) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(
                name="average latency per tick",
                origin="/compare/avg_latency",
                axis_y=rrb.ScalarAxis(range=(0.0, l_max), zoom_lock=True),
            ),
            rrb.TimeSeriesView(
                name="average latency, mean so far",
                origin="/compare/mean_latency",
                axis_y=rrb.ScalarAxis(range=(0.0, l_max), zoom_lock=True),
            ),
        ),
        collapse_panels=True,
    )


def write_comparison(recordings: Sequence[Path], out: Path) -> list[str]:
    """Write the comparison recording of `recordings` to `out`; returns the runs' labels."""
    runs = [read_run(Path(r)) for r in recordings]
    labels = _unique([r.label for r in runs])
    ident = hashlib.sha256("\n".join(map(str, recordings)).encode()).hexdigest()[:16]
    rec = rr.RecordingStream("vpm", recording_id=f"compare-{ident}")
    rec.save(str(out))
    rec.send_blueprint(compare_blueprint(max(r.l_max for r in runs)))
    for k, (run, label) in enumerate(zip(runs, labels, strict=True)):
        key = f"run{k}"
        rec.log(f"compare/avg_latency/{key}", rr.SeriesLines(names=label), static=True)
        rec.log(f"compare/mean_latency/{key}", rr.SeriesLines(names=label), static=True)
        means = np.cumsum(run.latency) / np.arange(1, len(run.latency) + 1)
        ticks = np.arange(1, len(run.latency) + 1)
        for quantity, values in (("avg_latency", run.latency), ("mean_latency", means)):
            rec.send_columns(
                f"compare/{quantity}/{key}",
                indexes=[rr.TimeColumn("tick", sequence=ticks)],
                columns=rr.Scalars.columns(scalars=values),
            )
    rec.flush()
    rec.disconnect()
    return labels
