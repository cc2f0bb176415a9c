"""Model-based actor-critic parts (Algorithm 1): the agent, replay on disk, evaluation, video."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.data.dataset import TRAJ_KEY
from mbac_dssm.modules.agent import make_actor, make_critic, make_reward_module


class LatentAgent(nn.Module):
    """Reward model, actor and critic over the latent state (Table B.3 sizes); the reward
    model is bounded to ``reward_range`` when given (see :class:`~mbac_dssm.modules.agent.
    RewardModel`)."""

    def __init__(self, d_z: int, action_spec, *, reward_hidden=(256, 256),
                 actor_hidden=(128, 128), critic_hidden=(256, 256),
                 reward_range: tuple[float, float] | None = None):
        super().__init__()
        d_u = action_spec.shape[-1]
        self.reward_model = make_reward_module(d_z, d_u, reward_hidden,
                                               reward_range=reward_range)
        self.actor = make_actor(d_z, action_spec, actor_hidden)
        self.critic = make_critic(d_z, critic_hidden)


def make_replay_buffer(folder: str | Path, capacity: int, seq_len: int) -> ReplayBuffer:
    """A TorchRL replay buffer memory-mapped under ``folder/storage``, sampling ``seq_len``
    windows inside one trajectory (``"episode"`` key). Dump it with ``buffer.dumps(folder)``."""
    storage = LazyMemmapStorage(capacity, scratch_dir=Path(folder) / "storage", existsok=True)
    sampler = SliceSampler(slice_len=seq_len, traj_key=TRAJ_KEY, strict_length=True)
    return ReplayBuffer(storage=storage, sampler=sampler)


def sample_windows(buffer: ReplayBuffer, batch_size: int, seq_len: int,
                   device: str | torch.device) -> TensorDictBase:
    """``[B, T]`` windows from a buffer built by :func:`make_replay_buffer`."""
    return buffer.sample(batch_size * seq_len).reshape(batch_size, seq_len).to(device)


@torch.no_grad()
def evaluate_policy(env: EnvBase, policy, *, episodes: int, max_steps: int,
                    deterministic: bool = True) -> dict:
    """Mean and spread of the undiscounted return over ``episodes`` episodes of ``max_steps``."""
    returns = []
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        for _ in range(episodes):
            td = env.rollout(max_steps, policy=policy, break_when_any_done=False)
            returns.append(float(td["next", "reward"].sum()))
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns)),
            "returns": returns}


@torch.no_grad()
def rollout_video(env: EnvBase, policy, world_model, obs_key: str, out: str | Path, *,
                  max_steps: int, fps: int = 20, reward_scale: float = 1.0) -> Path:
    """A GIF of one deterministic episode: real frame | the model's reconstruction of ``z``.

    State tasks are drawn as a stick figure of the observed and reconstructed pendulum (or
    pole) from their cos / sin entries. A green bar at the bottom shows the step's reward
    divided by ``reward_scale`` (the largest reward of a decision, e.g. the action repeat).
    """
    import imageio

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, policy=policy, break_when_any_done=False)
    recon = world_model.decode(td["z"])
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
    frames = [_reward_bar(f, r) for f, r in zip(frames, rewards)]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    return out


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
