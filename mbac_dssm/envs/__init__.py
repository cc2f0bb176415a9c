"""The five partially observed tasks, as TorchRL envs (and Gymnasium envs).

>>> from mbac_dssm.envs import make_env, ENV_NAMES
>>> env = make_env("pendulum-state", seed=0)
>>> td = env.rollout(5)
>>> td["observation"].shape, td["next", "physics_state"].shape
(torch.Size([5, 2]), torch.Size([5, 2]))
"""
from __future__ import annotations

import functools
from typing import Any

import torch

from mbac_dssm.envs.tasks import (ENV_NAMES, IMAGE_SIZES, STANDARD_EPISODE_ENV_STEPS, TASKS,
                                  TaskSpec, get_task, resolve_variant)
from mbac_dssm.envs.torchrl_env import PartialObservationDMCEnv

__all__ = ["ENV_NAMES", "IMAGE_SIZES", "STANDARD_EPISODE_ENV_STEPS", "TASKS", "TaskSpec",
           "PartialObservationDMCEnv", "make_env", "make_parallel_env", "get_task",
           "standard_episode_steps", "WORKER_SEED_STRIDE", "GYM_IDS"]

WORKER_SEED_STRIDE = 10_000
"""seed offset between the workers of :func:`make_parallel_env`: worker i is seeded
``seed + i * WORKER_SEED_STRIDE``, far enough apart that runs with nearby seeds (0, 1, 2 of a
comparison) never share a worker's start states"""


def standard_episode_steps(action_repeat: int) -> int:
    """Agent decisions in one standard 1000-env-step DMC episode."""
    return STANDARD_EPISODE_ENV_STEPS // int(action_repeat)


def make_env(name: str, *, image_size: int = 32, action_repeat: int | None = None,
             max_steps: int | None = None, seed: int | None = None,
             device: str | torch.device = "cpu", **variant: Any) -> PartialObservationDMCEnv:
    """Build one of :data:`ENV_NAMES` as a TorchRL env.

    Args:
        name: ``pendulum-state``, ``pendulum-pixels``, ``pendulum-pixels-heavy``,
            ``cartpole-state`` or ``cartpole-pixels``.
        image_size: frame side for pixel tasks, 32 or 64.
        action_repeat: control steps per decision (default: the task's, 4). Env steps count
            control steps, so one decision is ``action_repeat`` env steps.
        max_steps: decisions per episode (default: a standard 1000-env-step DMC episode).
        seed: seeds the start-state distribution.
        device: where the env writes its tensors.
        **variant: ``reset_mode`` (pendulum: ``"swingup"`` = DMC's start, ``"random"`` = uniform
            angle and velocity; cart-pole: ``"swingup"``, ``"upright"`` = DMC's balance start,
            ``"random"`` = uniform angle, cart position and velocities,
            :data:`~mbac_dssm.envs.tasks.CARTPOLE_RANDOM_START`), ``mass_scale``,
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


def make_parallel_env(name: str, workers: int, *, seed: int, **kwargs: Any):
    """``workers`` envs of :func:`make_env` as one TorchRL
    :class:`~torchrl.envs.ParallelEnv` (batch size ``[workers]``, each env in its own process).

    Worker ``i`` is seeded ``seed + i * WORKER_SEED_STRIDE``, so worker 0 draws the start
    states of ``make_env(name, seed=seed, ...)`` and the others their own. The workers fork
    from a multiprocessing ``forkserver`` that imported this package once: a worker starts in
    about a second rather than importing torch, TorchRL and MuJoCo anew (``spawn``), and
    inherits none of this process's threads, GL contexts or CUDA state (``fork``).

    Args:
        name: one of :data:`ENV_NAMES`.
        workers: number of envs (processes).
        seed: worker 0's seed.
        **kwargs: :func:`make_env`'s other arguments (``action_repeat``, ``max_steps``, a
            variant such as ``reset_mode``), the same for every worker.

    Example:
        >>> env = make_parallel_env("pendulum-state", 2, seed=0, max_steps=5)
        >>> env.rollout(5)["observation"].shape
        torch.Size([2, 5, 2])
        >>> env.close()
    """
    import multiprocessing

    from torchrl.envs import ParallelEnv

    get_task(name)  # an unknown name fails here, not in a worker process
    makers = [functools.partial(make_env, name, seed=seed + i * WORKER_SEED_STRIDE, **kwargs)
              for i in range(workers)]
    multiprocessing.get_context("forkserver").set_forkserver_preload([__name__])
    return ParallelEnv(workers, makers, mp_start_method="forkserver",
                       daemon=True)  # daemons: never outlive this process


from mbac_dssm.envs.gym_env import GYM_IDS, register_gym_envs  # noqa: E402

register_gym_envs()
