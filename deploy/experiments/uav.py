"""`vpm experiment uav`: the paper's Figs. 8-9, episodic reward of each UAV policy vs obstacles, UGVs.

Fig. 8 varies the number of obstacles with 4 UGVs; Fig. 9 the number of UGVs with 40 obstacles.
Each point is `seeds` episodes of the paper's UAV setup (100x100, FOV 30, speed 6, 10 particles,
1000 ticks); every policy meets the same worlds (episode seed = seed index), so the comparison is
paired. Writes `uav.csv` (one row per episode), `uav.png` (means with 95% confidence bands) and
`uav.md` (the table).
"""

from __future__ import annotations

import argparse
import csv
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.uav.policies import POLICIES

OBSTACLES = (10, 20, 30, 40, 50)
UGVS = (2, 4, 6, 8, 10)
FIELDS = ("figure", "obstacles", "n_ugvs", "policy", "seed", "episodic_reward", "wall_s")


@dataclass(frozen=True)
class Task:
    figure: str
    obstacles: int
    n_ugvs: int
    policy: str
    seed: int
    episode_ticks: int
    checkpoint: str | None


def run_episode(task: Task) -> dict:
    """One episode of one policy; returns a CSV row."""
    import torch

    from agents.uav.env import UAVSearchEnv
    from agents.uav.policies import make_policy

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    env = UAVSearchEnv(
        obstacles=task.obstacles, n_ugvs=task.n_ugvs, episode_ticks=task.episode_ticks
    )
    env.reset(seed=task.seed)
    c = env.config
    policy = make_policy(
        task.policy,
        env.occupancy.shape,
        np.random.default_rng(task.seed + 7_919),
        c.fov,
        c.speed,
        c.heatmap_cell,
        task.checkpoint,
    )
    total, truncated = 0.0, False
    while not truncated:
        _, reward, _, truncated, _ = env.step(policy.act(env.uav_state()) - 1)
        total += reward
    return {
        "figure": task.figure,
        "obstacles": task.obstacles,
        "n_ugvs": task.n_ugvs,
        "policy": task.policy,
        "seed": task.seed,
        "episodic_reward": total,
        "wall_s": round(time.perf_counter() - t0, 4),
    }


def tasks(
    seeds: int,
    policies: tuple[str, ...],
    obstacles: tuple[int, ...],
    ugvs: tuple[int, ...],
    episode_ticks: int,
    checkpoint: str | None,
) -> list[Task]:
    out = []
    for figure, points in (
        ("fig8", [(o, 4) for o in obstacles]),
        ("fig9", [(40, n) for n in ugvs]),
    ):
        for n_obstacles, n_ugvs in points:
            for policy in policies:
                for seed in range(seeds):
                    out.append(
                        Task(figure, n_obstacles, n_ugvs, policy, seed, episode_ticks, checkpoint)
                    )
    return out


def summarise(rows: list[dict]) -> dict[tuple[str, int, str], tuple[float, float, int]]:
    """(figure, x, policy) -> (mean, 95% CI half-width, n)."""
    groups: dict[tuple[str, int, str], list[float]] = {}
    for r in rows:
        x = int(r["obstacles"]) if r["figure"] == "fig8" else int(r["n_ugvs"])
        groups.setdefault((r["figure"], x, r["policy"]), []).append(float(r["episodic_reward"]))
    out = {}
    for key, values in groups.items():
        v = np.asarray(values)
        ci = 1.96 * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
        out[key] = (float(v.mean()), float(ci), len(v))
    return out


def plot(summary: dict, policies: tuple[str, ...], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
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
    plt.close(fig)


def markdown(summary: dict, policies: tuple[str, ...], seeds: int) -> str:
    lines = [
        f"Average episodic reward (mean ± 95% CI over {seeds} episodes; higher is better).",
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
) -> dict:
    """Run every episode, write uav.csv, uav.png and uav.md under `out`; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    unknown = set(policies) - set(POLICIES)
    if unknown:
        raise ValueError(f"unknown UAV policies {sorted(unknown)}; expected some of {POLICIES}")
    todo = tasks(seeds, tuple(policies), tuple(obstacles), tuple(ugvs), episode_ticks, checkpoint)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="experiment uav", unit="episode")
    rows = []
    if workers <= 1:
        for task in todo:
            rows.append(run_episode(task))
            if bar is not None:
                bar.update()
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            for row in pool.map(run_episode, todo, chunksize=8):
                rows.append(row)
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    with (out / "uav.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    summary = summarise(rows)
    plot(summary, tuple(policies), out / "uav.png")
    (out / "uav.md").write_text(markdown(summary, tuple(policies), seeds))
    return summary


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/experiment-uav"))
    parser.add_argument("--seeds", type=int, default=50, help="episodes per point and policy")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--policies", type=lambda s: tuple(s.split(",")), default=POLICIES)
    parser.add_argument("--obstacles", type=_ints, default=OBSTACLES, help="Fig. 8's x values")
    parser.add_argument("--ugvs", type=_ints, default=UGVS, help="Fig. 9's x values")
    parser.add_argument("--ticks", type=int, default=1000, help="episode length")
    parser.add_argument("--checkpoint", default=None, help="PPO policy file (default: shipped)")
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    run_uav_experiment(
        args.out,
        args.seeds,
        args.workers,
        args.policies,
        args.obstacles,
        args.ugvs,
        args.ticks,
        args.checkpoint,
        progress=not args.no_progress,
    )
    print((args.out / "uav.md").read_text())
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
