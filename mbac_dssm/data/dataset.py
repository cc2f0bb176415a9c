"""Sequence datasets on disk: TorchRL memory-mapped storages split by episode, sliced into windows.

A dataset folder holds ``dataset.json`` (what was collected, how, the split) and one TorchRL
replay-buffer dump per split (``train/``, ``val/``), each a :class:`~torchrl.data.LazyMemmapStorage`
of flat steps in episode order. Every step stores:

* ``"observation"`` (float32 ``[d_x]``) or ``"pixels"`` (uint8 ``[3, H, W]``): what the model sees;
* ``"action"`` (float32 ``[d_u]``): the action taken at that observation;
* ``("next", "reward")`` (float32 ``[1]``): the reward that action earned;
* ``"physics_state"`` (float32): the hidden state, for evaluation only;
* ``"episode"`` and ``"step"`` (int64): which trajectory and where in it.

:meth:`SequenceDataset.loader` samples ``[B, T]`` windows with TorchRL's
:class:`~torchrl.data.SliceSampler` (every window lies inside one episode, start uniform).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer, SliceSampler, TensorStorage

from mbac_dssm.data.memmap import DataError, read_json, read_memmap_tree

META_FILE = "dataset.json"
SPLITS = ("train", "val")
TRAJ_KEY = "episode"


def obs_key_for(pixels: bool) -> str:
    """The key under which the model's observation is stored."""
    return "pixels" if pixels else "observation"


def open_buffer(split_dir: Path, size: int, sampler=None) -> ReplayBuffer:
    """A TorchRL replay buffer over the storage dumped in ``split_dir``, which must hold ``size``
    steps: read from its JSON metadata and read-only memmaps, every file's size checked first
    (nothing is unpickled; TorchRL's ``prefetch.pkl`` beside it is never opened).

    Raises:
        DataError: a missing, truncated or mismatched file, named.
    """
    stored = read_json(split_dir / "storage" / "storage_metadata.json").get("len")
    if stored != size:
        raise DataError(f"{split_dir} holds {stored} steps, its dataset.json says {size}")
    storage = TensorStorage(read_memmap_tree(split_dir / "storage", size))
    return ReplayBuffer(storage=storage, sampler=sampler)


class SequenceLoader:
    """Samples ``[B, T]`` windows of one split, on ``device``.

    Args:
        buffer: the split's replay buffer, built with a :class:`SliceSampler` of ``seq_len``.
        batch_size: windows per batch (B).
        seq_len: steps per window (T).
        device: where batches go (pixels stay uint8; the model converts them).
    """

    def __init__(self, buffer: ReplayBuffer, batch_size: int, seq_len: int,
                 device: str | torch.device = "cpu"):
        self.buffer = buffer
        self.batch_size = int(batch_size)
        self.seq_len = int(seq_len)
        self.device = torch.device(device)

    def sample(self) -> TensorDictBase:
        batch = self.buffer.sample(self.batch_size * self.seq_len)
        return batch.reshape(self.batch_size, self.seq_len).to(self.device, non_blocking=True)

    def __iter__(self):
        while True:
            yield self.sample()


class SequenceDataset:
    """A dataset folder written by :func:`mbac_dssm.data.collect_dataset`.

    >>> ds = SequenceDataset(path)                       # doctest: +SKIP
    >>> batch = ds.loader("train", batch_size=32, seq_len=40).sample()
    >>> batch["observation"].shape                       # [B, T, d_x]
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_file = self.path / META_FILE
        if not meta_file.is_file():
            raise FileNotFoundError(f"{self.path} is not a dataset folder (no {META_FILE}); "
                                    f"collect one with `python -m mbac_dssm.data collect`")
        self.meta: dict[str, Any] = read_json(meta_file)
        try:
            self.num_episodes("train"), self.num_episodes("val"), self.steps, self.obs_key
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"{meta_file} lacks what a dataset records ({error!r})") from None

    # -- what the dataset is -----------------------------------------------------------------
    @property
    def env_name(self) -> str:
        return self.meta["env"]

    @property
    def obs_key(self) -> str:
        return self.meta["obs_key"]

    @property
    def steps(self) -> int:
        """Steps per episode."""
        return int(self.meta["steps"])

    def num_episodes(self, split: str) -> int:
        self._check_split(split)
        return int(self.meta["splits"][split])

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {list(SPLITS)}")

    # -- reading -----------------------------------------------------------------------------
    def buffer(self, split: str, sampler=None) -> ReplayBuffer:
        """The split as a TorchRL replay buffer (flat steps in episode order)."""
        self._check_split(split)
        return open_buffer(self.path / split, self.num_episodes(split) * self.steps, sampler)

    def episodes(self, split: str, num: int | None = None) -> TensorDictBase:
        """The first ``num`` (default all) whole episodes of a split as a ``[N, steps]`` view."""
        n = self.num_episodes(split) if num is None else min(int(num), self.num_episodes(split))
        flat = self.buffer(split).storage[: n * self.steps]
        return flat.reshape(n, self.steps)

    def loader(self, split: str, batch_size: int, seq_len: int,
               device: str | torch.device = "cpu") -> SequenceLoader:
        """``[B, T]`` windows of ``split``, each inside one episode (sliding-window sampling)."""
        if not 1 <= seq_len <= self.steps:
            raise ValueError(f"seq_len={seq_len} must lie in [1, {self.steps}] (steps per "
                             f"episode of {self.path})")
        sampler = SliceSampler(slice_len=seq_len, traj_key=TRAJ_KEY, strict_length=True,
                               cache_values=True)
        return SequenceLoader(self.buffer(split, sampler), batch_size, seq_len, device)

    def __repr__(self) -> str:
        splits = ", ".join(f"{k}={v}" for k, v in self.meta["splits"].items())
        return (f"SequenceDataset({str(self.path)!r}, env={self.env_name!r}, "
                f"steps={self.steps}, {splits})")
