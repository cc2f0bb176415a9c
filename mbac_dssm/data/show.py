"""A picture of a few trajectories of a dataset: frames for pixels, curves for states."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mbac_dssm.data.dataset import SequenceDataset


def _pyplot():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - matplotlib ships with the README install
        raise ImportError("plots need matplotlib: pip install 'mbac_dssm[plots]'") from error
    return plt


def show_dataset(path: str | Path, out: str | Path, *, episodes: int = 4, frames: int = 12,
                 split: str = "train") -> Path:
    """Save a PNG of ``episodes`` trajectories of ``split`` to ``out`` and return its path."""
    plt = _pyplot()
    ds = SequenceDataset(path)
    eps = ds.episodes(split, episodes)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    phys = eps["physics_state"].numpy()
    names = ds.meta["physics_names"]
    if ds.obs_key == "pixels":
        stride = max(1, ds.steps // frames)
        pix = eps["pixels"][:, ::stride][:, :frames].permute(0, 1, 3, 4, 2).numpy()
        n, f = pix.shape[:2]
        fig, axes = plt.subplots(n, f, figsize=(f * 0.9, n * 1.05), squeeze=False)
        for i in range(n):
            for j in range(f):
                ax = axes[i, j]
                ax.imshow(pix[i, j])
                ax.set_xticks([]), ax.set_yticks([])
                if i == 0:
                    ax.set_title(f"t={j * stride}", fontsize=7)
                if j == 0:
                    ax.set_ylabel(f"ep {i}\n{names[1]}0={phys[i, 0, 1]:+.1f}", fontsize=7)
    else:
        obs = eps["observation"].numpy()
        obs_names = ds.meta["observation_names"]
        n = obs.shape[0]
        fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 4.6), squeeze=False, sharex=True)
        t = np.arange(ds.steps)
        for i in range(n):
            for d, name in enumerate(obs_names):
                axes[0, i].plot(t, obs[i, :, d], label=name)
            for d, name in enumerate(names):
                axes[1, i].plot(t, phys[i, :, d], label=name, linestyle="--")
            axes[0, i].set_title(f"episode {i}: observation (model input)", fontsize=8)
            axes[1, i].set_title("physics_state (hidden)", fontsize=8)
            axes[1, i].set_xlabel("step")
        axes[0, 0].legend(fontsize=7), axes[1, 0].legend(fontsize=7)
    fig.suptitle(f"{ds.env_name}: {ds.num_episodes(split)} {split} episodes of {ds.steps} steps "
                 f"(action repeat {ds.meta['action_repeat']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
