"""Collect random-action trajectories into a dataset folder (thesis §4.1.2)."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from tqdm.auto import tqdm

from mbac_dssm import __version__
from mbac_dssm.data.dataset import META_FILE, SPLITS, SequenceDataset, obs_key_for
from mbac_dssm.envs import get_task, make_env
from mbac_dssm.envs.policies import UniformRandomPolicy


def episode_to_steps(rollout: TensorDictBase, obs_key: str, episode: int) -> TensorDictBase:
    """Keep what a sequence model needs from a ``[T]`` rollout, tagged with its episode."""
    steps = rollout.select(obs_key, "action", "physics_state", ("next", "reward"))
    t = rollout.shape[0]
    steps.set("episode", torch.full((t,), episode, dtype=torch.int64))
    steps.set("step", torch.arange(t, dtype=torch.int64))
    return steps


def _prepare_folder(out: Path, overwrite: bool) -> Path:
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty; pass --overwrite (overwrite=True) to replace "
                              f"it, or choose another --out")
    staging = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    return staging


def collect_dataset(env_name: str, episodes: int, steps: int, out: str | Path, *,
                    seed: int = 0, val_fraction: float = 0.1, image_size: int = 32,
                    action_repeat: int | None = None, overwrite: bool = False,
                    progress: bool = True, **variant) -> SequenceDataset:
    """Collect ``episodes`` random-action trajectories of ``steps`` decisions into ``out``.

    Starts follow §4.1.2: the pendulum from a uniform angle and velocity, the cart-pole upright;
    actions are uniform in ``[-1, 1]``. The last ``val_fraction`` of the episodes form the
    validation split. Data is written to a staging folder beside ``out`` and moved into place
    when complete, so an interrupted run leaves ``out`` as it was.

    Raises:
        FileExistsError: ``out`` holds files and ``overwrite`` is false.
        ValueError: bad env name, sizes or split.
    """
    spec = get_task(env_name)
    if episodes < 2 or steps < 2:
        raise ValueError(f"need at least 2 episodes of 2 steps, got {episodes} x {steps}")
    n_val = max(1, int(round(episodes * val_fraction)))
    if not 0 < val_fraction < 1 or n_val >= episodes:
        raise ValueError(f"val_fraction={val_fraction} leaves no training episodes")
    counts = {"train": episodes - n_val, "val": n_val}
    out = Path(out)
    staging = _prepare_folder(out, overwrite)

    variant = {"reset_mode": spec.data_reset_mode, **variant}
    env = make_env(env_name, image_size=image_size, action_repeat=action_repeat,
                   max_steps=steps, seed=seed, **variant)
    policy = UniformRandomPolicy(env.action_spec, seed=seed + 1)
    obs_key = obs_key_for(spec.pixels)
    start = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"collect {env_name}", unit="ep", disable=not progress)
    episode = 0
    for split in SPLITS:
        buffer = ReplayBuffer(storage=LazyMemmapStorage(
            counts[split] * steps, scratch_dir=staging / split / "storage"))
        for _ in range(counts[split]):
            rollout = env.rollout(steps, policy=policy, break_when_any_done=False)
            buffer.extend(episode_to_steps(rollout, obs_key, episode))
            episode += 1
            bar.update()
        buffer.storage.dumps(staging / split / "storage")  # JSON + memmaps, no pickle
    bar.close()
    env.close()

    example = buffer.storage[0]
    meta = {
        "env": env_name, "obs_key": obs_key, "episodes": episodes, "steps": steps,
        "seed": seed, "image_size": image_size if spec.pixels else None,
        "action_repeat": env.action_repeat, "variant": env.sim.options, "splits": counts,
        "keys": {".".join(k) if isinstance(k, tuple) else k:
                 {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
                 for k, v in example.items(True, True)},
        "observation_names": list(spec.observation_names),
        "physics_names": list(spec.physics_names),
        "collect_seconds": round(time.perf_counter() - start, 2),
        "mbac_dssm_version": __version__,
    }
    (staging / META_FILE).write_text(json.dumps(meta, indent=2))
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging.rename(out)
    return SequenceDataset(out)
