"""`vpm experiment uav`: the paper's Figs. 8-9, episodic reward of each UAV policy vs obstacles, UGVs.

Fig. 8 varies the number of obstacles with 4 UGVs; Fig. 9 the number of UGVs with 40 obstacles.
Each point is `seeds` episodes of the paper's UAV setup (100x100, FOV 30, speed 6, 10 particles,
1000 ticks); every policy meets the same worlds (episode seed = seed index), so the comparison is
paired. The episodes run one after another, on local processes (--workers) or on a Dask cluster
(--cluster), with the same `uav.csv` from each (docs/experiments.md). Writes `uav.csv` (one row
per episode; wall times in `uav-timing.csv`), `uav.png` (means with 95% confidence bands) and
`uav.md` (the table).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.uav.policies import POLICIES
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

OBSTACLES = (10, 20, 30, 40, 50)
UGVS = (2, 4, 6, 8, 10)
KEY = (("figure", str), ("obstacles", int), ("n_ugvs", int), ("policy", str), ("seed", int))
VALUES = (("episodic_reward", float),)
FIELDS = tuple(name for name, _ in KEY + VALUES)  # uav.csv; wall times are in uav-timing.csv


@dataclass(frozen=True)
class Shared:
    """What every episode of a sweep shares: its length and the PPO policy file, by value (so
    workers on other machines need no copy of it)."""

    episode_ticks: int
    checkpoint_name: str | None = None
    checkpoint: bytes | None = None


_CHECKPOINTS: dict[str, Path] = {}  # per process: each shipped policy file, by its digest


def _checkpoint_path(shared: Shared) -> Path | None:
    """Where the shipped policy file is on this machine (executor.unpacked: once per machine)."""
    if shared.checkpoint is None:
        return None  # the shipped policy (agents/uav/policies/ppo_uav.pt)
    name = shared.checkpoint_name or "policy.pt"
    digest = hashlib.sha256(name.encode() + b"\0" + shared.checkpoint).hexdigest()
    if digest not in _CHECKPOINTS:

        def fill(where: Path) -> None:
            (where / name).write_bytes(shared.checkpoint)

        folder = unpacked(digest, fill)
        _CHECKPOINTS[digest] = folder / name
    return _CHECKPOINTS[digest]


def run_episode(shared: Shared, task: Mapping) -> dict:
    """One episode of one policy (`task`: the key columns); returns its episodic reward."""
    import torch

    from agents.uav.env import UAVSearchEnv
    from agents.uav.policies import make_policy

    torch.set_num_threads(1)
    env = UAVSearchEnv(
        obstacles=task["obstacles"], n_ugvs=task["n_ugvs"], episode_ticks=shared.episode_ticks
    )
    env.reset(seed=task["seed"])
    c = env.config
    policy = make_policy(
        task["policy"],
        env.occupancy.shape,
        np.random.default_rng(task["seed"] + 7_919),
        c.fov,
        c.speed,
        c.heatmap_cell,
        _checkpoint_path(shared),
    )
    total, truncated = 0.0, False
    while not truncated:
        _, reward, _, truncated, _ = env.step(policy.act(env.uav_state()) - 1)
        total += reward
    return {"episodic_reward": total}


def tasks(
    seeds: int,
    policies: tuple[str, ...],
    obstacles: tuple[int, ...],
    ugvs: tuple[int, ...],
    seed_start: int = 0,
) -> list[dict]:
    """Every episode's key, in uav.csv's order; seeds seed_start .. seed_start + seeds - 1."""
    out = []
    for figure, points in (
        ("fig8", [(o, 4) for o in obstacles]),
        ("fig9", [(40, n) for n in ugvs]),
    ):
        for n_obstacles, n_ugvs in points:
            for policy in policies:
                for seed in range(seed_start, seed_start + seeds):
                    out.append(
                        {
                            "figure": figure,
                            "obstacles": n_obstacles,
                            "n_ugvs": n_ugvs,
                            "policy": policy,
                            "seed": seed,
                        }
                    )
    return out


def uav_sweep(
    seeds: int = 50,
    policies: tuple[str, ...] = POLICIES,
    obstacles: tuple[int, ...] = OBSTACLES,
    ugvs: tuple[int, ...] = UGVS,
    episode_ticks: int = 1000,
    checkpoint: str | None = None,
    seed_start: int = 0,
) -> Sweep:
    unknown = set(policies) - set(POLICIES)
    if unknown:
        raise ValueError(f"unknown UAV policies {sorted(unknown)}; expected some of {POLICIES}")
    data = None
    if checkpoint is not None and "ppo" in policies:
        try:
            data = Path(checkpoint).read_bytes()
        except OSError as e:
            raise SweepError(f"--checkpoint {checkpoint}: {e.strerror}") from None
    shared = Shared(episode_ticks, Path(checkpoint).name if data else None, data)
    return Sweep(
        name="uav",
        key=KEY,
        values=VALUES,
        jobs=tasks(seeds, tuple(policies), tuple(obstacles), tuple(ugvs), seed_start),
        fn=run_episode,
        shared=shared,
        # What decides an episode besides its key: a resume must share it.
        constants={
            "ticks": episode_ticks,
            "checkpoint": None if data is None else hashlib.sha256(data).hexdigest(),
        },
        describe=lambda t: (
            f"policy={t['policy']} obstacles={t['obstacles']} n_ugvs={t['n_ugvs']} "
            f"seed={t['seed']} ({t['figure']})"
        ),
        desc="experiment uav",
        unit="episode",
    )


def summarise(rows: list[dict]) -> dict[tuple[str, int, str], tuple[float, float, int]]:
    """(figure, x, policy) -> (mean, 95% CI half-width, n)."""
    groups: dict[tuple[str, int, str], list[float]] = {}
    for r in rows:
        x = int(r["obstacles"]) if r["figure"] == "fig8" else int(r["n_ugvs"])
        groups.setdefault((r["figure"], x, r["policy"]), []).append(float(r["episodic_reward"]))
    return {key: (*mean_ci(values), len(values)) for key, values in groups.items()}


def plot(summary: dict, policies: tuple[str, ...], png: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    titles = {"fig8": ("Fig. 8: 4 UGVs", "obstacles"), "fig9": ("Fig. 9: 40 obstacles", "UGVs")}
    for ax, figure in zip(axes, ("fig8", "fig9"), strict=True):
        for k, policy in enumerate(policies):
            xs = sorted(x for f, x, p in summary if f == figure and p == policy)
            if not xs:
                continue
            mean = np.array([summary[(figure, x, policy)][0] for x in xs])
            ci = np.array([summary[(figure, x, policy)][1] for x in xs])
            ax.plot(xs, mean, marker="o", color=f"C{k}", label=policy)
            ax.fill_between(xs, mean - ci, mean + ci, color=f"C{k}", alpha=0.2)
        ax.set_title(titles[figure][0])
        ax.set_xlabel(f"number of {titles[figure][1]}")
        ax.set_ylabel("average episodic reward")
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def markdown(summary: dict, policies: tuple[str, ...], seeds: int, seed_start: int = 0) -> str:
    lines = [
        f"Average episodic reward (mean ± 95% CI over {seeds} episodes, seeds {seed_start}.."
        f"{seed_start + seeds - 1}; higher is better).",
        "",
    ]
    for figure, name in (("fig8", "obstacles (4 UGVs)"), ("fig9", "UGVs (40 obstacles)")):
        xs = sorted({x for f, x, _ in summary if f == figure})
        lines += [f"### {figure}: reward vs {name}", ""]
        lines += ["| x | " + " | ".join(policies) + " |", "|---" * (len(policies) + 1) + "|"]
        for x in xs:
            cells = []
            for p in policies:
                m, ci, _ = summary.get((figure, x, p), (float("nan"), float("nan"), 0))
                cells.append(f"{m:,.0f} ± {ci:,.0f}")
            lines.append(f"| {x} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def run_uav_experiment(
    out: Path,
    seeds: int = 50,
    workers: int = 1,
    policies: tuple[str, ...] = POLICIES,
    obstacles: tuple[int, ...] = OBSTACLES,
    ugvs: tuple[int, ...] = UGVS,
    episode_ticks: int = 1000,
    checkpoint: str | None = None,
    progress: bool = True,
    cluster: str | None = None,
    resume: bool = False,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
    seed_start: int = 0,
) -> dict:
    """Run every episode (serially, on `workers` local processes, or on the Dask `cluster`),
    write uav.csv, uav.png and uav.md under `out`; returns the summary."""
    sweep = uav_sweep(seeds, policies, obstacles, ugvs, episode_ticks, checkpoint, seed_start)
    cluster = None if cluster is None else parse_cluster(cluster)
    backend = Backend(workers, cluster, connect_timeout)
    rows = run_sweep(sweep, Path(out), backend, resume, progress)
    return write_outputs(Path(out), rows, tuple(policies), seeds, seed_start)


def write_outputs(
    out: Path, rows: list[dict], policies: tuple[str, ...], seeds: int, seed_start: int = 0
) -> dict:
    """uav.png and uav.md from the rows (uav.csv is the sweep's own); returns the summary."""
    summary = summarise(rows)
    plot(summary, policies, out / "uav.png")
    (out / "uav.md").write_text(markdown(summary, policies, seeds, seed_start))
    return summary


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (runs/experiment-uav)"
    )
    parser.add_argument("--seeds", type=int, default=50, help="episodes per point and policy")
    executor.add_seed_start_argument(parser)
    parser.add_argument("--workers", type=int, default=None, help="local worker processes (1)")
    parser.add_argument("--policies", type=lambda s: tuple(s.split(",")), default=POLICIES)
    parser.add_argument("--obstacles", type=_ints, default=OBSTACLES, help="Fig. 8's x values")
    parser.add_argument("--ugvs", type=_ints, default=UGVS, help="Fig. 9's x values")
    parser.add_argument("--ticks", type=int, default=1000, help="episode length")
    parser.add_argument("--checkpoint", default=None, help="PPO policy file (default: shipped)")
    parser.add_argument("--no-progress", action="store_true")
    executor.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    unknown = sorted(set(args.policies) - set(POLICIES))
    if unknown:
        print(
            f"vpm: error: --policies: unknown {unknown}; expected some of {POLICIES}",
            file=sys.stderr,
        )
        return 2
    out = None
    try:
        out, resume = executor.out_from_args(args, Path("runs/experiment-uav"))
        backend = executor.backend_from_args(args, 1)
        sweep = uav_sweep(
            args.seeds, args.policies, args.obstacles, args.ugvs, args.ticks, args.checkpoint,
            args.seed_start,
        )  # fmt: skip
        rows = run_sweep(sweep, out, backend, resume, progress=not args.no_progress)
    except SweepError as e:
        return executor.report_failure(e, out, "uav")
    write_outputs(out, rows, tuple(args.policies), args.seeds, args.seed_start)
    print((out / "uav.md").read_text())
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
