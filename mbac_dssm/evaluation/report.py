"""``report``: the numbers and pictures of a trained sequence model on a dataset."""
from __future__ import annotations

import json

from pathlib import Path

import torch

from mbac_dssm.data.dataset import SequenceDataset
from mbac_dssm.evaluation.metrics import filtered_latents, linear_probe_r2, open_loop_mse
from mbac_dssm.evaluation.plots import plot_latent_pairs, plot_reconstructions
from mbac_dssm.modules.world_model import MultiLevelDVBF


@torch.no_grad()
def heldout_elbo(world_model: MultiLevelDVBF, loader, obs_key: str, batches: int) -> dict:
    """Mean ``nll`` (reconstruction), ``kl_z`` and ``kl_y`` over ``batches`` held-out batches."""
    sums = {"nll": 0.0, "kl_z": 0.0, "kl_y": 0.0}
    for _ in range(batches):
        b = loader.sample()
        terms = world_model.elbo_terms(b.get(obs_key), b.get("action"))
        sums["nll"] += float(terms.rec)
        sums["kl_z"] += float(terms.kl_z)
        sums["kl_y"] += float(terms.kl_y)
    return {k: v / batches for k, v in sums.items()}


@torch.no_grad()
def sequence_model_report(world_model: MultiLevelDVBF, dataset: SequenceDataset, *,
                          device: str | torch.device = "cpu", out_dir: str | Path | None = None,
                          probe_episodes: int = 200, mse_episodes: int = 200,
                          elbo_batches: int = 8, batch_size: int = 64, seq_len: int = 32,
                          pictures: bool = True) -> dict:
    """MSE-30 (and the naive predictor's), held-out NLL / KL, probe R²; optionally pictures.

    The probe is fitted on filtered latents of training episodes and scored on validation ones.
    """
    was_training = world_model.training
    world_model.eval()
    key = dataset.obs_key
    val = dataset.episodes("val", mse_episodes)
    result = open_loop_mse(world_model, val, key, device=device)
    loader = dataset.loader("val", batch_size, min(seq_len, dataset.steps), device)
    result.update(heldout_elbo(world_model, loader, key, elbo_batches))
    train_eps = dataset.episodes("train", probe_episodes)
    val_eps = dataset.episodes("val", probe_episodes)
    z_train = filtered_latents(world_model, train_eps, key, device=device)
    z_val = filtered_latents(world_model, val_eps, key, device=device)
    names = dataset.meta["physics_names"]
    result["probe_r2"] = linear_probe_r2(z_train, train_eps["physics_state"], z_val,
                                         val_eps["physics_state"], names,
                                         skip=world_model.config.k_init)
    if pictures and out_dir is not None:
        out_dir = Path(out_dir)
        plot_reconstructions(world_model, val[0].to(device), key, out_dir / "reconstructions.png",
                             observation_names=dataset.meta.get("observation_names"))
        vel = [i for i, n in enumerate(names) if n.endswith("_dot")][-1]
        plot_latent_pairs(z_val, val_eps["physics_state"][..., vel], out_dir / "latent_manifold.png",
                          color_label=names[vel],
                          title=f"filtered z on validation episodes, coloured by {names[vel]}")
    world_model.train(was_training)
    return result


def write_comparison(out, summary: dict, markdown: str) -> None:
    """A comparison's ``compare.json`` (the summary) and ``compare.md`` (its table) in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(summary, indent=2))
    (out / "compare.md").write_text(markdown)
