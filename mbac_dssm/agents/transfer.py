"""Moving ψ between tasks: compatibility checks, loading ψ, the payload a base checkpoint carries
(the Fisher itself is :func:`mbac_dssm.objectives.world_model_fisher`), and whether a transferred
pendulum model's latent space is its base's."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.envs import get_task, make_env
from mbac_dssm.evaluation.metrics import latent_alignment
from mbac_dssm.modules.world_model import PSI_MODULES, MultiLevelDVBF, WorldModelConfig

TRANSFER_FIELDS = ("d_y", "d_z", "action_dim", "k_init", "z_hidden", "transition_hidden",
                   "init_hidden")
"""what base and target must share for ψ to fit"""


class TransferMismatchError(ValueError):
    """Base and target world models cannot share ψ."""


def check_transferable(base: WorldModelConfig, target: WorldModelConfig) -> None:
    """Raise :class:`TransferMismatchError` naming every field where ψ would not fit."""
    diffs = [f"{f}: base {getattr(base, f)!r} vs target {getattr(target, f)!r}"
             for f in TRANSFER_FIELDS if tuple(_as_tuple(getattr(base, f))) != tuple(
                 _as_tuple(getattr(target, f)))]
    if diffs:
        raise TransferMismatchError(
            "cannot transfer the shared parameters ψ (z-encoder, transition, initial network): "
            + "; ".join(diffs) + ". Train the target with the base model's values (e.g. --d-y, "
            "--d-z) or pre-train a base model with the target's.")


def _as_tuple(v):
    return v if isinstance(v, (tuple, list)) else (v,)


def psi_state(world_model: MultiLevelDVBF) -> dict[str, torch.Tensor]:
    """ψ's tensors, detached and cloned, keyed as in the world model's ``state_dict``."""
    return {n: p.detach().clone() for n, p in world_model.psi_named_parameters()}


def load_psi(world_model: MultiLevelDVBF, state_dict: Mapping[str, torch.Tensor]) -> list[str]:
    """Copy ψ's entries of a (base) world-model ``state_dict`` into ``world_model``."""
    own = dict(world_model.named_parameters())
    names = [n for n in state_dict if n.split(".", 1)[0] in PSI_MODULES]
    if not names:
        raise TransferMismatchError("the base state_dict holds no ψ parameters")
    with torch.no_grad():
        for n in names:
            if own[n].shape != state_dict[n].shape:
                raise TransferMismatchError(f"{n}: base shape {tuple(state_dict[n].shape)} vs "
                                            f"target {tuple(own[n].shape)}")
            own[n].copy_(state_dict[n])
    return names


def load_task_parts(world_model: MultiLevelDVBF, state_dict: Mapping[str, torch.Tensor]
                    ) -> list[str]:
    """Copy the task-specific networks (y-encoder, x-decoder, y-decoder) of a base world-model
    ``state_dict`` into ``world_model``; the action gain, a property of the target's body, stays.

    Raises:
        TransferMismatchError: a part is missing or its shape differs (another observation kind).
    """
    own = dict(world_model.task_named_parameters())
    names = [n for n in own if n != "log_action_gain"]
    missing = [n for n in names if n not in state_dict]
    wrong = [n for n in names if n in state_dict and own[n].shape != state_dict[n].shape]
    if missing or wrong:
        raise TransferMismatchError(
            f"the base's task-specific parts do not fit this model ({(missing + wrong)[:3]}...): "
            f"--init-task-parts needs a base with the same observations and widths")
    with torch.no_grad():
        for n in names:
            own[n].copy_(state_dict[n])
    return names


def transfer_payload(world_model: MultiLevelDVBF, fisher: Mapping[str, torch.Tensor]
                     ) -> dict[str, Any]:
    """What a base checkpoint carries for the curriculum: ψ* and F."""
    return {"psi_star": psi_state(world_model), "fisher": {k: v.cpu() for k, v in fisher.items()}}


def world_model_of(checkpoint: str | Path) -> tuple[MultiLevelDVBF, dict[str, Any]]:
    """The world model a checkpoint (MBAC or sequence model) holds, in eval mode, and the
    checkpoint."""
    ckpt = load_checkpoint(checkpoint)
    return world_model_from(ckpt), ckpt


def world_model_from(ckpt: Mapping[str, Any]) -> MultiLevelDVBF:
    """The world model a loaded checkpoint holds, in eval mode."""
    model = MultiLevelDVBF(WorldModelConfig.from_dict(ckpt["world_model_config"]))
    model.load_state_dict(ckpt["world_model"])
    return model.eval()


def with_action_gain(world_model: MultiLevelDVBF, gain: torch.Tensor) -> MultiLevelDVBF:
    """A copy of ``world_model`` whose transition reads ``gain ⊙ u`` (:attr:`WorldModelConfig.
    action_gain`), in eval mode."""
    config = WorldModelConfig(**{**world_model.config.as_dict(), "action_gain": True})
    copy = MultiLevelDVBF(config)
    copy.load_state_dict(world_model.state_dict(), strict=False)
    with torch.no_grad():
        copy.log_action_gain.copy_(gain.detach().log())
    return copy.eval()


def alignment_episodes(env_name: str, action_repeat: int | None, *, episodes: int = 8,
                       steps: int = 100, seed: int = 1, reset_mode: str = "random"):
    """``[episodes, steps]`` random-action episodes from ``reset_mode`` starts in ``env_name``
    (with ``"physics_state"``), the same for the same seed, the caller's RNG untouched: what the
    alignment is measured on (random states) and an MBAC run's world model
    (:meth:`~mbac_dssm.agents.mbac.MBACAgent.model_mse`)."""
    env = make_env(env_name, action_repeat=action_repeat, max_steps=steps, seed=seed,
                   reset_mode=reset_mode)
    try:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            return torch.stack([env.rollout(steps) for _ in range(episodes)])
    finally:
        env.close()


def state_base_of(checkpoint: str | Path, init_from: str | None,
                  base: str | Path | None = None, *, gain: torch.Tensor | None = None
                  ) -> tuple[MultiLevelDVBF, dict[str, Any]]:
    """The state model (and its checkpoint) that a run's z is measured against: ``base``, or the
    run's ``init_from``, followed through pixel bases to the state model their own ψ came from
    (the heavy pendulum from the curriculum's pixel stage: that stage's z is its state base's).
    With the run's learnt action ``gain``, the base reads ``gain ⊙ u`` as well, so that its z
    follows the target's body.

    Raises:
        ValueError: the run names no base and none is given, or a pixel base has no state base.
    """
    base = base or init_from
    if not base:
        raise ValueError(f"{checkpoint} names no base (--init-from): pass one")
    base_model, base_ckpt = world_model_of(base)
    while base_model.config.pixels:  # a pixel base: the state model its own ψ came from
        parent = base_ckpt.get("config", {}).get("init_from")
        if not parent:
            raise ValueError(f"{base} is a pixel model with no state base (--init-from) of its "
                             f"own: pass a state-task checkpoint as the base")
        base, (base_model, base_ckpt) = parent, world_model_of(parent)
    if gain is not None and base_model.action_gain() is None:
        base_model = with_action_gain(base_model, gain)
    return base_model, base_ckpt


def transfer_alignment(checkpoint: str | Path, base: str | Path | None = None, *,
                       episodes: int = 8, steps: int = 100, seed: int = 1) -> dict[str, float]:
    """:func:`~mbac_dssm.evaluation.metrics.latent_alignment` of a run's world model
    against its base's (the run's ``init_from`` unless ``base`` is given), on ``episodes``
    random-action episodes of ``steps`` decisions from random states in the run's env. A pixel
    base is followed to the state model it came from (the heavy pendulum from the curriculum's
    pixel stage: that stage's z is its state base's), which reads the true state observation;
    where the run learnt (or was given) an action gain, the base filters with the same gain, so
    that its z follows the target's body (without it the light base runs light dynamics on heavy
    data).

    Raises:
        ValueError: the run names no base and none is given.
    """
    model, ckpt = world_model_of(checkpoint)
    cfg = ckpt["config"]
    base_model, _ = state_base_of(checkpoint, cfg.get("init_from"), base,
                                  gain=model.action_gain())
    played = alignment_episodes(cfg["env"], cfg.get("action_repeat"), episodes=episodes,
                                steps=steps, seed=seed)
    obs_key = "pixels" if "pixels" in played.keys() else "observation"
    return latent_alignment(model, base_model, played, obs_key,
                            domain=get_task(cfg["env"]).domain)
