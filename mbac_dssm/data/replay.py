"""The MBAC replay buffer: collected trajectories on disk, sampled as ``[B, T]`` windows.

The same TorchRL pieces as a dataset split (:mod:`mbac_dssm.data.dataset`): flat steps in a
:class:`~torchrl.data.LazyMemmapStorage` with an ``"episode"`` key, windows drawn inside one
trajectory by a :class:`~torchrl.data.SliceSampler`, and :class:`SequenceLoader` to batch them,
so that the world model, the reward model and the Fisher read replay exactly as they read a
dataset.

The live buffer is scratch space; what a checkpoint keeps is a *snapshot* (:func:`dump_replay`):
a folder of memmaps and ``replay.json`` (length, writer position, content marker), written under
a temporary name and renamed when complete, then named by the checkpoint. :func:`load_replay`
reads a snapshot back from JSON and memmaps only (TorchRL's ``ReplayBuffer.loads`` would unpickle
``prefetch.pkl``) and refuses one that is not the checkpoint's.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler

from mbac_dssm.data.dataset import TRAJ_KEY, SequenceLoader
from mbac_dssm.data.memmap import DataError, read_json, content_marker, read_memmap_tree

REPLAY_META = "replay.json"


def make_replay_buffer(folder: str | Path, capacity: int, seq_len: int) -> ReplayBuffer:
    """A TorchRL replay buffer memory-mapped under ``folder`` (scratch space), sampling
    ``seq_len`` windows inside one trajectory (``"episode"`` key)."""
    storage = LazyMemmapStorage(capacity, scratch_dir=Path(folder), existsok=True)
    sampler = SliceSampler(slice_len=seq_len, traj_key=TRAJ_KEY, strict_length=True)
    return ReplayBuffer(storage=storage, sampler=sampler)


def replay_loader(buffer: ReplayBuffer, batch_size: int, seq_len: int,
                  device: str | torch.device = "cpu", rewarded_share: float = 0.0
                  ) -> SequenceLoader:
    """``[B, T]`` windows of a buffer built by :func:`make_replay_buffer`, ``rewarded_share``
    of them holding a rewarded step (:class:`SequenceLoader`)."""
    return SequenceLoader(buffer, batch_size, seq_len, device, rewarded_share)


def dump_replay(buffer: ReplayBuffer, folder: str | Path) -> dict:
    """Snapshot the buffer's contents into ``folder`` (through a temporary folder and one rename)
    and return what a checkpoint records of it: ``len``, ``cursor``, ``write_count`` and the
    content ``marker``. An existing complete ``folder`` with the same marker is kept as it is."""
    folder = Path(folder)
    n = len(buffer)
    data = buffer.storage[:n] if n else None
    info = {"len": n, "marker": content_marker(data) if n else "empty",
            **{k.strip("_"): int(v) for k, v in buffer._writer.state_dict().items()
               if k in ("_cursor", "_write_count")}}
    if folder.is_dir() and _same_snapshot(folder, info):
        return info
    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if n:
        data.memmap(tmp, copy_existing=True, num_threads=0)
    (tmp / REPLAY_META).write_text(json.dumps(info))
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    return info


def _same_snapshot(folder: Path, info: dict) -> bool:
    try:
        return read_json(folder / REPLAY_META) == info
    except DataError:
        return False


def load_replay(buffer: ReplayBuffer, folder: str | Path, expected: dict) -> None:
    """Fill an empty buffer from the snapshot in ``folder``, which must be the one a checkpoint
    recorded as ``expected`` (:func:`dump_replay`'s return).

    Raises:
        DataError: the snapshot is missing, damaged, or another one than the checkpoint's.
    """
    folder = Path(folder)
    info = read_json(folder / REPLAY_META)
    if info != expected:
        raise DataError(f"{folder} is not the replay of this checkpoint ({info} on disk, "
                        f"{expected} in the checkpoint)")
    if not info["len"]:
        return
    data = read_memmap_tree(folder, info["len"])
    if content_marker(data) != info["marker"]:
        raise DataError(f"{folder}: the replay's contents do not match its content marker "
                        f"(damaged on disk)")
    buffer.extend(data)
    buffer._writer.load_state_dict({"_cursor": info["cursor"],
                                    "_write_count": info["write_count"]})
