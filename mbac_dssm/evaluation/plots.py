"""Pictures a researcher wants from a run: curves, truth / filtered / predicted, latent manifolds."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from mbac_dssm.modules.world_model import MultiLevelDVBF


def pyplot():
    """matplotlib's pyplot on the Agg backend (a clear error if matplotlib is missing)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - part of the README install
        raise ImportError("plots need matplotlib: pip install 'mbac_dssm[plots]'") from error
    return plt


def _save(fig, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    pyplot().close(fig)
    return out


def plot_curves(history: Sequence[Mapping[str, float]], keys: Sequence[str], out: str | Path, *,
                x_key: str = "update", title: str = "", log_keys: Sequence[str] = ()) -> Path:
    """One panel per key of ``history`` (a list of logged rows) against ``x_key``."""
    plt = pyplot()
    keys = [k for k in keys if any(k in row for row in history)]
    cols = min(3, max(1, len(keys)))
    rows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        pts = [(r[x_key], r[key]) for r in history if key in r and x_key in r]
        if pts:
            xs, ys = zip(*pts)
            ax.plot(xs, ys, lw=1)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel(x_key, fontsize=8)
        if key in log_keys and pts and min(ys) > 0:
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


def log_panel_top(ys: Sequence, spread: float = 100.0) -> float | None:
    """The top of a log-scaled panel's y-axis: ``spread`` times the 90th percentile of its finite
    positive values, or ``None`` where no value lies above that (the axis is left to
    matplotlib). One diverged point (an open-loop MSE of 10¹² among values of 0.05) otherwise
    sets the axis and flattens every other curve onto its floor."""
    values = np.concatenate([np.asarray(y, dtype=float).ravel() for y in ys] or [np.empty(0)])
    values = values[np.isfinite(values) & (values > 0)]
    if not values.size:
        return None
    top = spread * float(np.percentile(values, 90))
    return top if float(values.max()) > top else None


def plot_seed_bands(panels: Mapping[str, Mapping[str, tuple[Sequence[float], Sequence]]],
                    out: str | Path, *, x_label: str, title: str = "",
                    log_panels: Sequence[str] = ()) -> Path:
    """Curves of several methods over seeds: per panel ``{method: (xs, ys)}`` with ``ys`` one
    row per seed; the line is the mean over seeds, the band their min-max. A method keeps its
    colour in every panel, also where another panel leaves it out. A log panel's axis stops at
    :func:`log_panel_top` (its title then says so)."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    colour = {m: f"C{i}" for i, m in enumerate(dict.fromkeys(
        m for curves in panels.values() for m in curves))}
    fig, axes = plt.subplots(1, len(panels), figsize=(max(6.0, 4.4 * len(panels)), 3.8),
                             squeeze=False)
    for ax, (panel, curves) in zip(axes.flat, panels.items()):
        for method, (xs, ys) in curves.items():
            ys = np.asarray(ys, dtype=float)
            ax.plot(xs, ys.mean(0), color=colour[method], label=f"{method} (n={len(ys)})")
            ax.fill_between(xs, ys.min(0), ys.max(0), color=colour[method], alpha=0.2)
        ax.set_title(panel, fontsize=10)
        ax.set_xlabel(x_label)
        ax.xaxis.set_major_locator(MaxNLocator(5))
        if panel in log_panels:
            ax.set_yscale("log")
            top = log_panel_top([ys for _, ys in curves.values()])
            if top is not None:
                ax.set_ylim(top=top)
                ax.set_title(f"{panel}\n(values above {top:.3g} off the axis)", fontsize=10)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{title}\n(line: mean over seeds, band: min-max)".strip(), fontsize=9)
    fig.tight_layout()
    return _save(fig, out)


def plot_iqm_bands(curves: Mapping[str, Mapping[str, Sequence[float]]], out: str | Path, *,
                   x_label: str, y_label: str, title: str = "", confidence: float = 0.95,
                   log_y: bool = False) -> Path:
    """Sample-efficiency curves: per method ``{steps, iqm, ci_low, ci_high, runs}`` (those of
    :func:`mbac_dssm.evaluation.stats.iqm_curve`); the line is the IQM over seeds, the band its
    bootstrap confidence interval."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for i, (method, c) in enumerate(curves.items()):
        if not c["steps"]:
            continue
        ax.plot(c["steps"], c["iqm"], color=f"C{i}", label=f"{method} (n={c.get('runs', '?')})")
        ax.fill_between(c["steps"], c["ci_low"], c["ci_high"], color=f"C{i}", alpha=0.2)
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.xaxis.set_major_locator(MaxNLocator(5))
    if log_y:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.suptitle(f"{title}\n(line: IQM over seeds, band: {100 * confidence:.0f} % stratified-"
                 f"bootstrap CI)".strip(), fontsize=9)
    fig.tight_layout()
    return _save(fig, out)


@torch.no_grad()
def plot_reconstructions(world_model: MultiLevelDVBF, episode: TensorDictBase, obs_key: str,
                         out: str | Path, *, horizon: int = 30, observation_names=None,
                         frames: int = 12) -> Path:
    """Truth / filtered / predicted for one episode (Figure 5.5 for frames, curves for states).

    *Filtered* decodes the posterior mean of every step; *predicted* filters the first
    ``k_init`` steps and then runs open loop on the true actions for ``horizon`` steps.
    """
    plt = pyplot()
    k = world_model.config.k_init
    length = min(episode.shape[0], k + horizon)
    ep = episode[:length].unsqueeze(0)
    x, u = ep.get(obs_key), ep.get("action")
    truth = world_model.preprocess(x)[0].cpu()
    post = world_model.filter(x, u, sample_latents=False)
    filtered = world_model.decode(post.z_loc)[0].cpu()
    predicted = world_model.predict(x, u, context=k)[0].cpu()
    if world_model.config.pixels:
        stride = max(1, length // frames)
        idx = list(range(0, length, stride))[:frames]
        fig, axes = plt.subplots(3, len(idx), figsize=(len(idx) * 0.9, 3.2), squeeze=False)
        for j, t in enumerate(idx):
            images = [truth[t], filtered[t], predicted[t - k] if t >= k else None]
            for i, img in enumerate(images):
                ax = axes[i, j]
                ax.set_xticks([]), ax.set_yticks([])
                if img is not None:
                    ax.imshow(img.clamp(0, 1).permute(1, 2, 0).numpy())
                else:
                    ax.axis("off")
            axes[0, j].set_title(f"t={t}", fontsize=7)
        for i, name in enumerate(("truth", "filtered", "predicted")):
            axes[i, 0].set_ylabel(name, fontsize=8)
            axes[i, 0].axis("on")
    else:
        dims = truth.shape[-1]
        names = observation_names or [f"x{d}" for d in range(dims)]
        fig, axes = plt.subplots(1, dims, figsize=(3.6 * dims, 2.8), squeeze=False)
        t = np.arange(length)
        for d in range(dims):
            ax = axes[0, d]
            ax.plot(t, truth[:, d], "k", lw=2, label="truth")
            ax.plot(t, filtered[:, d], "C0", label="filtered")
            ax.plot(t[k:], predicted[:, d], "C3--", label=f"predicted (open loop from t={k})")
            ax.axvline(k - 0.5, color="grey", lw=0.5)
            ax.set_title(names[d], fontsize=9)
        axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out)


def plot_latent_pairs(z: torch.Tensor, color: torch.Tensor, out: str | Path, *,
                      color_label: str = "velocity", max_points: int = 4000, title: str = ""
                      ) -> Path:
    """Every pair of latent dimensions, points coloured by a hidden quantity (Figures 5.2, 5.6).

    The diagonal shows each dimension against the colouring quantity.
    """
    plt = pyplot()
    z = z.reshape(-1, z.shape[-1]).cpu()
    c = color.reshape(-1).cpu()
    if z.shape[0] > max_points:
        keep = torch.randperm(z.shape[0], generator=torch.Generator().manual_seed(0))[:max_points]
        z, c = z[keep], c[keep]
    d = z.shape[1]
    fig, axes = plt.subplots(d, d, figsize=(1.9 * d + 1, 1.9 * d), squeeze=False)
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            ax.set_xticks([]), ax.set_yticks([])
            if j > i:
                ax.axis("off")
                continue
            if i == j:
                sc = ax.scatter(c, z[:, i], c=c, s=1, cmap="coolwarm")
                ax.set_xlabel(color_label, fontsize=6)
            else:
                sc = ax.scatter(z[:, j], z[:, i], c=c, s=1, cmap="coolwarm")
            if j == 0:
                ax.set_ylabel(f"z{i}", fontsize=8)
            if i == d - 1 and i != j:
                ax.set_xlabel(f"z{j}", fontsize=8)
    fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.6, label=color_label)
    fig.suptitle(title, fontsize=10)
    return _save(fig, out)
