"""The recipes' TorchRL logger: where a run logs, what its checkpoint keeps of the log, and how a
resumed run continues it so that a killed and resumed run logs what an uninterrupted one would.

* ``csv`` (default) and ``tensorboard`` write files into one folder: ``<out>/logs/``, or
  ``<project>/<run-name>/`` with ``--project`` (a sweep's runs side by side). A checkpoint
  records every file's length there (:func:`logger_state`); a resumed run cuts the files back to
  those lengths and removes the files begun after the checkpoint (:func:`restore_logger`), so the
  rows logged between the checkpoint and the kill are not left in front of their repetition. A
  CSV file is cut between rows, a TensorBoard event file between records (both are flushed
  before the length is read); the resumed TensorBoard writer opens a new event file beside them.
* ``wandb`` logs to a server: the checkpoint keeps the W&B run's id, and a resumed run continues
  that run (``resume="must"``). What was sent between the checkpoint and the kill stays there;
  the resumed run sends those steps again (with the same values: a resume restores every RNG),
  so W&B holds two points at those steps.

A fresh run logs its whole config (``log_hparams``) and starts from an empty log folder: one in
its own run folder is emptied (logs of a run killed before its first checkpoint), one in a
project folder must not hold another run's logs yet.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

from mbac_dssm.cli import ConfigError

DEFAULT_PROJECT = "mbac-dssm"
"""the W&B project of a run without ``--project``"""


def log_folder(cfg, out: str | Path) -> tuple[Path, str]:
    """``(folder, experiment)`` of a csv / tensorboard log, written into ``folder/experiment``:
    ``(<out>, "logs")``, or ``(<project>, <run-name>)`` with ``--project``."""
    return (Path(cfg.project), cfg.run_name) if cfg.project else (Path(out), "logs")


def make_logger(cfg, out: str | Path, state: dict[str, Any] | None = None) -> Logger:
    """The logger of the run in ``out`` (``cfg.logger``, ``cfg.project``, ``cfg.run_name``).

    Args:
        cfg: the run's config (a dataclass with the logging fields of
            :class:`~mbac_dssm.agents.world_model_training.WorldModelTrainingConfig`).
        out: the run folder.
        state: None for a fresh run (its log starts empty and with the config as hparams);
            for a resumed run what its checkpoint kept (:func:`logger_state`; ``{}`` from a
            checkpoint older than logger states: the log is continued as it is).

    Raises:
        ConfigError: a fresh run whose ``<project>/<run-name>/`` already holds logs.
    """
    root, experiment = log_folder(cfg, out)
    if cfg.logger == "csv":  # mp4 needs torchcodec; without it a video is its frames' tensor
        video_format = "mp4" if importlib.util.find_spec("torchcodec") else "pt"
        logger = CSVLogger(experiment, log_dir=str(root), video_format=video_format)
    elif cfg.logger == "tensorboard":
        logger = TensorboardLogger(experiment, log_dir=str(root))
    else:
        wandb_id = (state or {}).get("wandb", {}).get("local", {}).get("id")
        resume = dict(id=wandb_id, resume="must") if wandb_id else {}
        logger = WandbLogger(cfg.run_name, save_dir=str(out),
                             project=cfg.project or DEFAULT_PROJECT, **resume)
    if state is None:
        _claim(logger, inside=Path(out))
        logger.log_hparams(hparams_of(cfg))
    else:
        restore_logger(logger, state)
    return logger


def _folder(logger: Logger) -> Path | None:
    """The folder a file-writing logger (csv, tensorboard) writes into; None for W&B."""
    if isinstance(logger, (CSVLogger, TensorboardLogger)):
        return Path(logger.experiment.log_dir)
    return None


def _claim(logger: Logger, inside: Path) -> None:
    """Start a fresh run's log folder empty: emptied inside the run folder, refused elsewhere
    when it holds files."""
    folder = _folder(logger)
    if folder is None or not _file_sizes(folder):
        return
    if not folder.resolve().is_relative_to(inside.resolve()):
        raise ConfigError(f"{folder} already holds the logs of a run named {folder.name!r}; "
                          f"choose another --run-name, or --resume that run")
    _cut_back(folder, {})


def _file_sizes(folder: Path) -> dict[str, int]:
    return {p.relative_to(folder).as_posix(): p.stat().st_size
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cut_back(folder: Path, sizes: dict[str, int]) -> None:
    """Every file of ``folder`` back to its length in ``sizes``; files not in it removed."""
    for name, size in _file_sizes(folder).items():
        if name not in sizes:
            (folder / name).unlink()
        elif size > sizes[name]:
            os.truncate(folder / name, sizes[name])


def logger_state(logger: Logger) -> dict[str, Any]:
    """What a checkpoint keeps of the log (plain numbers and strings): the length of every file
    of a csv / tensorboard log folder, or the W&B run's id and TorchRL's step registry."""
    logger.flush()
    folder = _folder(logger)
    if folder is not None:
        return {"files": _file_sizes(folder)}
    return {"wandb": logger.state_dict()}


def restore_logger(logger: Logger, state: dict[str, Any]) -> None:
    """Continue ``logger`` where :func:`logger_state` left it: the log folder's files cut back
    to their lengths then (later files removed), or W&B's step registry restored (the run itself
    is resumed by id in :func:`make_logger`). An empty ``state`` changes nothing."""
    folder = _folder(logger)
    if folder is not None and "files" in state:
        _cut_back(folder, state["files"])
    elif "wandb" in state:
        logger.load_state_dict(state["wandb"])


def hparams_of(cfg) -> dict[str, Any]:
    """The config as hyperparameters: numbers, strings and booleans as they are, anything else
    (tuples, None) as its text, which every backend (TensorBoard's included) accepts."""
    return {k: v if isinstance(v, (bool, int, float, str)) else str(v)
            for k, v in dataclasses.asdict(cfg).items()}


def log_video(logger: Logger, name: str, frames: np.ndarray, step: int) -> bool:
    """Send ``[T, H, W, 3]`` uint8 frames to ``logger`` as one video (``[1, T, 3, H, W]``);
    a backend that cannot encode video here is skipped with a one-line warning.

    Returns:
        Whether the video was logged.
    """
    video = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).unsqueeze(0)
    try:
        logger.log_video(name, video, step=step)
    except Exception as error:  # noqa: BLE001 -- a missing encoder: ImportError or bare Exception
        first = (str(error).strip().splitlines() or [type(error).__name__])[0]
        print(f"warning: the video {name!r} was not logged to {type(logger).__name__}: {first}",
              file=sys.stderr)
        return False
    return True
