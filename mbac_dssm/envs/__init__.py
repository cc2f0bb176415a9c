"""The four partially observed tasks, as TorchRL envs (and Gymnasium envs).

>>> from mbac_dssm.envs import make_env, ENV_NAMES
>>> env = make_env("pendulum-state", seed=0)
>>> td = env.rollout(5)
>>> td["observation"].shape, td["next", "physics_state"].shape
(torch.Size([5, 2]), torch.Size([5, 2]))
"""
from __future__ import annotations

from typing import Any

import torch

from mbac_dssm.envs.tasks import (ENV_NAMES, IMAGE_SIZES, STANDARD_EPISODE_ENV_STEPS, TASKS,
                                  TaskSpec, get_task, resolve_variant)
from mbac_dssm.envs.torchrl_env import PartialObservationDMCEnv

__all__ = ["ENV_NAMES", "IMAGE_SIZES", "STANDARD_EPISODE_ENV_STEPS", "TASKS", "TaskSpec",
           "PartialObservationDMCEnv", "make_env", "get_task", "standard_episode_steps",
           "GYM_IDS"]


def standard_episode_steps(action_repeat: int) -> int:
    """Agent decisions in one standard 1000-env-step DMC episode."""
    return STANDARD_EPISODE_ENV_STEPS // int(action_repeat)


def make_env(name: str, *, image_size: int = 32, action_repeat: int | None = None,
             max_steps: int | None = None, seed: int | None = None,
             device: str | torch.device = "cpu", **variant: Any) -> PartialObservationDMCEnv:
    """Build one of :data:`ENV_NAMES` as a TorchRL env.

    Args:
        name: ``pendulum-state``, ``pendulum-pixels``, ``pendulum-pixels-heavy`` or
            ``cartpole-state``.
        image_size: frame side for pixel tasks, 32 or 64.
        action_repeat: control steps per decision (default: the task's, 4). Env steps count
            control steps, so one decision is ``action_repeat`` env steps.
        max_steps: decisions per episode (default: a standard 1000-env-step DMC episode).
        seed: seeds the start-state distribution.
        device: where the env writes its tensors.
        **variant: ``reset_mode`` (pendulum: ``"swingup"`` = DMC's start, ``"random"`` = uniform
            angle and velocity; cart-pole: ``"swingup"``, ``"upright"``), ``mass_scale``,
            ``background`` (pendulum: ``"default"``, ``"green"``), ``init_velocity`` (pendulum,
            the bound of the uniform start velocity in rad/s).

    Raises:
        ValueError: for an unknown name, image size or variant option (the message lists what
            is allowed).
    """
    spec = get_task(name)
    if image_size not in IMAGE_SIZES:
        raise ValueError(f"image_size={image_size!r} is not supported; choose one of "
                         f"{list(IMAGE_SIZES)}")
    action_repeat = spec.default_action_repeat if action_repeat is None else int(action_repeat)
    if action_repeat < 1:
        raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
    max_steps = standard_episode_steps(action_repeat) if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    options = resolve_variant(spec, variant)
    return PartialObservationDMCEnv(spec, image_size=image_size, action_repeat=action_repeat,
                                    max_steps=max_steps, seed=seed, options=options,
                                    device=device)


from mbac_dssm.envs.gym_env import GYM_IDS, register_gym_envs  # noqa: E402

register_gym_envs()
