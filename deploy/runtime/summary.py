"""summary.json: the one file that says what a run did (fields: docs/design.md, Run summary)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from comms.messages import TickReport
from deploy.scenario.config import Scenario, scenario_to_dict


def make_summary(
    sc: Scenario,
    mode: str,
    per_tick: Sequence[float],
    last: TickReport | None,
    wall_s: float,
    processes: Sequence[dict] = (),
    restarts: int = 0,
    **extra,
) -> dict:
    return {
        "scenario": sc.name,
        "scenario_config": scenario_to_dict(sc),
        "seed": sc.seed,
        "mode": mode,
        "ticks": len(per_tick),
        "avg_latency": float(sum(per_tick) / len(per_tick)) if per_tick else None,
        "latency_per_tick": [float(v) for v in per_tick],
        "messages": {
            k: getattr(last, k) if last is not None else 0
            for k in ("sent", "delivered", "dropped_range", "dropped_other", "rejected_bad")
        },
        "deadline_misses": last.deadline_misses if last is not None else 0,
        "restarts": restarts,
        "processes": list(processes),
        "wall_s": round(wall_s, 3),
        **extra,
    }


def write_summary(out_dir: Path, summary: dict) -> Path:
    path = Path(out_dir) / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return path
