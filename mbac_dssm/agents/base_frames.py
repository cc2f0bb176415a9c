"""Frames rendered from a state base's replay: the pixel stage's y-level fitted to the base's.

A pixel stage of the curriculum starts with a fresh frame encoder q(y | x) and decoder p(x | y)
beside the base's ψ. The warm-up then has to find, from frames alone, a y that the base's
z-encoder and transition read as the base's state; where the task's moving part is a few pixels
(the cart-pole's pole at 32×32) it does not (docs/results.md, "The cart-pole"). The base's replay
holds the states its own data visited (``"physics_state"``: positions, then velocities), and a
frame depends on the positions alone, so the simulator can draw the frame of every replayed step
without stepping the env. On those pairs the frame encoder learns to give the base's q(y | x_state)
(the KL between them) and the frame decoder to draw the frame from the base's y; the pixel model's
y-decoder p(y | z) is then the base's own, since y now lives where the base's does. The carried-over
actor, critic and reward model and the frozen transition read the pixel z as they read the base's
from the first pixel env step.

This uses the simulator's renderer on states the base already collected: no pixel env step is
taken, and the frames count in no env-step budget (docs/method.md says so where it lists the
deviation).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.transfer import world_model_from
from mbac_dssm.data.memmap import DataError, read_memmap_tree
from mbac_dssm.envs import get_task, make_env
from mbac_dssm.modules.distributions import gaussian_nll, kl_diag_gaussians, sample
from mbac_dssm.modules.world_model import MultiLevelDVBF


def base_replay_states(init_from: str | Path, limit: int | None = None, seed: int = 0
                       ) -> tuple[dict, torch.Tensor, torch.Tensor]:
    """The base checkpoint, its replayed observations ``[N, d_x]`` and positions ``[N, n_q]``
    (up to ``limit`` steps drawn without replacement, the same for the same seed).

    Raises:
        DataError: the checkpoint is not a state-task MBAC run's, or its replay snapshot is missing.
    """
    path = Path(init_from)
    ckpt = load_checkpoint(path)
    replay, cfg = ckpt.get("replay"), ckpt.get("config", {})
    env = cfg.get("env")
    if not replay or not env or get_task(env).pixels:
        raise DataError(f"{path} is not a state-task MBAC run's checkpoint with a replay "
                        f"snapshot: frames are rendered from a state base's replayed states")
    data = read_memmap_tree(path.parent / replay["folder"], batch_len=replay["len"])
    n = replay["len"]
    idx = torch.arange(n)
    if limit is not None and limit < n:
        idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:limit]
    physics = data["physics_state"][idx].float()
    n_q = physics.shape[-1] // 2  # all positions, then all velocities (Simulator.physics_state)
    return ckpt, data["observation"][idx].float(), physics[:, :n_q]


def render_positions(env_name: str, positions: torch.Tensor, progress: Callable | None = None
                     ) -> torch.Tensor:
    """The frames ``[N, 3, H, W]`` (uint8) of ``env_name`` at each row of ``positions`` (the
    physics' ``qpos``), drawn by its own renderer: what its camera shows at those states."""
    env = make_env(env_name, max_steps=1, seed=0)
    try:
        sim = env.sim
        frames = []
        for row in positions.numpy().astype(np.float64):
            sim.physics.data.qpos[:] = row
            sim.physics.forward()  # the bodies' poses from the positions
            frames.append(torch.from_numpy(sim.pixels().copy()))
            if progress is not None:
                progress()
        return torch.stack(frames)
    finally:
        env.close()


def fit_frames_to_base(world_model: MultiLevelDVBF, base_model: MultiLevelDVBF,
                       frames: torch.Tensor, observations: torch.Tensor, *, updates: int,
                       batch_size: int = 256, lr: float = 3e-4, seed: int = 0,
                       on_update: Callable[[dict], None] | None = None) -> dict[str, float]:
    """Fit ``world_model``'s frame encoder and decoder to the base's y on paired frames and
    state observations; copy the base's y-decoder. ψ is not touched.

    Each update draws ``batch_size`` pairs and minimises ``KL(q_base(y | x_state) || q(y | frame))
    + (-log p(frame | y))`` with y drawn from the base's q (nats per frame, summed over y's
    dimensions and the frame's pixels).

    Returns:
        the last update's ``kl_y`` (nats) and ``rec`` (nats), and ``rec_naive``: the
        reconstruction of the mean frame, what a decoder that ignored y would reach.
    """
    if not world_model.config.pixels or base_model.config.pixels:
        raise ValueError("fit_frames_to_base fits a pixel model to a state base")
    if world_model.config.d_y != base_model.config.d_y:
        raise ValueError(f"d_y differs: pixel model {world_model.config.d_y}, base "
                         f"{base_model.config.d_y}")
    device = next(world_model.parameters()).device
    with torch.no_grad():
        world_model.y_decoder.load_state_dict(base_model.y_decoder.state_dict())
        target = base_model.encode(observations.to(next(base_model.parameters()).device))
        y_loc, y_scale = target.loc.to(device), target.scale.to(device)
    params = [*world_model.y_encoder.parameters(), *world_model.x_decoder.parameters()]
    optimizer = torch.optim.Adam(params, lr=lr)
    generator = torch.Generator().manual_seed(seed)
    scale, dims = world_model.config.obs_scale, world_model.obs_event_dims
    logs = {}
    for _ in range(updates):
        idx = torch.randint(len(frames), (batch_size,), generator=generator)
        x = world_model.preprocess(frames[idx].to(device))
        q = world_model.y_encoder(x)
        kl_y = kl_diag_gaussians(y_loc[idx], y_scale[idx], q[0], q[1]).mean()
        rec = gaussian_nll(x, world_model.x_decoder(sample(y_loc[idx], y_scale[idx])), scale,
                           dims).mean()
        optimizer.zero_grad(set_to_none=True)
        (kl_y + rec).backward()
        optimizer.step()
        logs = {"kl_y": kl_y.item(), "rec": rec.item()}
        if on_update is not None:
            on_update(logs)
    with torch.no_grad():
        sub = world_model.preprocess(frames[:1024].to(device))
        naive = gaussian_nll(sub, sub.mean(0, keepdim=True).expand_as(sub), scale, dims).mean()
    return {**logs, "rec_naive": float(naive)}


def fit_to_base_frames(world_model: MultiLevelDVBF, env_name: str, init_from: str | Path, *,
                       updates: int, frames: int = 20000, batch_size: int = 256,
                       lr: float = 3e-4, seed: int = 0, progress: Callable | None = None
                       ) -> dict[str, float]:
    """:func:`fit_frames_to_base` on up to ``frames`` steps of the base's replay rendered in
    ``env_name`` (the pixel task of the base's system); the summary it returns, with ``frames``."""
    ckpt, observations, positions = base_replay_states(init_from, frames, seed)
    base_task = get_task(ckpt["config"]["env"])
    if base_task.domain != get_task(env_name).domain:
        raise DataError(f"the base ran {base_task.name}, another system than {env_name}")
    rendered = render_positions(env_name, positions, progress)
    summary = fit_frames_to_base(world_model, world_model_from(ckpt), rendered, observations,
                                 updates=updates, batch_size=batch_size, lr=lr, seed=seed,
                                 on_update=(lambda _: progress()) if progress else None)
    return {**summary, "frames": len(rendered)}
