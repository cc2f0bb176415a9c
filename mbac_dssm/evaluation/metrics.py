"""Sequence-model metrics (thesis §4.2.2): MSE-30, NLL / KL-z on held-out data, linear probes;
and, for a pendulum-state agent, its world model's accuracy by angle band in played episodes."""
from __future__ import annotations

from typing import Callable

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


def probe_targets(physics_state: torch.Tensor, physics_names: list[str], *,
                  rotating: bool = False) -> dict[str, torch.Tensor]:
    """The hidden quantities a probe should read from z, as ``{name: [..., k]}``.

    Angles enter as ``(cos, sin)`` (a linear map cannot unwrap an angle); velocities as is.
    Pendulum: ``angle``, ``velocity``. Cart-pole: ``cart_position``, ``pole_angle``,
    ``cart_velocity``, ``pole_velocity``. With ``rotating``, also each angular velocity ω as
    the rotating vector ``ω · (cos, sin)`` of its angle (``velocity_rotating``,
    ``pole_velocity_rotating``): a latent space that embeds the angle on a circle may hold the
    velocity that way, which no linear map turns back into ω.
    """
    s = physics_state.float()
    col = {n: s[..., i] for i, n in enumerate(physics_names)}
    angle = lambda a: torch.stack([a.cos(), a.sin()], dim=-1)  # noqa: E731
    if "theta" in col:
        out = {"angle": angle(col["theta"]), "velocity": col["theta_dot"][..., None]}
        spin = {"velocity_rotating": ("theta", "theta_dot")}
    else:
        out = {"cart_position": col["cart_pos"][..., None], "pole_angle": angle(col["phi"]),
               "cart_velocity": col["cart_vel"][..., None],
               "pole_velocity": col["phi_dot"][..., None]}
        spin = {"pole_velocity_rotating": ("phi", "phi_dot")}
    if rotating:
        out.update({k: col[w][..., None] * angle(col[a]) for k, (a, w) in spin.items()})
    return out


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
                    s_val: torch.Tensor, physics_names: list[str], *, skip: int = 0,
                    rotating: bool = False) -> dict[str, float]:
    """Fit a linear probe z → hidden state on training episodes, R² on validation episodes.

    Args:
        z_train, z_val: filtered latents ``[N, L, d_z]``.
        s_train, s_val: the matching ``physics_state`` ``[N, L, d_s]``.
        physics_names: names of the ``physics_state`` columns.
        skip: leading steps of each episode left out (the filter's warm-up).
        rotating: also probe each angular velocity as a rotating vector (:func:`probe_targets`).
    """
    flat = lambda t: t[:, skip:].reshape(-1, t.shape[-1])  # noqa: E731
    zt, zv = flat(z_train), flat(z_val)
    tt = probe_targets(flat(s_train), physics_names, rotating=rotating)
    tv = probe_targets(flat(s_val), physics_names, rotating=rotating)
    zv1 = torch.cat([zv.double(), torch.ones(zv.shape[0], 1, dtype=torch.float64)], dim=1)
    return {name: r2_score(zv1 @ fit_linear_probe(zt, tt[name]), tv[name]) for name in tt}


def knn_probe_r2(z_train: torch.Tensor, s_train: torch.Tensor, z_val: torch.Tensor,
                 s_val: torch.Tensor, physics_names: list[str], *, skip: int = 0,
                 rotating: bool = False, k: int = 5, chunk: int = 2048) -> dict[str, float]:
    """:func:`linear_probe_r2`'s R², read by ``k``-nearest-neighbour regression instead of a
    linear map: each validation step's target is the mean of those of its ``k`` nearest training
    steps in z (each coordinate standardised by the training steps' spread).

    A latent that holds a quantity in any smooth form scores near 1 here and may score far
    lower linearly (a curved or folded embedding); one that does not hold it scores ~0 or below
    either way. The two together tell "not in z" from "in z, not linearly".
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    flat = lambda t: t[:, skip:].reshape(-1, t.shape[-1]).double()  # noqa: E731
    zt, zv = flat(z_train), flat(z_val)
    if zt.shape[0] < k:
        raise ValueError(f"need at least k={k} training steps, got {zt.shape[0]}")
    mean, std = zt.mean(0), zt.std(0).clamp_min(1e-9)
    zt, zv = (zt - mean) / std, (zv - mean) / std
    nearest = torch.cat([torch.cdist(zv[i:i + chunk], zt).topk(k, largest=False).indices
                         for i in range(0, zv.shape[0], chunk)])
    tt = probe_targets(flat(s_train), physics_names, rotating=rotating)
    tv = probe_targets(flat(s_val), physics_names, rotating=rotating)
    return {name: r2_score(tt[name].double()[nearest].mean(1), tv[name]) for name in tt}


PENDULUM_BANDS = ((-1.01, 0.97), (0.97, 0.99), (0.99, 1.01))
"""bands of cos θ (θ = 0 upright): the swing, the edge (8°–14°, where the motor stops holding the
pole at ~12°), the rewarded band (within 8°)"""


def _angle(x: torch.Tensor) -> torch.Tensor:
    return torch.atan2(x[..., 1], x[..., 0])


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


@torch.no_grad()
def pendulum_model_accuracy(world_model: MultiLevelDVBF, episodes: list[TensorDictBase], *,
                            horizon: int = 10, exit_deg: float = 12.0, effect_horizon: int = 3,
                            bands: tuple[tuple[float, float], ...] = PENDULUM_BANDS
                            ) -> list[dict]:
    """How well a pendulum-state world model knows where the pole is and where it goes, in the
    episodes a policy played (closed loop, e.g. the evaluation's), by band of cos θ.

    Per band: ``n`` decisions; ``angle_err`` the mean |error| in degrees of the filter's angle
    (the decoded posterior mean the actor read, ``"z"``) against the true angle; ``step_err``
    the mean |error| of the model's one-decision angle change ``decode(q_trans(z, u)) −
    decode(z)`` against the true change (the velocity the model believes); ``open_loop_err``
    the mean |angle error| after ``horizon`` decisions predicted open loop from ``z`` with the
    actions taken; ``exits`` the decisions from which the true pole leaves ``exit_deg`` of
    upright within ``horizon`` decisions, and ``exits_predicted`` those of them where the
    open-loop prediction leaves it too (a model that never shows the fall predicts none);
    ``action_effect`` the mean angle difference in degrees after ``effect_horizon`` decisions
    predicted open loop from ``z`` under a constant action +1 against −1 (what the model
    believes the motor does there; compare :func:`pendulum_action_effect`, the simulator's).

    Args:
        world_model: the run's DVBF.
        episodes: ``[L]`` TensorDicts with ``"observation"`` (cos θ, sin θ), ``"z"`` (the
            filter's mean when acting) and ``"action"``, L > ``horizon``.
    """
    rows = [dict(band=b, n=0, angle_err=0.0, step_err=0.0, open_loop_err=0.0, exits=0,
                 exits_predicted=0, action_effect=0.0, _n_step=0, _n_open=0) for b in bands]
    deg, edge = 180.0 / torch.pi, exit_deg * torch.pi / 180.0
    for td in episodes:
        obs, z, u = td.get("observation"), td.get("z"), td.get("action")
        if obs.shape[-1] != 2 or obs.shape[0] <= horizon:
            raise ValueError("pendulum_model_accuracy needs (cos θ, sin θ) observations of "
                             f"more than {horizon} decisions, got {tuple(obs.shape)}")
        theta = _angle(obs)
        theta_hat = _angle(world_model.decode(z))
        nxt = world_model.transition_step(z[:-1], u[:-1], sample_next=False).z
        step_err = (_wrap(_angle(world_model.decode(nxt)) - theta_hat[:-1])
                    - _wrap(theta[1:] - theta[:-1])).abs()
        starts = obs.shape[0] - horizon
        plans = torch.stack([u[t:t + horizon] for t in range(starts)])
        pred = _angle(world_model.decode(world_model.rollout(z[:starts], plans)))
        truth = torch.stack([theta[t + 1:t + 1 + horizon] for t in range(starts)])
        exits = (_wrap(truth).abs() > edge).any(-1)
        predicted = (_wrap(pred).abs() > edge).any(-1)
        final_err = _wrap(pred[:, -1] - truth[:, -1]).abs()
        push = torch.ones(z.shape[0], effect_horizon, u.shape[-1], dtype=u.dtype,
                          device=u.device)
        effect = _wrap(_angle(world_model.decode(world_model.rollout(z, push)))[:, -1]
                       - _angle(world_model.decode(world_model.rollout(z, -push)))[:, -1])
        cos = obs[:, 0]
        for row, (low, high) in zip(rows, bands):
            m = (cos >= low) & (cos < high)
            ms = m[:starts]
            row["n"] += int(m.sum())
            row["angle_err"] += float(_wrap(theta_hat - theta)[m].abs().sum() * deg)
            row["step_err"] += float(step_err[m[:-1]].sum() * deg)
            row["open_loop_err"] += float(final_err[ms].sum() * deg)
            row["exits"] += int(exits[ms].sum())
            row["exits_predicted"] += int((exits & predicted)[ms].sum())
            row["action_effect"] += float(effect[m].sum() * deg)
            row["_n_step"] += int(m[:-1].sum())
            row["_n_open"] += int(ms.sum())
    for row in rows:
        row["angle_err"] /= max(row["n"], 1)
        row["action_effect"] /= max(row["n"], 1)
        row["step_err"] /= max(row.pop("_n_step"), 1)
        row["open_loop_err"] /= max(row.pop("_n_open"), 1)
    return rows


def pendulum_action_effect(decisions: int = 3, action_repeat: int = 4) -> float:
    """The simulator's answer to :func:`pendulum_model_accuracy`'s ``action_effect``: the angle
    difference in degrees after ``decisions`` decisions of constant torque +1 against −1, from
    the pole upright at rest (DMC's pendulum)."""
    import numpy as np
    from dm_control import suite

    env = suite.load("pendulum", "swingup")
    angles = []
    for u in (1.0, -1.0):
        env.reset()
        physics = env.physics
        with physics.reset_context():
            physics.named.data.qpos["hinge"] = np.pi
            physics.named.data.qvel["hinge"] = 0.0
        for _ in range(decisions * action_repeat):
            env.step([u])
        angles.append(float(physics.named.data.qpos["hinge"][0]))
    return float(np.rad2deg(angles[0] - angles[1]))


@torch.no_grad()
def state_observation(physics_state: torch.Tensor, domain: str) -> torch.Tensor:
    """The state task's observation of a ``physics_state`` (what the state env shows its model):
    pendulum ``[cos θ, sin θ]`` from ``[θ, θ̇]``, cart-pole ``[x, sin φ, cos φ]`` from ``[x, φ,
    ẋ, φ̇]`` (:meth:`mbac_dssm.envs.tasks.Simulator.observation`)."""
    s = physics_state.float()
    if domain == "pendulum":
        return torch.stack([s[..., 0].cos(), s[..., 0].sin()], dim=-1)
    return torch.stack([s[..., 0], s[..., 1].sin(), s[..., 1].cos()], dim=-1)


def observed_angle(obs: torch.Tensor, domain: str) -> torch.Tensor:
    """The pole's angle read from a state observation (:func:`state_observation`'s layout)."""
    if domain == "pendulum":
        return _angle(obs)
    return torch.atan2(obs[..., 1], obs[..., 2])


@torch.no_grad()
def precision_by_band(theta: torch.Tensor, omega: torch.Tensor, z: torch.Tensor,
                      z_base: torch.Tensor, read_angle: Callable[[torch.Tensor], torch.Tensor],
                      act_run: Callable[[torch.Tensor], torch.Tensor],
                      act_base: Callable[[torch.Tensor], torch.Tensor], *,
                      bands: tuple[tuple[float, float], ...] = PENDULUM_BANDS) -> list[dict]:
    """Where a catch is decided, does a transferred run's z carry what its base's z carries?

    On the same steps, ``z`` is the run's filter (e.g. from frames) and ``z_base`` its state
    base's (from the true angles). Per band of cos θ (θ = 0 upright): the steps in it; the angle
    the base's decoder reads (``read_angle``) from either, as mean |error| in degrees; the angular
    velocity a probe z_base → ω (least squares on all steps) reads from either, as mean |error|
    in rad/s; how far the base's actor moves when it reads z instead of z_base,
    ``|a_base(z) − a_base(z_base)|`` (what the filter alone changes); and how far the run's actor
    on z is from the base's on z_base. A base actor that is precise at the top and a filter that
    is not give a large gap in the upright band and none below.

    Args:
        theta, omega: ``[N]`` the true angle and angular velocity.
        z, z_base: ``[N, d_z]``.
        act_run, act_base: deterministic actors, ``[N, d_z] → [N, d_u]``.
    """
    one = lambda x: torch.cat([x.double(), torch.ones(x.shape[0], 1, dtype=torch.float64)], 1)  # noqa: E731
    probe = fit_linear_probe(z_base, omega.reshape(-1, 1))
    deg = 180.0 / torch.pi
    read = {"z": (read_angle(z), (one(z) @ probe).squeeze(-1)),
            "z_base": (read_angle(z_base), (one(z_base) @ probe).squeeze(-1))}
    a_base_zb = act_base(z_base)
    gap_base, gap_run = (act_base(z) - a_base_zb).abs(), (act_run(z) - a_base_zb).abs()
    cos, rows = theta.cos(), []
    for lo, hi in bands:
        m = (cos >= lo) & (cos < hi)
        row = {"cos_band": (lo, hi), "steps": int(m.sum())}
        if m.any():
            for name, (angle, w) in read.items():
                row[f"angle_err_{name}"] = float(_wrap(angle[m] - theta[m]).abs().mean() * deg)
                row[f"omega_err_{name}"] = float((w[m] - omega[m].double()).abs().mean())
            row["action_gap_base"] = float(gap_base[m].mean())
            row["action_gap_run"] = float(gap_run[m].mean())
        rows.append(row)
    return rows


@torch.no_grad()
def latent_alignment(world_model: MultiLevelDVBF, base_model: MultiLevelDVBF,
                     episodes: TensorDictBase, obs_key: str, *, skip: int | None = None,
                     domain: str = "pendulum") -> dict[str, float]:
    """Does a transferred model's latent space mean what its state base's does?

    The target model (e.g. pixels) filters ``episodes[obs_key]``; the base model (the domain's
    state task) filters the same episodes' true state observations, built from
    ``"physics_state"`` (:func:`state_observation`). An actor, critic and reward model learnt on
    the base's z act correctly on the target's z only where the two agree. Returns, over all
    steps after the filters' first ``skip`` (default k):

    * ``identity_r2``: 1 − Σ‖z − z_base‖² / Σ‖z_base − mean‖², how well z equals z_base as is
      (1: the same coordinates; ≤ 0: no better than the mean);
    * ``linear_r2``: the R² of the best affine map z → z_base (fitted and scored on the same
      steps): the base's information in z, whatever its coordinates;
    * ``angle_err``: the mean |pole angle| error in degrees of the base's decoder reading z, and
      ``base_angle_err`` the same for z_base (the floor);
    * ``y_saturation``: the share of the target's y means at the y-encoder's Tanh bounds
      (|y| > 0.99): near 1, every frame gives the same y and nothing reaches the latent space
      (the failure of a frame encoder whose Tanh saturated early in training).

    Args:
        episodes: ``[N, L]`` with ``obs_key``, ``"action"`` and ``"physics_state"``.
        domain: ``pendulum`` or ``cartpole``.
    """
    skip = world_model.config.k_init if skip is None else skip
    physics = episodes.get("physics_state")
    theta = physics[..., 0 if domain == "pendulum" else 1].float()
    state_obs = state_observation(physics, domain)
    action = episodes.get("action")
    out = world_model.filter(episodes.get(obs_key), action, sample_latents=False)
    z, saturation = out.z_loc, float((out.y_loc.abs() > 0.99).float().mean())
    z_base = base_model.filter(state_obs, action, sample_latents=False).z_loc
    z, z_base, theta = z[:, skip:].flatten(0, 1), z_base[:, skip:].flatten(0, 1), theta[:, skip:]
    spread = (z_base - z_base.mean(0)).pow(2).sum()
    z1 = torch.cat([z.double(), torch.ones(z.shape[0], 1, dtype=torch.float64)], dim=1)
    mapped = z1 @ fit_linear_probe(z, z_base)
    deg = 180.0 / torch.pi

    def err(zz):
        angle = observed_angle(base_model.decode(zz), domain)
        return float(_wrap(angle - theta.flatten()).abs().mean() * deg)
    return {"identity_r2": float(1 - (z - z_base).pow(2).sum() / spread),
            "linear_r2": r2_score(mapped, z_base), "angle_err": err(z),
            "base_angle_err": err(z_base), "y_saturation": saturation}
