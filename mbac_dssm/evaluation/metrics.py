"""Sequence-model metrics (thesis §4.2.2): MSE-30, NLL / KL-z on held-out data, linear probes."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mbac_dssm.modules.world_model import MultiLevelDVBF


def _windows(episodes: TensorDictBase, length: int, stride: int) -> TensorDictBase:
    """All ``[length]`` windows of ``[N, L]`` episodes starting every ``stride`` steps."""
    n, total = episodes.shape
    if total < length:
        raise ValueError(f"episodes of {total} steps are shorter than a {length}-step window")
    starts = range(0, total - length + 1, stride)
    return torch.cat([episodes[:, s:s + length] for s in starts], dim=0)


@torch.no_grad()
def open_loop_mse(world_model: MultiLevelDVBF, episodes: TensorDictBase, obs_key: str, *,
                  context: int | None = None, horizon: int = 30, stride: int = 10,
                  batch_size: int = 256, device: str | torch.device = "cpu") -> dict:
    """MSE-``horizon`` of open-loop prediction, and of the naive "nothing moves" predictor.

    Every ``context + horizon`` window of the episodes is filtered on its first ``context``
    observations, then predicted ``horizon`` steps open loop with the true actions (§4.2.2).
    The squared error of each predicted step is averaged over windows and observation entries
    (frames in [0, 1]) and summed over the steps. The naive predictor repeats the last context
    observation.

    Returns:
        ``{"mse30", "mse30_naive", "per_step", "per_step_naive"}`` (keys say 30 whatever the
        horizon; the per-step lists have ``horizon`` entries).
    """
    context = world_model.config.k_init if context is None else context
    windows = _windows(episodes, context + horizon, stride)
    sq, sq_naive, count = 0.0, 0.0, 0
    for start in range(0, windows.shape[0], batch_size):
        w = windows[start:start + batch_size].to(device)
        x, u = w.get(obs_key), w.get("action")
        target = world_model.preprocess(x[:, context:])
        pred = world_model.predict(x, u, context=context)
        naive = world_model.preprocess(x[:, context - 1:context]).expand_as(target)
        dims = tuple(range(2, target.dim()))
        sq = sq + (pred - target).pow(2).mean(dims).sum(0)
        sq_naive = sq_naive + (naive - target).pow(2).mean(dims).sum(0)
        count += w.shape[0]
    per_step, per_step_naive = (sq / count).cpu(), (sq_naive / count).cpu()
    return {"mse30": float(per_step.sum()), "mse30_naive": float(per_step_naive.sum()),
            "per_step": per_step.tolist(), "per_step_naive": per_step_naive.tolist()}


@torch.no_grad()
def filtered_latents(world_model: MultiLevelDVBF, episodes: TensorDictBase, obs_key: str, *,
                     batch_size: int = 256, device: str | torch.device = "cpu") -> torch.Tensor:
    """Posterior means ``z_loc`` ``[N, L, d_z]`` of whole episodes (deterministic filter)."""
    out = []
    for start in range(0, episodes.shape[0], batch_size):
        e = episodes[start:start + batch_size].to(device)
        out.append(world_model.filter(e.get(obs_key), e.get("action"),
                                      sample_latents=False).z_loc.cpu())
    return torch.cat(out)


def probe_targets(physics_state: torch.Tensor, physics_names: list[str]) -> dict[str, torch.Tensor]:
    """The hidden quantities a probe should read from z, as ``{name: [..., k]}``.

    Angles enter as ``(cos, sin)`` (a linear map cannot unwrap an angle); velocities as is.
    Pendulum: ``angle``, ``velocity``. Cart-pole: ``cart_position``, ``pole_angle``,
    ``cart_velocity``, ``pole_velocity``.
    """
    s = physics_state.float()
    col = {n: s[..., i] for i, n in enumerate(physics_names)}
    angle = lambda a: torch.stack([a.cos(), a.sin()], dim=-1)  # noqa: E731
    if "theta" in col:
        return {"angle": angle(col["theta"]), "velocity": col["theta_dot"][..., None]}
    return {"cart_position": col["cart_pos"][..., None], "pole_angle": angle(col["phi"]),
            "cart_velocity": col["cart_vel"][..., None], "pole_velocity": col["phi_dot"][..., None]}


def fit_linear_probe(z: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Least-squares ``W`` (with a bias row) such that ``[z, 1] @ W ≈ target``."""
    z1 = torch.cat([z.double(), torch.ones(z.shape[0], 1, dtype=torch.float64)], dim=1)
    return torch.linalg.lstsq(z1, target.double()).solution


def r2_score(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Coefficient of determination, averaged over the target's columns."""
    target = target.double()
    ss_res = (target - pred.double()).pow(2).sum(0)
    ss_tot = (target - target.mean(0)).pow(2).sum(0).clamp_min(1e-12)
    return float((1 - ss_res / ss_tot).mean())


def linear_probe_r2(z_train: torch.Tensor, s_train: torch.Tensor, z_val: torch.Tensor,
                    s_val: torch.Tensor, physics_names: list[str], *, skip: int = 0
                    ) -> dict[str, float]:
    """Fit a linear probe z → hidden state on training episodes, R² on validation episodes.

    Args:
        z_train, z_val: filtered latents ``[N, L, d_z]``.
        s_train, s_val: the matching ``physics_state`` ``[N, L, d_s]``.
        physics_names: names of the ``physics_state`` columns.
        skip: leading steps of each episode left out (the filter's warm-up).
    """
    flat = lambda t: t[:, skip:].reshape(-1, t.shape[-1])  # noqa: E731
    zt, zv = flat(z_train), flat(z_val)
    tt, tv = probe_targets(flat(s_train), physics_names), probe_targets(flat(s_val), physics_names)
    zv1 = torch.cat([zv.double(), torch.ones(zv.shape[0], 1, dtype=torch.float64)], dim=1)
    return {name: r2_score(zv1 @ fit_linear_probe(zt, tt[name]), tv[name]) for name in tt}
