"""Memory-mapped TensorDict folders read from JSON and raw memmaps only (nothing unpickled).

TensorDict writes a folder of ``meta.json`` (one per nesting level) and one ``<key>.memmap`` file
per tensor. :func:`read_memmap_tree` reads that layout itself: the JSON gives every tensor's shape
and dtype, each file's size is checked against them *before* it is mapped (so a truncated file is
refused instead of trained on, or grown back to size by ``torch.from_file``), and files are mapped
read-only. TorchRL's ``ReplayBuffer.loads`` and ``TensorDict.load_memmap`` may unpickle
(``prefetch.pkl``, non-tensor fields); nothing here does.

>>> td = read_memmap_tree("data/pendulum-state-cpu/train/storage")   # doctest: +SKIP
>>> td["observation"].shape
torch.Size([90000, 2])
"""
from __future__ import annotations

import json
import warnings
import zlib
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

META = "meta.json"
_DTYPES = {f"torch.{name}": getattr(torch, name) for name in (
    "float16", "bfloat16", "float32", "float64", "uint8", "int8", "int16", "int32", "int64",
    "bool")}


class DataError(ValueError):
    """A data or replay folder that cannot be read as written (missing, truncated, or not
    matching its metadata); the message names the path."""


def read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"{path} is not readable JSON ({error})") from None
    if not isinstance(value, dict):
        raise DataError(f"{path} does not hold a JSON object")
    return value


def read_memmap_tree(folder: str | Path, batch_len: int | None = None) -> TensorDict:
    """The TensorDict saved in ``folder`` (``td.memmap(folder)``), every file mapped read-only
    after its size was checked against ``meta.json``; ``batch_len``: the length it must have.

    Raises:
        DataError: a missing or malformed ``meta.json``, an unknown dtype, a missing file, or a
            file whose size is not what its shape and dtype say.
    """
    folder = Path(folder)
    meta = read_json(folder / META)
    shape = meta.get("shape")
    if not (isinstance(shape, list) and all(isinstance(s, int) and s >= 0 for s in shape)):
        raise DataError(f"{folder / META} has no valid batch shape")
    if batch_len is not None and shape[:1] != [batch_len]:
        raise DataError(f"{folder} holds {shape[:1]} entries, its metadata says {batch_len}")
    tensors: dict = {}
    for key, entry in meta.items():
        if key in ("shape", "device", "_type") or not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            tensors[key] = read_memmap_tree(folder / key, shape[0] if shape else None)
        else:
            tensors[key] = _map(folder / f"{key}.memmap", entry, shape)
    return TensorDict(tensors, batch_size=shape)


def _map(path: Path, entry: dict, batch_shape: list[int]) -> torch.Tensor:
    dtype = _DTYPES.get(entry.get("dtype"))
    shape = entry.get("shape")
    if dtype is None or not (isinstance(shape, list) and all(
            isinstance(s, int) and s >= 0 for s in shape)) or shape[:len(batch_shape)] != \
            batch_shape:
        raise DataError(f"{path.parent / META} describes {path.name} badly ({entry})")
    if not path.is_file():
        raise DataError(f"{path} is missing")
    itemsize = torch.empty((), dtype=dtype).element_size()
    expected, actual = int(np.prod(shape)) * itemsize, path.stat().st_size
    if actual != expected:
        raise DataError(f"{path} holds {actual} bytes, its metadata says {expected} "
                        f"(shape {shape}, {entry['dtype']}): truncated or not this data's file")
    if expected == 0:
        return torch.empty(shape, dtype=dtype)
    np_dtype = np.uint16 if dtype == torch.bfloat16 else torch.empty((), dtype=dtype).numpy().dtype
    array = np.memmap(path, dtype=np_dtype, mode="r", shape=tuple(shape))
    with warnings.catch_warnings():  # read-only on purpose: nothing may write a dataset
        warnings.simplefilter("ignore", UserWarning)
        tensor = torch.from_numpy(array)
    return tensor.view(torch.bfloat16) if dtype == torch.bfloat16 else tensor


def content_marker(td: TensorDictBase) -> str:
    """A CRC-32 over every tensor of ``td`` (keys sorted): the checkpoint's mark of which replay
    it belongs to."""
    crc = 0
    for key in sorted(td.keys(True, True), key=str):
        crc = zlib.crc32(str(key).encode(), crc)
        value = td.get(key).contiguous()
        crc = zlib.crc32(value.view(torch.uint8).numpy() if value.numel() else b"", crc)
    return f"{crc:08x}"
