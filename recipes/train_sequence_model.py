"""Train a multi-level fusion DVBF sequence model with REWO (and the curriculum constraint).

Algorithm 2 of the thesis, top to bottom:

    python recipes/train_sequence_model.py --env pendulum-state --updates 20000 --out runs/pend
    python recipes/train_sequence_model.py --env cartpole-state --d-z 3 \\
        --init-from runs/pend/checkpoint.pt --method bu --out runs/cart-bu

Writes into ``--out``: ``logs/`` (TorchRL logger), ``history.json``, ``checkpoint.pt`` (model,
optimiser, REWO / curriculum state, config; with ψ* and the Fisher once training ends),
``summary.json`` and pictures (training curves, truth / filtered / predicted, latent manifold).
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from mbac_dssm.agents.checkpoint import load_checkpoint, save_checkpoint
from mbac_dssm.agents.presets import PRESETS, default_preset, sequence_model_preset
from mbac_dssm.agents.transfer import (check_transferable, load_psi, transfer_payload,
                                       world_model_fisher)
from mbac_dssm.agents.world_model_training import WorldModelTrainer
from mbac_dssm.cli import fill_unset, parse_config
from mbac_dssm.data import SequenceDataset, collect_dataset
from mbac_dssm.envs import ENV_NAMES
from mbac_dssm.evaluation.plots import plot_curves
from mbac_dssm.evaluation.report import heldout_elbo, sequence_model_report
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.objectives import (METHODS, REWO, BayesianUpdateLoss, DVBFLoss,
                                  world_model_param_groups)


MSE_HORIZON = 30
"""open-loop steps of the MSE-30 metric (§4.2.2)"""


@dataclasses.dataclass
class Config:
    env: str = "pendulum-state"
    """task to learn (its dataset is collected if --data is missing)"""
    data: str | None = None
    """dataset folder (default: data/<env>-<preset>); collected when it does not exist"""
    out: str | None = None
    """run folder (default: runs/seq-<env>-<method>-s<seed>)"""
    updates: int = 20000
    """optimiser steps"""
    minutes: float | None = None
    """stop after this many minutes of training even if --updates is not reached"""
    seed: int = 0
    """seeds torch, data collection and sampling"""
    preset: str | None = None
    """defaults for sizes and thresholds: 'full' (thesis tables, for a GPU) or 'cpu'; default
    follows the device"""
    device: str | None = None
    """torch device (default: cuda if available, else cpu)"""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice)"""
    method: str = "scratch"
    """scratch (DVBF-REWO), pt (pre-trained ψ) or bu (pre-trained ψ + curriculum constraint)"""
    init_from: str | None = None
    """base-task checkpoint whose ψ (z-encoder, transition, initial network) is loaded"""
    episodes: int | None = None
    """episodes to collect when the dataset is missing (preset)"""
    steps: int | None = None
    """steps per collected episode (preset)"""
    batch_size: int | None = None
    """windows per batch (preset; Table B.1: 512, B.2: 128)"""
    seq_len: int | None = None
    """steps per window (preset; Table B.1: 8, B.2: 40)"""
    lr: float = 3e-4
    """Adam learning rate"""
    grad_clip: float | None = 100.0
    """max gradient norm"""
    d_y: int | None = None
    """auxiliary observation size d_y (preset: 8)"""
    d_z: int | None = None
    """latent state size d_z (preset: 4)"""
    k_init: int = 3
    """observations read by the initial network"""
    conv_channels: tuple[int, ...] | None = None
    """conv channels of the pixel encoder (preset; Table B.2: 32 64 128)"""
    conv_precision: str = "float32"
    """precision of the frame convolutions: float32, or bfloat16 (autocast; ~1.25x faster
    updates on CPUs with AVX-512 BF16, weights and losses stay float32)"""
    obs_scale: float | None = None
    """σ_x of the Gaussian likelihood p(x|y) (preset)"""
    zeta_rec: float | None = None
    """ζ_rec, threshold on the reconstruction NLL in nats per step (preset)"""
    nu_rec: float | None = None
    """ν_rec, rate of λ_rec's update (preset: 1)"""
    lambda_rec_init: float | None = None
    """λ_rec^init (preset; Table B.1: 10, B.2: 100)"""
    initial_phase_means: bool = False
    """reconstruct through the latents' means during REWO's initial phase, draws in the main phase
    (on pixels, draws collapse every standard deviation to its floor and the KLs start at ~1e8
    nats when the main phase begins; off by default: with it, a barely trained pixel model's
    online filter once followed an unstable transition to inf, docs/method.md)"""
    tau1: float = 1.0
    """τ1 of Klushyn's update (relaxation toward 1)"""
    tau2: float = 1.0
    """τ2 of Klushyn's update (growth while violated)"""
    ma_rate: float = 0.99
    """α of the constraints' moving averages"""
    psi_lr_scale: float = 0.1
    """pt / bu: learning-rate scale of ψ during the initial phase"""
    gamma: float = 1.0
    """bu: γ, scale of the curriculum term"""
    zeta_bu: float | None = None
    """bu: ζ_bu, threshold of the curriculum constraint (preset; B.1: 0.001, B.2: 0.3)"""
    nu_bu: float | None = None
    """bu: ν_bu, rate of λ_bu's update (preset: 100)"""
    lambda_bu_init: float | None = None
    """bu: λ_bu^init (preset; B.1: 5, B.2: 4); also scales the new parts' initial learning rate"""
    log_every: int = 50
    """updates between logged training rows"""
    val_every: int = 1000
    """updates between validations (held-out NLL / KL, MSE-30) and checkpoints"""
    fisher_batches: int = 8
    """batches of training windows for the final diagonal Fisher of ψ"""
    logger: str = "csv"
    """TorchRL logger: csv, tensorboard or wandb"""
    progress: bool = True
    """show tqdm progress bars"""


def resolve(cfg: Config) -> Config:
    """Fill unset fields from the preset of the env, and check the rest."""
    if cfg.env not in ENV_NAMES:
        raise SystemExit(f"error: unknown --env {cfg.env!r}; choose one of {list(ENV_NAMES)}")
    if cfg.method not in METHODS:
        raise SystemExit(f"error: unknown --method {cfg.method!r}; choose one of {list(METHODS)}")
    if cfg.method != "scratch" and not cfg.init_from:
        raise SystemExit(f"error: --method {cfg.method} needs --init-from a base checkpoint")
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    preset = cfg.preset or default_preset(device)
    if preset not in PRESETS:
        raise SystemExit(f"error: unknown --preset {preset!r}; choose one of {list(PRESETS)}")
    return fill_unset(cfg, sequence_model_preset(cfg.env, preset), device=device, preset=preset,
                      data=cfg.data or f"data/{cfg.env}-{preset}",
                      out=cfg.out or f"runs/seq-{cfg.env}-{cfg.method}-s{cfg.seed}")


def open_or_collect(cfg: Config) -> SequenceDataset:
    path = Path(cfg.data)
    if (path / "dataset.json").is_file():
        ds = SequenceDataset(path)
        if ds.env_name != cfg.env:
            raise SystemExit(f"error: {path} holds {ds.env_name!r} data, not {cfg.env!r}")
        return ds
    return collect_dataset(cfg.env, cfg.episodes, cfg.steps, path, seed=cfg.seed,
                           progress=cfg.progress)


def build_world_model(cfg: Config, dataset: SequenceDataset) -> MultiLevelDVBF:
    obs_shape = tuple(dataset.meta["keys"][dataset.obs_key]["shape"])
    action_dim = dataset.meta["keys"]["action"]["shape"][0]
    extra = {"conv_channels": cfg.conv_channels} if cfg.conv_channels else {}
    extra["conv_precision"] = cfg.conv_precision
    wm_cfg = WorldModelConfig(obs_shape=obs_shape, action_dim=action_dim, d_y=cfg.d_y,
                              d_z=cfg.d_z, k_init=cfg.k_init, obs_scale=cfg.obs_scale, **extra)
    return MultiLevelDVBF(wm_cfg).to(cfg.device)


def main(cfg: Config) -> dict:
    cfg = resolve(cfg)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = open_or_collect(cfg)
    if dataset.steps < cfg.k_init + MSE_HORIZON or dataset.steps < cfg.seq_len:
        raise SystemExit(f"error: {dataset.path} has episodes of {dataset.steps} steps; MSE-30 "
                         f"needs {cfg.k_init + MSE_HORIZON} and --seq-len {cfg.seq_len}")
    key = dataset.obs_key
    world_model = build_world_model(cfg, dataset)

    # Transfer: load ψ from the base task (and its ψ*, F for the constraint), before training.
    base = None
    if cfg.init_from:
        base = load_checkpoint(cfg.init_from)
        check_transferable(WorldModelConfig.from_dict(base["world_model_config"]),
                           world_model.config)
        load_psi(world_model, base["world_model"])

    # Line 1-2 of Algorithm 2: dual variables and the initial phase.
    rewo = REWO(cfg.zeta_rec, cfg.nu_rec, cfg.lambda_rec_init, tau1=cfg.tau1, tau2=cfg.tau2,
                ma_rate=cfg.ma_rate).to(cfg.device)
    loss = DVBFLoss(world_model, rewo, initial_phase_means=cfg.initial_phase_means)
    curriculum = None
    if cfg.method == "bu":
        if "fisher" not in base:
            raise SystemExit(f"error: {cfg.init_from} has no Fisher information (ψ*, F); it was "
                             f"not written at the end of a sequence-model run")
        curriculum = BayesianUpdateLoss(world_model, base["psi_star"], base["fisher"],
                                        gamma=cfg.gamma, zeta_bu=cfg.zeta_bu, nu_bu=cfg.nu_bu,
                                        lambda_init=cfg.lambda_bu_init,
                                        ma_rate=cfg.ma_rate).to(cfg.device)
    optimizer = torch.optim.Adam(world_model_param_groups(
        world_model, cfg.lr, method=cfg.method, psi_lr_scale=cfg.psi_lr_scale,
        lambda_bu_init=cfg.lambda_bu_init or 1.0))
    trainer = WorldModelTrainer(loss, optimizer, curriculum=curriculum, grad_clip=cfg.grad_clip)

    from torchrl.record.loggers import get_logger
    logger = get_logger(cfg.logger, logger_name=str(out), experiment_name="logs")
    train_loader = dataset.loader("train", cfg.batch_size, cfg.seq_len, cfg.device)
    val_loader = dataset.loader("val", cfg.batch_size, cfg.seq_len, cfg.device)
    history: list[dict] = []

    def checkpoint(extra: dict | None = None) -> None:
        save_checkpoint({"world_model": world_model.state_dict(),
                         "world_model_config": world_model.config.as_dict(),
                         "trainer": trainer.state_dict(), "config": dataclasses.asdict(cfg),
                         "env": cfg.env, "obs_key": key, "updates": update,
                         **(extra or {})}, out / "checkpoint.pt")

    start = time.perf_counter()
    update = 0
    bar = tqdm(total=cfg.updates, desc=f"{cfg.env} {cfg.method}", disable=not cfg.progress)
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
        if cfg.minutes is not None and time.perf_counter() - start > 60 * cfg.minutes:
            break
    bar.close()
    wall = time.perf_counter() - start

    # The base-task posterior for later transfer: ψ* and the diagonal Fisher (§3.2.1).
    fisher = world_model_fisher(world_model, train_loader, key, cfg.fisher_batches)
    report = sequence_model_report(world_model, dataset, device=cfg.device, out_dir=out,
                                   batch_size=cfg.batch_size, seq_len=cfg.seq_len)
    checkpoint(transfer_payload(world_model, fisher))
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


if __name__ == "__main__":
    summary = main(parse_config(Config, sys.argv[1:], description=__doc__))
    print(json.dumps({k: v for k, v in summary.items() if not k.startswith("mse_per")}, indent=2))
