"""The MBAC replay buffer: collected trajectories on disk, sampled as ``[B, T]`` windows.

The same TorchRL pieces as a dataset split (:mod:`mbac_dssm.data.dataset`): flat steps in a
:class:`~torchrl.data.LazyMemmapStorage` with an ``"episode"`` key, windows drawn inside one
trajectory by a :class:`~torchrl.data.SliceSampler`, and :class:`SequenceLoader` to batch them,
so that the world model, the reward model and the Fisher read replay exactly as they read a
dataset.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler

from mbac_dssm.data.dataset import TRAJ_KEY, SequenceLoader


def make_replay_buffer(folder: str | Path, capacity: int, seq_len: int) -> ReplayBuffer:
    """A TorchRL replay buffer memory-mapped under ``folder/storage``, sampling ``seq_len``
    windows inside one trajectory (``"episode"`` key). Dump it with ``buffer.dumps(folder)``."""
    storage = LazyMemmapStorage(capacity, scratch_dir=Path(folder) / "storage", existsok=True)
    sampler = SliceSampler(slice_len=seq_len, traj_key=TRAJ_KEY, strict_length=True)
    return ReplayBuffer(storage=storage, sampler=sampler)


def replay_loader(buffer: ReplayBuffer, batch_size: int, seq_len: int,
                  device: str | torch.device = "cpu") -> SequenceLoader:
    """``[B, T]`` windows of a buffer built by :func:`make_replay_buffer`."""
    return SequenceLoader(buffer, batch_size, seq_len, device)
