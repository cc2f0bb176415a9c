"""Train a multi-level fusion DVBF sequence model with REWO (and the curriculum constraint).

Algorithm 2 of the thesis, top to bottom::

    python recipes/train_sequence_model.py --env pendulum-state --updates 20000 --out runs/pend
    python recipes/train_sequence_model.py --env cartpole-state --d-z 3 \\
        --init-from runs/pend/checkpoint.pt --method bu --out runs/cart-bu
    python recipes/train_sequence_model.py --resume runs/pend --updates 40000   # continue

Writes into ``--out``: ``logs/`` (TorchRL logger, :mod:`mbac_dssm.recipes.logs`),
``history.json``, ``checkpoint.pt`` (model, optimiser, REWO / curriculum state, config, the
logger's state; with ψ* and the Fisher once training ends), ``summary.json`` and pictures
(training curves, truth / filtered / predicted, latent manifold).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import ClassVar

import torch
from tqdm.auto import tqdm

from mbac_dssm.agents.checkpoint import (CheckpointError, claim_run_folder, global_rng_state,
                                         load_checkpoint, require_keys, save_checkpoint,
                                         set_global_rng_state)
from mbac_dssm.agents.presets import resolve_machine, sequence_model_defaults
from mbac_dssm.agents.world_model_training import (LOGGING_FLAGS, EnvName,
                                                   WorldModelTrainingConfig,
                                                   build_world_model_training,
                                                   transfer_payload_of)
from mbac_dssm.cli import ConfigError, Groups, config_from_dict, merge_groups
from mbac_dssm.data import SequenceDataset, collect_dataset
from mbac_dssm.evaluation.plots import plot_curves
from mbac_dssm.evaluation.report import heldout_elbo, sequence_model_report
from mbac_dssm.recipes.command import ResumeRun, run_command
from mbac_dssm.recipes.logs import logger_state, make_logger

MSE_HORIZON = 30
"""open-loop steps of the MSE-30 metric (§4.2.2)"""


@dataclasses.dataclass
class Config(WorldModelTrainingConfig):
    """Algorithm 2's run: the world model's values and the data, budget and logging."""

    env: EnvName = "pendulum-state"
    """task to learn (its dataset is collected if --data is missing)"""
    data: str | None = None
    """dataset folder (default: data/<env>-<preset>); collected when it does not exist"""
    out: str | None = None
    """run folder (default: runs/seq-<env>-<method>-s<seed>)"""
    updates: int = 20000
    """optimiser steps"""
    minutes: float = 0.0
    """stop after this many minutes of training even if --updates is not reached (0: no
    limit)"""
    episodes: int = 1000
    """episodes to collect when the dataset is missing"""
    steps: int = 100
    """steps per collected episode"""
    log_every: int = 50
    """updates between logged training rows"""
    val_every: int = 1000
    """updates between validations (held-out NLL / KL, MSE-30) and checkpoints"""
    fisher_batches: int = 8
    """batches of training windows for the final diagonal Fisher of ψ"""

    FLAG_GROUPS: ClassVar[Groups] = merge_groups(WorldModelTrainingConfig.FLAG_GROUPS, (
        ("run and budget", "", ("out", "updates", "minutes")),
        ("data", "the random-action dataset of §4.1.2", ("data", "episodes", "steps")),
        ("transfer and curriculum", "", ("fisher_batches",)),
        (*LOGGING_FLAGS[:2], (*LOGGING_FLAGS[2], "log_every", "val_every")),
    ))
    """the flags' sections in ``--help`` and ``--print-config``"""

    def __post_init__(self):
        if self.out is None:
            self.out = f"runs/seq-{self.env}-{self.method}-s{self.seed}"
        if not self.run_name:
            self.run_name = Path(self.out).name

    def ranges(self) -> dict[str, tuple[str, ...]]:
        r = super().ranges()
        return {**r, "non_negative": (*r["non_negative"], "minutes")}

    def validate(self) -> None:
        super().validate()
        if self.episodes < 2 or self.steps < 2:
            raise ConfigError(f"--episodes and --steps must be at least 2, got {self.episodes} "
                              f"and {self.steps}")


@dataclasses.dataclass
class Resume(ResumeRun):
    """``--resume RUN``: continue a run with the config saved in its folder."""

    updates: int | None = None
    """extend the run to this many updates (default: the saved value)"""


def prepare(cfg: Config | Resume) -> tuple[Config, dict | None]:
    """The checked config of a fresh run (its --out claimed), or of the run in ``--resume``
    with its checkpoint; nothing is built for a config that cannot run."""
    cfg.validate()
    if isinstance(cfg, Resume):
        path = Path(cfg.resume) / "checkpoint.pt"
        ckpt = require_keys(load_checkpoint(path), path, "config", "updates", "rng", "history",
                            "world_model", "trainer")
        extend = {k: getattr(cfg, k) for k in ("updates", "minutes") if getattr(cfg, k) is not None}
        try:
            run = config_from_dict(Config, {**ckpt["config"], **extend, "out": cfg.resume,
                                            "progress": cfg.progress})
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{path}: {error}") from None
        run.validate()
        return run, ckpt
    cfg = resolve_machine(cfg)
    if cfg.data is None:
        cfg = dataclasses.replace(cfg, data=f"data/{cfg.env}-{cfg.preset}")
    claim_run_folder(cfg.out)
    return cfg, None


def open_or_collect(cfg: Config) -> SequenceDataset:
    path = Path(cfg.data)
    if (path / "dataset.json").is_file():
        ds = SequenceDataset(path)
        if ds.env_name != cfg.env:
            raise ConfigError(f"--data {path} holds {ds.env_name!r} data, not {cfg.env!r}")
        for split in ("train", "val"):  # every memmap's size against the metadata, read-only
            ds.buffer(split)
        return ds
    return collect_dataset(cfg.env, cfg.episodes, cfg.steps, path, seed=cfg.seed,
                           progress=cfg.progress)


def main(cfg: Config | Resume) -> dict:
    cfg, resumed = prepare(cfg)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    dataset = open_or_collect(cfg)
    if dataset.steps < cfg.k_init + MSE_HORIZON or dataset.steps < cfg.seq_len:
        raise ConfigError(f"{dataset.path} has episodes of {dataset.steps} steps; MSE-30 "
                          f"needs {cfg.k_init + MSE_HORIZON} and --seq-len {cfg.seq_len}")
    key = dataset.obs_key
    # The model; for pt / bu ψ from the base task (and its ψ*, F for the constraint); lines 1-2
    # of Algorithm 2: the dual variables and the initial phase.
    obs_shape = tuple(dataset.meta["keys"][key]["shape"])
    action_dim = dataset.meta["keys"]["action"]["shape"][0]
    wm = build_world_model_training(cfg, obs_shape, action_dim, key)
    world_model, trainer, rewo = wm.world_model, wm.trainer, wm.loss.rewo

    # a resumed run's log as its checkpoint left it (rows logged after it are cut)
    logger = make_logger(cfg, out, None if resumed is None else resumed.get("logger", {}))
    train_loader = dataset.loader("train", cfg.batch_size, cfg.seq_len, cfg.device)
    val_loader = dataset.loader("val", cfg.batch_size, cfg.seq_len, cfg.device)
    history: list[dict] = []

    def checkpoint(extra: dict | None = None) -> None:  # finite weights only, atomically
        save_checkpoint({"world_model": world_model.state_dict(),
                         "world_model_config": world_model.config.as_dict(),
                         "trainer": trainer.state_dict(), "config": dataclasses.asdict(cfg),
                         "env": cfg.env, "obs_key": key, "updates": update,
                         "history": history, "wall_s": time.perf_counter() - start,
                         "rng": global_rng_state(), "logger": logger_state(logger),
                         **(extra or {})}, out / "checkpoint.pt")
        (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    start, update = time.perf_counter(), 0
    if resumed is not None:  # where the checkpoint left off: weights, REWO, optimiser, RNG
        world_model.load_state_dict(resumed["world_model"])
        trainer.load_state_dict(resumed["trainer"])
        history, update = list(resumed["history"]), int(resumed["updates"])
        start -= float(resumed.get("wall_s", 0.0))
        set_global_rng_state(resumed["rng"])
    bar = tqdm(total=cfg.updates, initial=update, desc=f"{cfg.env} {cfg.method}",
               disable=not cfg.progress)
    while update < cfg.updates:  # line 3: repeat
        logs = trainer.step(train_loader.sample())  # lines 4-15
        update += 1
        bar.update()
        if update % cfg.log_every == 0 or update == 1:
            row = {"update": update, "wall_s": time.perf_counter() - start, **logs}
            history.append(row)
            for k, v in row.items():
                logger.log_scalar(f"train/{k}", v, step=update)
            bar.set_postfix(rec=f"{logs['rec']:.3g}", kl_z=f"{logs['kl_z']:.3g}",
                            lam=f"{logs['lambda_rec']:.3g}", phase="init" if logs[
                                "initial_phase"] else "main")
        if update % cfg.val_every == 0:
            history.append(validate(world_model, dataset, val_loader, update, start, logger))
            checkpoint()
        if cfg.minutes and time.perf_counter() - start > 60 * cfg.minutes:
            break
    bar.close()
    wall = time.perf_counter() - start

    # The base-task posterior for later transfer: ψ* and the diagonal Fisher (§3.2.1).
    payload = transfer_payload_of(world_model, train_loader, key, cfg.fisher_batches)
    report = sequence_model_report(world_model, dataset, device=cfg.device, out_dir=out,
                                   batch_size=cfg.batch_size, seq_len=cfg.seq_len)
    checkpoint(payload)
    summary = {
        "env": cfg.env, "method": cfg.method, "preset": cfg.preset, "seed": cfg.seed,
        "updates": update, "wall_s": round(wall, 1),
        "initial_phase_ended_at": int(rewo.switched_at), "lambda_rec": rewo.lambda_rec,
        **{k: v for k, v in report.items() if k not in ("per_step", "per_step_naive")},
        "mse_per_step": report["per_step"], "mse_per_step_naive": report["per_step_naive"],
        "data": str(cfg.data), "init_from": cfg.init_from,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "history.json").write_text(json.dumps(history))
    train_rows = [r for r in history if "rec" in r]
    plot_curves(train_rows, ["rec", "kl_z", "kl_y", "lambda_rec", "initial_phase", "cur",
                             "lambda_bu", "grad_norm"], out / "training_curves.png",
                title=f"{cfg.env} {cfg.method}: training", log_keys=("lambda_rec", "grad_norm"))
    val_rows = [r for r in history if "val_mse30" in r]
    if val_rows:
        plot_curves(val_rows, ["val_mse30", "val_nll", "val_kl_z"], out / "validation_curves.png",
                    title=f"{cfg.env} {cfg.method}: validation", log_keys=("val_mse30",))
    logger.shutdown()
    return summary


def validate(world_model, dataset, val_loader, update, start, logger) -> dict:
    """Held-out NLL / KL-z and MSE-30 on a slice of the validation episodes."""
    from mbac_dssm.evaluation.metrics import open_loop_mse

    world_model.eval()
    elbo = heldout_elbo(world_model, val_loader, dataset.obs_key, batches=4)
    mse = open_loop_mse(world_model, dataset.episodes("val", 50), dataset.obs_key,
                        device=next(world_model.parameters()).device)
    world_model.train()
    row = {"update": update, "wall_s": time.perf_counter() - start,
           "val_nll": elbo["nll"], "val_kl_z": elbo["kl_z"], "val_kl_y": elbo["kl_y"],
           "val_mse30": mse["mse30"], "val_mse30_naive": mse["mse30_naive"]}
    for k, v in row.items():
        if k.startswith("val_"):
            logger.log_scalar(k.replace("val_", "val/"), v, step=update)
    return row


def cli(argv=None) -> dict:
    """The recipe's command line: parse (with the env's preset), check, train, print the
    summary; the package's errors end it with one ``error:`` line and exit code 2."""
    summary = run_command(main, Config, Resume, sequence_model_defaults, argv, __doc__)
    print(json.dumps({k: v for k, v in summary.items() if not k.startswith("mse_per")}, indent=2))
    return summary


if __name__ == "__main__":
    cli()
