"""`vpm train-uav`: train the UAV's PPO policy and plot its learning curve."""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import fields
from pathlib import Path

from agents.uav.ppo import PPOConfig, train


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/train-uav"), help="output folder")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--max-wall-s", type=float, default=None, help="stop after this long")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="UAVSearch env override, e.g. --env n_ugvs=4 (repeatable)",
    )
    defaults = PPOConfig()
    for f in fields(PPOConfig):
        if f.name == "env":
            continue
        value = getattr(defaults, f.name)
        kind = (
            (lambda s: s.lower() in ("1", "true", "yes"))
            if isinstance(value, bool)
            else type(value)
        )
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=value)


def _parse_env(pairs: list[str]) -> dict:
    env = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--env expects KEY=VALUE, got {pair!r}")
        env[key] = json.loads(value)
    return env


def plot_learning_curve(progress_csv: Path, png: Path, baselines: dict[str, float] | None = None):
    """Episodic reward per update (raw and smoothed) against env steps."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with progress_csv.open() as f:
        rows = [r for r in csv.DictReader(f) if r["episodic_reward"]]
    if not rows:
        return
    steps = np.array([float(r["global_step"]) for r in rows])
    reward = np.array([float(r["episodic_reward"]) for r in rows])
    k = max(1, len(reward) // 20)
    smooth = np.convolve(reward, np.ones(k) / k, mode="valid")
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(steps, reward, alpha=0.3, label="PPO (per update)")
    ax.plot(steps[k - 1 :], smooth, label=f"PPO (mean of {k})")
    for name, value in (baselines or {}).items():
        ax.axhline(value, linestyle="--", linewidth=1, label=name, color=f"C{len(ax.lines)}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("episodic reward")
    ax.set_title("UAV PPO learning curve")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main(args: argparse.Namespace) -> int:
    values = {f.name: getattr(args, f.name) for f in fields(PPOConfig) if f.name != "env"}
    config = PPOConfig(**values, env=_parse_env(args.env))
    summary = train(
        config,
        args.out,
        resume=args.resume,
        progress=not args.no_progress,
        max_wall_s=args.max_wall_s,
    )
    plot_learning_curve(args.out / "progress.csv", args.out / "learning_curve.png")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
