"""`vpm experiment horizon`: paper Fig. 6, average latency against the planning horizon tq.

For each planner (vpm, vpm-t, vpm-o), each tq and each seed (a different random map and start per
seed), one in-process run of the scenario without its UAV, as in the paper's UGV experiment; the
runs go one after another, on local processes (--workers) or on a Dask cluster (--cluster), with
the same horizon.csv from each (docs/experiments.md). Writes horizon.csv (raw results),
horizon.png (means with 95% confidence bands, the paper's published values beside them) and
horizon.md (the table, with the share of the VPM-O to VPM-T gap that belief closes).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path

from agents.params import PLANNERS
from comms.messages import RunSpec
from deploy.experiments import executor
from deploy.experiments.executor import (
    DEFAULT_CONNECT_TIMEOUT,
    Backend,
    Sweep,
    SweepError,
    parse_cluster,
    run_sweep,
    unpacked,
)
from deploy.experiments.stats import mean_ci
from deploy.runtime.spec import build_spec, install_spec
from deploy.scenario.config import UGV_PLANNERS, Scenario, load_scenario, with_changes
from deploy.scenario.plugins import is_plugin

TQS = (10, 15, 20, 25, 30)
# The paper's Fig. 6, read off the published plot (shown beside ours in docs/results.md).
PAPER = {
    "vpm": {10: 0.640, 15: 0.635, 20: 0.634, 25: 0.628, 30: 0.615},
    "vpm-t": {10: 0.618, 15: 0.612, 20: 0.604, 25: 0.605, 30: 0.600},
    "vpm-o": {10: 0.675, 15: 0.670, 20: 0.652, 25: 0.640, 30: 0.625},
}
_INSTALLED: dict[str, Scenario] = {}  # per process: the base scenario, by its spec's digest


def _base_scenario(spec: RunSpec) -> Scenario:
    """The sweep's scenario as shipped, built once per process; its files are unpacked once per
    machine (executor.unpacked)."""
    if spec.digest not in _INSTALLED:
        folder = unpacked(spec.digest, lambda where: install_spec(spec, where))
        _INSTALLED[spec.digest] = install_spec(spec, folder, write=False)
    return _INSTALLED[spec.digest]


def _changes(job: Mapping) -> dict:
    return {"ugv.planner": job["planner"], "ugv.tq": job["tq"], "seed": job["seed"]}


def _episode(spec: RunSpec, job: Mapping) -> dict:
    """One run: the sweep's scenario with this job's planner, tq and seed."""
    from deploy.runtime.local import run_inprocess

    sc = with_changes(_base_scenario(spec), _changes(job))
    return {"avg_latency": run_inprocess(sc, None, progress=False)["avg_latency"]}


def horizon_sweep(
    scenario: str = "paper-ugv",
    seeds: int = 10,
    tqs=TQS,
    planners=PLANNERS,
    ticks: int | None = None,
    extra: list[str] | None = None,
    seed_start: int = 0,
) -> Sweep:
    """Every (planner, tq, seed) episode of the sweep, on seeds seed_start .. seed_start + seeds
    - 1. The scenario is loaded here and shipped by value (with its map file), so workers need
    no copy of it; a bad one fails here."""
    base_overrides = ["uav.enabled=false", *(extra or [])]
    if ticks is not None:
        base_overrides.append(f"ticks={ticks}")
    base = load_scenario(scenario, base_overrides)
    spec = build_spec(base, "horizon")
    jobs = []
    for planner in planners:
        for tq in tqs:
            with_changes(base, _changes({"planner": planner, "tq": tq, "seed": 0}))  # fail fast
            jobs += [
                {"planner": planner, "tq": tq, "seed": seed}
                for seed in range(seed_start, seed_start + seeds)
            ]
    plugins = tuple(dict.fromkeys(p.partition(":")[0] for p in planners if is_plugin(p)))
    return Sweep(
        name="horizon",
        key=(("planner", str), ("tq", int), ("seed", int)),
        values=(("avg_latency", float),),
        jobs=jobs,
        fn=_episode,
        shared=spec,
        # What decides a run besides its key: a resume must share it.
        constants={"scenario": scenario, "set": base_overrides, "spec_digest": spec.digest},
        describe=lambda job: (
            f"planner={job['planner']} tq={job['tq']} seed={job['seed']} of {scenario}"
        ),
        modules=plugins,
        desc="horizon",
        unit="run",
    )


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
    cluster: str | None = None,
    resume: bool = False,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
    seed_start: int = 0,
) -> list[dict]:
    """Run the sweep (serially, on `workers` local processes, or on the Dask `cluster`), write
    horizon.csv, horizon.png and horizon.md under `out`; returns the CSV's rows."""
    sweep = horizon_sweep(scenario, seeds, tqs, planners, ticks, extra, seed_start)
    cluster = None if cluster is None else parse_cluster(cluster)
    backend = Backend(workers, cluster, connect_timeout)
    rows = run_sweep(sweep, Path(out), backend, resume, progress)
    write_outputs(Path(out), rows)
    return rows


def summarise(rows: list[dict]) -> dict[tuple[str, int], tuple[float, float, int]]:
    groups: dict[tuple[str, int], list[float]] = defaultdict(list)
    for r in rows:
        groups[(r["planner"], int(r["tq"]))].append(float(r["avg_latency"]))
    return {k: (*mean_ci(v), len(v)) for k, v in groups.items()}


def write_outputs(out: Path, rows: list[dict]) -> None:
    """horizon.md and horizon.png from the rows (horizon.csv is the sweep's own)."""
    stats = summarise(rows)
    (out / "horizon.md").write_text(markdown_table(stats, seed_range(rows)))
    plot(stats, out / "horizon.png")


def _planners_in(stats) -> list[str]:
    """The planners of `stats`: the paper's three in their order, then plug-ins as they came."""
    seen = list(dict.fromkeys(p for p, _ in stats))
    return [p for p in PLANNERS if p in seen] + [p for p in seen if p not in PLANNERS]


def seed_range(rows: list[dict]) -> str:
    """The seeds the rows ran on, as "K..L" (or a comma list when they are not a range)."""
    seeds = sorted({int(r["seed"]) for r in rows})
    if not seeds:
        return "none"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}..{seeds[-1]}"
    return ",".join(map(str, seeds))


def markdown_table(stats, seeds: str | None = None) -> str:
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
        f"Average latency (mean ± 95% CI over {n} seeds"
        + (f", seeds {seeds}" if seeds else "")
        + "; lower is better).\n\n"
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
    executor.add_seed_start_argument(parser)
    parser.add_argument("--tq", default=",".join(map(str, TQS)), help="comma list of tq values")
    parser.add_argument("--planners", default=",".join(PLANNERS), help="comma list of planners")
    parser.add_argument("--ticks", type=int, default=None, help="ticks per run (default: T)")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel local worker processes (default: all cores)",
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (runs/horizon)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra scenario override (repeatable)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    executor.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    tqs = [int(v) for v in str(args.tq).split(",") if v]
    planners = [p for p in str(args.planners).split(",") if p]
    bad = [p for p in planners if p not in UGV_PLANNERS and not is_plugin(p)]
    if bad:
        print(
            f"vpm: error: --planners: unknown {bad}; expected some of {UGV_PLANNERS} "
            "or plug-ins (module:factory)",
            file=sys.stderr,
        )
        return 2
    out = None
    try:
        out, resume = executor.out_from_args(args, Path("runs/horizon"))
        backend = executor.backend_from_args(args, os.cpu_count() or 1)
        sweep = horizon_sweep(
            args.scenario, args.seeds, tqs, planners, args.ticks, args.overrides, args.seed_start
        )
        rows = run_sweep(sweep, out, backend, resume, progress=not args.no_progress)
    except SweepError as e:
        return executor.report_failure(e, out, "horizon")
    write_outputs(out, rows)
    print((out / "horizon.md").read_text())
    print(
        f"wrote {out}/horizon.csv, horizon.png, horizon.md ({len(rows)} runs; "
        f"per-run wall times in horizon-timing.csv)"
    )
    return 0
