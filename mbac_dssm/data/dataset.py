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
        rewarded_share: share of the B windows drawn to hold a rewarded step (``reward_key``
            > 0): a rewarded step uniform over those stored, its place in the window uniform
            over those that keep the window inside its trajectory; the rest (and all of them
            while no such window exists) from the buffer's sampler. On a sparse reward the
            reward model then sees the reward in every batch (docs/method.md); 0: the
            sampler's windows only.
        reward_key: the reward that ``rewarded_share`` looks at.
    """

    def __init__(self, buffer: ReplayBuffer, batch_size: int, seq_len: int,
                 device: str | torch.device = "cpu", rewarded_share: float = 0.0,
                 reward_key=("next", "reward")):
        if not 0.0 <= rewarded_share <= 1.0:
            raise ValueError(f"rewarded_share must lie in [0, 1], got {rewarded_share!r}")
        self.buffer = buffer
        self.batch_size = int(batch_size)
        self.seq_len = int(seq_len)
        self.device = torch.device(device)
        self.rewarded_windows = round(rewarded_share * self.batch_size)
        self.reward_key = reward_key

    def sample(self) -> TensorDictBase:
        rewarded = self._rewarded_windows(self.rewarded_windows) if self.rewarded_windows else None
        uniform = self.batch_size - (0 if rewarded is None else rewarded.shape[0])
        # the sampler's windows first, then the rewarded ones
        windows = [self.buffer.sample(uniform * self.seq_len).reshape(-1, self.seq_len)] \
            if uniform else []
        windows += [] if rewarded is None else [rewarded]
        batch = windows[0] if len(windows) == 1 else torch.cat(windows)
        return batch.to(self.device, non_blocking=True)

    def _rewarded_windows(self, k: int) -> TensorDictBase | None:
        """Up to ``k`` windows ``[≤ k, T]`` of stored steps, each holding a rewarded step and
        lying inside one trajectory (consecutive ``"step"`` of one ``"episode"``); None: none."""
        storage, steps = self.buffer.storage, self.seq_len
        n = len(storage)
        stored = storage[:n]
        rewarded = (stored.get(self.reward_key).reshape(n) > 0).nonzero().squeeze(-1)
        if n < steps or not rewarded.numel():
            return None
        draws = 4 * k  # a draw whose window crosses a trajectory's end is dropped
        start = (rewarded[torch.randint(rewarded.numel(), (draws,))]
                 - torch.randint(steps, (draws,))).clamp(0, n - steps)
        index = start[:, None] + torch.arange(steps)
        episode, step = stored.get(TRAJ_KEY)[index], stored.get("step")[index]
        inside = ((episode == episode[:, :1]).all(-1)
                  & (step == step[:, :1] + torch.arange(steps)).all(-1))
        index = index[inside][:k]
        return stored[index.reshape(-1)].reshape(-1, steps) if index.shape[0] else None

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
