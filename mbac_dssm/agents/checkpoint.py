"""Checkpoints: written atomically, only when finite, readable with ``weights_only=True``.

Also what every resumable run needs beside its weights: the random generators' states (torch,
NumPy, the envs' own) as plain tensors and numbers, and the claim on a run folder.
"""
from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from mbac_dssm.cli import ConfigError

RUN_FILES = ("checkpoint.pt", "summary.json")
"""files whose presence means a folder holds a run"""


class CheckpointError(ConfigError):
    """A checkpoint that cannot be read (missing, truncated, not a checkpoint, or a pickle that
    ``weights_only`` refuses); the message names its path."""


class NonFiniteCheckpointError(FloatingPointError):
    """A checkpoint would hold NaN or infinite values; it is not written."""


def _tensors(value: Any, path: tuple = ()) -> Iterator[tuple[tuple, torch.Tensor]]:
    if isinstance(value, torch.Tensor):
        yield path, value
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _tensors(v, (*path, str(k)))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _tensors(v, (*path, str(i)))


def _is_weight(path: tuple) -> bool:
    """A model's weight or an optimiser's moment: under ``world_model`` / ``agent``, in an
    optimiser's ``state``, or a TorchRL loss' ``*_params`` (statistics such as moving averages
    start as NaN on purpose and are left out)."""
    return (path[0] in ("world_model", "agent")
            or any(a.endswith(("opt", "optimizer")) and b == "state"
                   for a, b in zip(path, path[1:]))
            or any(p.endswith("_params") for p in path))


def non_finite_entries(payload: dict[str, Any]) -> list[str]:
    """Names of the weights and optimiser moments of ``payload`` that hold NaN or inf."""
    return [".".join(path) for path, t in _tensors(payload)
            if _is_weight(path) and t.is_floating_point() and not bool(torch.isfinite(t).all())]


def check_finite(payload: dict[str, Any], path: str | Path, when: str = "") -> None:
    """Raise :class:`NonFiniteCheckpointError` if ``payload`` (to be written at ``path``, at
    ``when``, e.g. "update 1200") holds a NaN or infinite weight or optimiser state."""
    bad = non_finite_entries(payload)
    if bad:
        raise NonFiniteCheckpointError(
            f"not writing {path}{' at ' + when if when else ''}: {len(bad)} tensors are not "
            f"finite ({', '.join(bad[:3])}...); the last good checkpoint there is kept (lower "
            f"the learning rates)")


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` to ``path`` through a temporary file and an atomic rename.

    A crash mid-write leaves the previous checkpoint intact. Payloads hold only tensors,
    numbers, strings, lists and dicts, so that ``weights_only=True`` can load them.

    Raises:
        NonFiniteCheckpointError: a weight or optimiser state is NaN or infinite (the previous
            checkpoint stays as it was).
    """
    path = Path(path)
    check_finite(payload, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: a file that
    would run code is refused).

    Raises:
        CheckpointError: the file is missing, unreadable or not a checkpoint (path named).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile,
            pickle.UnpicklingError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(f"cannot read the checkpoint {path}: {first[:200]}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a checkpoint (it holds a {type(state).__name__})")
    return state


def require_keys(state: dict, path: str | Path, *keys: str) -> dict:
    """``state`` if it has ``keys``, else :class:`CheckpointError` saying what ``path`` lacks."""
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(f"{path} is not a checkpoint of this recipe (it lacks {missing})")
    return state


def claim_run_folder(out: str | Path, flag: str = "--out") -> Path:
    """Make ``out`` a fresh run's folder, refusing a file, a folder that cannot be written, and
    one that already holds a run (its checkpoint or summary), before any work is done."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{flag} {out} is a file, not a folder")
    held = [name for name in RUN_FILES if (out / name).exists()]
    if held:
        raise ConfigError(f"{flag} {out} already holds a run ({', '.join(held)}); --resume "
                          f"{out} to continue it, or choose another {flag}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"{flag} {out} cannot be written ({error.strerror or error})") from None
    return out


# -- random generators ---------------------------------------------------------------------------
def numpy_rng_state(rng: np.random.RandomState) -> dict[str, Any]:
    """A NumPy ``RandomState``'s state as a tensor and numbers (``weights_only``-loadable)."""
    name, keys, pos, has_gauss, gauss = rng.get_state()
    return {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def set_numpy_rng_state(rng: np.random.RandomState, state: dict[str, Any]) -> None:
    rng.set_state(("MT19937", state["keys"].numpy().astype(np.uint32), state["pos"],
                   state["has_gauss"], state["gauss"]))


def global_rng_state() -> dict[str, Any]:
    """torch's (CPU and CUDA), NumPy's and Python's global generators."""
    state = {"torch": torch.get_rng_state(), "numpy": numpy_rng_state(np.random.mtrand._rand),
             "python": [int(x) for x in random.getstate()[1]]}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_global_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    set_numpy_rng_state(np.random.mtrand._rand, state["numpy"])
    random.setstate((3, tuple(state["python"]), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def last_good_checkpoint(folder: str | Path) -> str:
    """A sentence naming the checkpoint in ``folder`` and its update, for an error message."""
    path = Path(folder) / "checkpoint.pt"
    try:
        state = load_checkpoint(path)
    except CheckpointError:
        return f"No checkpoint was written to {folder} yet."
    updates = state.get("counters", state).get("updates", "?")
    return f"The last good checkpoint is {path} (update {updates}); --resume {folder} continues " \
           f"from it."
