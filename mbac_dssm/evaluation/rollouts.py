"""Acting in the real env for evaluation: episode returns (and the episodes played), and a video of
real frames beside the world model's reconstruction (what the agent believes it sees)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


@torch.no_grad()
def evaluate_policy(env: EnvBase, policy, *, episodes: int, max_steps: int,
                    deterministic: bool = True) -> dict:
    """Mean and spread of the undiscounted return over ``episodes`` episodes of ``max_steps``.

    ``env`` is one env (episodes one after another) or a batch of B envs (a TorchRL
    ``ParallelEnv`` / ``SerialEnv``): then each rollout plays B episodes at once, one per env,
    ``ceil(episodes / B)`` rollouts in all, and the first ``episodes`` returns count (rollout
    by rollout, env by env). Every env draws its starts from its own seeded RNG, so the returns
    follow the same start-state distribution as one env's.

    Example:
        >>> from mbac_dssm.envs import make_parallel_env
        >>> from mbac_dssm.envs.policies import UniformRandomPolicy
        >>> env = make_parallel_env("pendulum-state", 2, seed=0, max_steps=10)
        >>> out = evaluate_policy(env, UniformRandomPolicy(env.action_spec[0], seed=0),
        ...                       episodes=3, max_steps=10, deterministic=False)
        >>> len(out["returns"])
        3
        >>> env.close()
    """
    returns = []
    for td in play_episodes(env, policy, episodes=episodes, max_steps=max_steps,
                            deterministic=deterministic):
        reward = td["next", "reward"]  # [*batch, max_steps, 1]
        for episode in reward.reshape(-1, *reward.shape[-2:]):  # one env: a batch of one
            returns.append(float(episode.sum().cpu()))
    returns = returns[:episodes]
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns)),
            "returns": returns}


@torch.no_grad()
def play_episodes(env: EnvBase, policy, *, episodes: int, max_steps: int,
                  deterministic: bool = True) -> list[TensorDictBase]:
    """The rollouts :func:`evaluate_policy` plays, kept: ``ceil(episodes / B)`` TensorDicts of
    ``[*batch, max_steps]`` (B envs of a batched env play B episodes a rollout; one env, one),
    for a reader who wants the episodes themselves, not only their returns.

    Example:
        >>> from mbac_dssm.envs import make_env
        >>> from mbac_dssm.envs.policies import UniformRandomPolicy
        >>> env = make_env("pendulum-state", seed=0, max_steps=10)
        >>> played = play_episodes(env, UniformRandomPolicy(env.action_spec, seed=0),
        ...                        episodes=2, max_steps=10, deterministic=False)
        >>> [td["physics_state"].shape for td in played]
        [torch.Size([10, 2]), torch.Size([10, 2])]
        >>> env.close()
    """
    rollouts, played = [], 0
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        while played < episodes:
            rollouts.append(env.rollout(max_steps, policy=policy, break_when_any_done=False))
            played += rollouts[-1].batch_size[:-1].numel()
    return rollouts


@torch.no_grad()
def rollout_frames(env: EnvBase, policy, world_model, obs_key: str, *, max_steps: int,
                   reward_scale: float = 1.0) -> np.ndarray:
    """One deterministic episode as ``[T, H, W, 3]`` uint8 frames: real frame | the model's
    reconstruction of ``z``.

    State tasks are drawn as a stick figure of the observed and reconstructed pendulum (or
    pole) from their cos / sin entries. A green bar at the bottom shows the step's reward
    divided by ``reward_scale`` (the largest reward of a decision, e.g. the action repeat).
    """
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, policy=policy, break_when_any_done=False)
    recon = world_model.decode(td["z"].to(next(world_model.parameters()).device)).float().cpu()
    td = td.cpu()
    if obs_key == "pixels":
        real = td["pixels"].permute(0, 2, 3, 1).numpy()
        fake = (recon.clamp(0, 1) * 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        scale = 4
    else:
        real = np.stack([_stick(o) for o in td["observation"].numpy()])
        fake = np.stack([_stick(o) for o in recon.numpy()])
        scale = 1
    gap = np.full((real.shape[0], real.shape[1], 2, 3), 255, np.uint8)
    frames = np.concatenate([real, gap, fake], axis=2)
    frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    rewards = td["next", "reward"].squeeze(-1).numpy() / reward_scale
    return np.stack([_reward_bar(f, r) for f, r in zip(frames, rewards)])


def write_gif(frames: np.ndarray, out: str | Path, fps: int = 20) -> Path:
    """``[T, H, W, 3]`` uint8 frames as a looping GIF at ``out``."""
    import imageio

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out, list(frames), duration=1000 / fps, loop=0)
    return out


def rollout_video(env: EnvBase, policy, world_model, obs_key: str, out: str | Path, *,
                  max_steps: int, fps: int = 20, reward_scale: float = 1.0) -> Path:
    """A GIF of :func:`rollout_frames` at ``out``."""
    return write_gif(rollout_frames(env, policy, world_model, obs_key, max_steps=max_steps,
                                    reward_scale=reward_scale), out, fps)


def _stick(obs: np.ndarray, size: int = 96) -> np.ndarray:
    """A pole drawn from ``[cos, sin]`` (pendulum) or ``[x, sin, cos]`` (cart-pole)."""
    img = np.full((size, size, 3), 235, np.uint8)
    if obs.shape[0] == 2:
        cos, sin, x = obs[0], obs[1], 0.0
    else:
        x, sin, cos = obs[0], obs[1], obs[2]
    norm = max(1e-6, float(np.hypot(cos, sin)))
    cx, cy = size / 2 + x * size / 5, size / 2
    for s in np.linspace(0, 0.4 * size, 60):
        px, py = int(cx + s * sin / norm), int(cy - s * cos / norm)
        if 0 <= px < size and 0 <= py < size:
            img[max(0, py - 1):py + 2, max(0, px - 1):px + 2] = (200, 110, 40)
    return img


def _reward_bar(frame: np.ndarray, reward: float) -> np.ndarray:
    frame = frame.copy()
    width = int(np.clip(reward, 0, 1) * frame.shape[1])
    frame[-3:, :width] = (40, 180, 60)
    return frame
