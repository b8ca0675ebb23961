"""`vpm experiment horizon`: paper Fig. 6, average latency against the planning horizon tq.

For each planner (vpm, vpm-t, vpm-o), each tq and each seed (a different random map and start per
seed), one in-process run of the scenario without its UAV, as in the paper's UGV experiment.
Writes horizon.csv (raw results), horizon.png (means with 95% confidence bands, the paper's
published values beside them) and horizon.md (the table, with the share of the VPM-O to VPM-T gap
that belief closes).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from deploy.scenario.config import load_scenario
from deploy.scenario.plugins import is_plugin

PLANNERS = ("vpm", "vpm-t", "vpm-o")
TQS = (10, 15, 20, 25, 30)
# The paper's Fig. 6, read off the published plot (shown beside ours in docs/results.md).
PAPER = {
    "vpm": {10: 0.640, 15: 0.635, 20: 0.634, 25: 0.628, 30: 0.615},
    "vpm-t": {10: 0.618, 15: 0.612, 20: 0.604, 25: 0.605, 30: 0.600},
    "vpm-o": {10: 0.675, 15: 0.670, 20: 0.652, 25: 0.640, 30: 0.625},
}
# Two-sided 95% Student t quantiles by degrees of freedom (normal beyond the table).
_T95 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    15: 2.131,
    20: 2.086,
    30: 2.042,
}


def t95(dof: int) -> float:
    if dof <= 0:
        return float("nan")
    known = [d for d in _T95 if d <= dof]
    return _T95[max(known)] if dof <= 30 else 1.96


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of its 95% confidence interval."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, t95(n - 1) * sd / math.sqrt(n)


def _one_run(job: tuple[str, list[str]]) -> float:
    from deploy.runtime.local import run_inprocess

    scenario, overrides = job
    return run_inprocess(load_scenario(scenario, overrides), None, progress=False)["avg_latency"]


def _init_worker() -> None:
    # Workers already run in parallel: one numba thread each keeps the cores from oversubscribing.
    import numba

    numba.set_num_threads(1)


def run_horizon(
    out: Path,
    scenario: str = "paper-ugv",
    seeds: int = 10,
    tqs=TQS,
    planners=PLANNERS,
    ticks: int | None = None,
    workers: int = 1,
    extra: list[str] | None = None,
    progress: bool = True,
) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    jobs, keys = [], []
    for planner in planners:
        for tq in tqs:
            for seed in range(seeds):
                overrides = [
                    f'ugv.planner="{planner}"',
                    f"ugv.tq={tq}",
                    f"seed={seed}",
                    "uav.enabled=false",
                    *(extra or []),
                ]
                if ticks is not None:
                    overrides.append(f"ticks={ticks}")
                load_scenario(scenario, overrides)  # fail fast, before any worker starts
                jobs.append((scenario, overrides))
                keys.append((planner, tq, seed))
    bar = tqdm(total=len(jobs), desc="horizon", unit="run", disable=not progress)
    rows = []
    if workers <= 1:
        results = []
        for job in jobs:
            results.append(_one_run(job))
            bar.update(1)
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker) as pool:
            results = []
            for value in pool.map(_one_run, jobs):
                results.append(value)
                bar.update(1)
    bar.close()
    for (planner, tq, seed), value in zip(keys, results, strict=True):
        rows.append({"planner": planner, "tq": tq, "seed": seed, "avg_latency": value})
    write_outputs(out, rows)
    return rows


def summarise(rows: list[dict]) -> dict[tuple[str, int], tuple[float, float, int]]:
    groups: dict[tuple[str, int], list[float]] = defaultdict(list)
    for r in rows:
        groups[(r["planner"], int(r["tq"]))].append(float(r["avg_latency"]))
    return {k: (*mean_ci(v), len(v)) for k, v in groups.items()}


def write_outputs(out: Path, rows: list[dict]) -> None:
    with open(out / "horizon.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["planner", "tq", "seed", "avg_latency"])
        w.writeheader()
        w.writerows(rows)
    stats = summarise(rows)
    (out / "horizon.md").write_text(markdown_table(stats))
    plot(stats, out / "horizon.png")


def _planners_in(stats) -> list[str]:
    """The planners of `stats`: the paper's three in their order, then plug-ins as they came."""
    seen = list(dict.fromkeys(p for p, _ in stats))
    return [p for p in PLANNERS if p in seen] + [p for p in seen if p not in PLANNERS]


def markdown_table(stats) -> str:
    tqs = sorted({tq for _, tq in stats})
    planners = _planners_in(stats)
    head = "| planner | " + " | ".join(f"tq={tq}" for tq in tqs) + " |"
    lines = [head, "|" + "---|" * (len(tqs) + 1)]
    for p in planners:
        cells = []
        for tq in tqs:
            if (p, tq) in stats:
                m, ci, n = stats[(p, tq)]
                paper = PAPER.get(p, {}).get(tq)
                cells.append(f"{m:.3f} ± {ci:.3f}" + (f" (paper {paper:.3f})" if paper else ""))
            else:
                cells.append("")
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    if all((p, tq) in stats for p in PLANNERS for tq in tqs):
        share = []
        for tq in tqs:
            o, v, t = (stats[(p, tq)][0] for p in ("vpm-o", "vpm", "vpm-t"))
            share.append(f"{(o - v) / (o - t):.2f}" if o != t else "n/a")
        lines.append("| gap closed (O-VPM)/(O-T) | " + " | ".join(share) + " |")
    n = max(v[2] for v in stats.values())
    return (
        f"Average latency (mean ± 95% CI over {n} seeds; lower is better).\n\n"
        + "\n".join(lines)
        + "\n"
    )


def plot(stats, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colours = {"vpm": "tab:blue", "vpm-t": "tab:green", "vpm-o": "tab:red"}
    others = iter(["tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:gray", "tab:olive"])
    for p in _planners_in(stats):
        tqs = sorted(tq for q, tq in stats if q == p)
        colour = colours.get(p) or next(others, "black")
        m = [stats[(p, tq)][0] for tq in tqs]
        ci = [0.0 if math.isnan(stats[(p, tq)][1]) else stats[(p, tq)][1] for tq in tqs]
        label = f"{p.upper()} (ours)" if p in PAPER else p.rpartition(":")[2]
        ax.plot(tqs, m, "o-", color=colour, label=label)
        ax.fill_between(
            tqs,
            [a - b for a, b in zip(m, ci, strict=True)],
            [a + b for a, b in zip(m, ci, strict=True)],
            color=colour,
            alpha=0.2,
        )
        if p not in PAPER:
            continue
        ax.plot(
            sorted(PAPER[p]),
            [PAPER[p][k] for k in sorted(PAPER[p])],
            "--",
            color=colour,
            alpha=0.7,
            label=f"{p.upper()} (paper)",
        )
    ax.set_xlabel("planning horizon tq (ticks)")
    ax.set_ylabel("average latency")
    ax.set_title("Average latency vs planning horizon (paper Fig. 6)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper-ugv", help="scenario (default paper-ugv)")
    parser.add_argument("--seeds", type=int, default=10, help="seeds per point (default 10)")
    parser.add_argument("--tq", default=",".join(map(str, TQS)), help="comma list of tq values")
    parser.add_argument("--planners", default=",".join(PLANNERS), help="comma list of planners")
    parser.add_argument("--ticks", type=int, default=None, help="ticks per run (default: T)")
    parser.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel worker processes (default: all cores)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/horizon"), help="output folder")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra scenario override (repeatable)",
    )


def main(args: argparse.Namespace) -> int:
    tqs = [int(v) for v in str(args.tq).split(",") if v]
    planners = [p for p in str(args.planners).split(",") if p]
    bad = [p for p in planners if p not in PLANNERS and not is_plugin(p)]
    if bad:
        print(
            f"vpm: error: --planners: unknown {bad}; expected some of {PLANNERS} "
            "or plug-ins (module:factory)",
            file=sys.stderr,
        )
        return 2
    rows = run_horizon(
        args.out, args.scenario, args.seeds, tqs, planners, args.ticks, args.workers, args.overrides
    )
    print((args.out / "horizon.md").read_text())
    print(f"wrote {args.out}/horizon.csv, horizon.png, horizon.md ({len(rows)} runs)")
    return 0
