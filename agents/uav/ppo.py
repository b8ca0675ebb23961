"""Actor-critic PPO (after CleanRL's ppo.py) for the UAV search env, with GAE as its own function.

`train(config, out)` runs rollouts on `UAVSearchVecEnv`, writes `out/progress.csv` (one row per
update: mean episodic reward of the episodes that ended in it, losses, samples per second),
`out/checkpoint.pt` (everything needed to resume) and `out/policy.pt` (the actor alone, small).
"""

from __future__ import annotations

import csv
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents.uav.env import UAVSearchConfig, UAVSearchVecEnv, make_config
from agents.uav.observation import N_CHANNELS

CSV_FIELDS = (
    "update",
    "global_step",
    "episodes",
    "episodic_reward",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "learning_rate",
    "samples_per_s",
    "wall_s",
)


@dataclass
class PPOConfig:
    """Training settings; the env is the paper's UAV setup unless `env` overrides it."""

    seed: int = 1
    """Seeds torch, the envs and minibatch shuffling."""
    total_timesteps: int = 2_000_000
    """Env steps (summed over envs) to train for."""
    num_envs: int = 32
    """Worlds stepped together by the vectorised env."""
    num_steps: int = 128
    """Steps per env per rollout; a batch is num_envs * num_steps samples."""
    learning_rate: float = 3e-4
    """Adam step size (annealed linearly to 0 when anneal_lr)."""
    anneal_lr: bool = True
    """Anneal the learning rate over total_timesteps."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    num_minibatches: int = 4
    """Minibatches per epoch."""
    update_epochs: int = 4
    """Passes over each batch."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    clip_coef: float = 0.2
    """PPO's surrogate clipping range."""
    clip_vloss: bool = False
    """Clip the value loss as in the PPO paper's code."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Gradient clipping norm."""
    reward_scale: float = 1e-3
    """Rewards are multiplied by reward_scale / n_ugvs before learning (logs stay unscaled)."""
    hidden: int = 128
    """Width of the two hidden layers."""
    threads: int = 1
    """torch threads."""
    checkpoint_every: int = 20
    """Updates between checkpoints."""
    env: dict = field(default_factory=dict)
    """UAVSearchConfig overrides (e.g. {"rows": 30, "cols": 30})."""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return max(self.total_timesteps // self.batch_size, 1)


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class ActorCritic(nn.Module):
    """A shared two-layer MLP trunk over the flattened observation, an actor head and a critic."""

    def __init__(self, obs_shape: tuple[int, ...], n_actions: int = 4, hidden: int = 128) -> None:
        super().__init__()
        self.obs_shape = tuple(obs_shape)
        self.trunk = nn.Sequential(
            nn.Flatten(),
            layer_init(nn.Linear(int(np.prod(obs_shape)), hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)),
            nn.Tanh(),
        )
        self.actor = layer_init(nn.Linear(hidden, n_actions), std=0.01)
        self.critic = layer_init(nn.Linear(hidden, 1), std=1.0)

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(self.trunk(x))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.actor(self.trunk(x))

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None):
        hidden = self.trunk(x)
        probs = torch.distributions.Categorical(logits=self.actor(hidden))
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action), probs.entropy(), self.critic(hidden)


class NumpyActor:
    """The actor of an `ActorCritic` in plain numpy: the same logits, ~10x cheaper for one observation."""

    def __init__(self, agent: ActorCritic) -> None:
        sd = {k: v.detach().numpy().astype(np.float32) for k, v in agent.state_dict().items()}
        self.layers = [
            (sd["trunk.1.weight"].T, sd["trunk.1.bias"]),
            (sd["trunk.3.weight"].T, sd["trunk.3.bias"]),
        ]
        self.head = (sd["actor.weight"].T, sd["actor.bias"])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Logits (B, n_actions) for observations (B, *obs_shape)."""
        h = obs.reshape(len(obs), -1)
        for w, bias in self.layers:
            h = np.tanh(h @ w + bias)
        return h @ self.head[0] + self.head[1]


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    next_value: np.ndarray,
    next_done: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and returns for (T, N) rollouts.

    `dones[t]` says the observation at step t began a new episode (so nothing flows back across it);
    `next_value`/`next_done` are for the observation after the last step.
    """
    T = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float64)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(T)):
        if t == T - 1:
            nonterminal, nxt = 1.0 - next_done, next_value
        else:
            nonterminal, nxt = 1.0 - dones[t + 1], values[t + 1]
        delta = rewards[t] + gamma * nxt * nonterminal - values[t]
        last = delta + gamma * gae_lambda * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values


def save_policy(path: Path, agent: ActorCritic, env_config: UAVSearchConfig, hidden: int) -> None:
    """The actor-critic weights and what is needed to rebuild it and its observation."""
    state = {k: v.to(torch.float32) for k, v in agent.state_dict().items()}
    torch.save({"model": state, "env": asdict(env_config), "hidden": hidden}, path)


def load_policy(path: str | Path) -> tuple[ActorCritic, UAVSearchConfig]:
    """Load a `save_policy` file (or a training checkpoint) as an eval-mode ActorCritic and its env."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no PPO checkpoint at {path} (train one with `vpm train-uav`)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    env_config = make_config(**blob["env"])
    side = env_config.ego_side()
    agent = ActorCritic((N_CHANNELS, side, side), hidden=int(blob["hidden"]))
    agent.load_state_dict(blob["model"])
    agent.eval()
    return agent, env_config


def _write_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)


@dataclass(eq=False)
class Rollout:
    """One rollout's samples, (T, N) per field: the observation at each step, what was done."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: np.ndarray
    """Scaled as learnt from (see PPOConfig.reward_scale)."""
    dones: np.ndarray
    """dones[t]: the observation at step t began a new episode."""
    values: np.ndarray

    @classmethod
    def empty(cls, steps: int, envs: int, obs_shape: tuple[int, ...]) -> Rollout:
        return cls(
            obs=torch.zeros((steps, envs, *obs_shape)),
            actions=torch.zeros((steps, envs), dtype=torch.long),
            logprobs=torch.zeros((steps, envs)),
            rewards=np.zeros((steps, envs)),
            dones=np.zeros((steps, envs)),
            values=np.zeros((steps, envs)),
        )


@dataclass(frozen=True)
class Progress:
    """Where training stands; a checkpoint carries it."""

    update: int = 0
    """The last update done."""
    global_step: int = 0
    episodes: int = 0
    wall_s: float = 0.0


def _rollout(
    agent: ActorCritic,
    envs: UAVSearchVecEnv,
    buf: Rollout,
    next_obs: torch.Tensor,
    next_done: np.ndarray,
    scale: float,
) -> tuple[torch.Tensor, np.ndarray, list[float]]:
    """Fill `buf` with one rollout from `next_obs`; returns the observation and done flags after
    it, and the (unscaled) rewards of the episodes that ended in it."""
    ended: list[float] = []
    for step in range(buf.rewards.shape[0]):
        buf.obs[step] = next_obs
        buf.dones[step] = next_done
        with torch.no_grad():
            action, logprob, _, value = agent.get_action_and_value(next_obs)
        buf.values[step] = value.flatten().numpy()
        buf.actions[step], buf.logprobs[step] = action, logprob
        obs, reward, term, trunc, infos = envs.step(action.numpy())
        buf.rewards[step] = reward * scale
        next_done = (term | trunc).astype(np.float64)
        next_obs = torch.from_numpy(obs)
        if "episode" in infos:
            ended += infos["episode"]["r"][infos["_episode"]].tolist()
    return next_obs, next_done, ended


def save_checkpoint(
    path: Path,
    agent: ActorCritic,
    optimizer: torch.optim.Optimizer,
    rng: np.random.Generator,
    progress: Progress,
    config: PPOConfig,
) -> None:
    """Everything `load_checkpoint` needs to carry on exactly where training stopped."""
    torch.save(
        {
            "model": agent.state_dict(),
            "optimizer": optimizer.state_dict(),
            **asdict(progress),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "config": asdict(config),
        },
        path,
    )


def load_checkpoint(
    path: Path, agent: ActorCritic, optimizer: torch.optim.Optimizer, rng: np.random.Generator
) -> Progress:
    """Restore a `save_checkpoint` file into `agent`, `optimizer`, `rng` and torch's generator."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    agent.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    rng.bit_generator.state = ckpt["rng"]
    torch.set_rng_state(ckpt["torch_rng"])
    return Progress(ckpt["update"], ckpt["global_step"], ckpt["episodes"], ckpt["wall_s"])


def _learning_rate(config: PPOConfig, update: int) -> float:
    """The step size of update 1..num_updates: annealed linearly to 0 when config.anneal_lr."""
    if not config.anneal_lr:
        return config.learning_rate
    return config.learning_rate * (1.0 - (update - 1.0) / config.num_updates)


def _progress_bar(done_updates: int, config: PPOConfig):
    from tqdm import tqdm

    return tqdm(desc="train-uav", unit="update", initial=done_updates, total=config.num_updates)


def train(
    config: PPOConfig,
    out: Path,
    resume: bool = False,
    progress: bool = True,
    max_wall_s: float | None = None,
) -> dict:
    """Train; returns a summary. With `resume`, continues from `out/checkpoint.pt`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    env_config = make_config(**config.env)
    envs = UAVSearchVecEnv(config.num_envs, env_config, seed=config.seed)
    obs_shape = envs.single_observation_space.shape
    torch.manual_seed(config.seed)
    agent = ActorCritic(obs_shape, hidden=config.hidden)
    optimizer = torch.optim.Adam(agent.parameters(), lr=config.learning_rate, eps=1e-5)
    rng = np.random.default_rng(config.seed)
    done, ckpt_path = Progress(), out / "checkpoint.pt"
    if resume and ckpt_path.is_file():
        done = load_checkpoint(ckpt_path, agent, optimizer, rng)
        envs = UAVSearchVecEnv(config.num_envs, env_config, seed=int(rng.integers(2**63)))
    elif (out / "progress.csv").exists():
        (out / "progress.csv").unlink()

    T, N = config.num_steps, config.num_envs
    buf = Rollout.empty(T, N, obs_shape)
    scale = config.reward_scale / env_config.n_ugvs
    next_obs, next_done = torch.from_numpy(envs.reset()[0]), np.zeros(N)
    start = done
    t_start = time.perf_counter()
    bar = _progress_bar(start.update, config) if progress else None
    for update in range(start.update + 1, config.num_updates + 1):
        t_update = time.perf_counter()
        lr = _learning_rate(config, update)
        if config.anneal_lr:
            optimizer.param_groups[0]["lr"] = lr
        next_obs, next_done, ended = _rollout(agent, envs, buf, next_obs, next_done, scale)
        with torch.no_grad():
            next_value = agent.get_value(next_obs).flatten().numpy()
        adv, ret = compute_gae(
            buf.rewards, buf.values, buf.dones, next_value, next_done, config.gamma,
            config.gae_lambda,
        )  # fmt: skip
        stats = _update(agent, optimizer, config, rng, buf, adv, ret)
        wall = start.wall_s + time.perf_counter() - t_start
        done = Progress(update, done.global_step + T * N, done.episodes + len(ended), wall)
        row = {
            "update": update,
            "global_step": done.global_step,
            "episodes": done.episodes,
            "episodic_reward": float(np.mean(ended)) if ended else "",
            **stats,
            "learning_rate": lr,
            "samples_per_s": T * N / (time.perf_counter() - t_update),
            "wall_s": wall,
        }
        _write_row(out / "progress.csv", row)
        if bar is not None:
            bar.update(1)
            if ended:
                bar.set_postfix(reward=f"{np.mean(ended):.0f}")
        last = update == config.num_updates or (
            max_wall_s is not None and time.perf_counter() - t_start > max_wall_s
        )
        if update % config.checkpoint_every == 0 or last:
            save_checkpoint(ckpt_path, agent, optimizer, rng, done, config)
            save_policy(out / "policy.pt", agent, env_config, config.hidden)
        if last:
            break
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t_start
    return {
        "updates": done.update,
        "global_step": done.global_step,
        "episodes": done.episodes,
        "wall_s": start.wall_s + elapsed,
        "samples_per_s": (done.global_step - start.update * T * N) / max(elapsed, 1e-9),
    }


def _update(
    agent: ActorCritic,
    optimizer: torch.optim.Optimizer,
    config: PPOConfig,
    rng: np.random.Generator,
    buf: Rollout,
    adv: np.ndarray,
    ret: np.ndarray,
) -> dict:
    """PPO's clipped-surrogate epochs over one batch."""
    b_obs = buf.obs.reshape(-1, *buf.obs.shape[2:])
    b_actions, b_logprobs = buf.actions.reshape(-1), buf.logprobs.reshape(-1)
    b_adv = torch.as_tensor(adv.reshape(-1), dtype=torch.float32)
    b_ret = torch.as_tensor(ret.reshape(-1), dtype=torch.float32)
    b_values = torch.as_tensor(buf.values.reshape(-1), dtype=torch.float32)
    kls, pg, vl, ent = [], [], [], []
    for _ in range(config.update_epochs):
        order = rng.permutation(config.batch_size)
        for start in range(0, config.batch_size, config.minibatch_size):
            mb = torch.as_tensor(order[start : start + config.minibatch_size])
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
            logratio = newlogprob - b_logprobs[mb]
            ratio = logratio.exp()
            with torch.no_grad():
                kls.append(((ratio - 1) - logratio).mean().item())
            mb_adv = b_adv[mb]
            if config.norm_adv:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            pg_loss = torch.max(
                -mb_adv * ratio, -mb_adv * ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)
            ).mean()
            newvalue = newvalue.view(-1)
            if config.clip_vloss:
                clipped = b_values[mb] + (newvalue - b_values[mb]).clamp(
                    -config.clip_coef, config.clip_coef
                )
                v_loss = (
                    0.5 * torch.max((newvalue - b_ret[mb]) ** 2, (clipped - b_ret[mb]) ** 2).mean()
                )
            else:
                v_loss = 0.5 * ((newvalue - b_ret[mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - config.ent_coef * entropy_loss + config.vf_coef * v_loss
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
            optimizer.step()
            pg.append(pg_loss.item())
            vl.append(v_loss.item())
            ent.append(entropy_loss.item())
    return {
        "policy_loss": float(np.mean(pg)),
        "value_loss": float(np.mean(vl)),
        "entropy": float(np.mean(ent)),
        "approx_kl": float(np.mean(kls)),
    }
