"""The agent's networks in latent space (thesis §2.4.4, Table B.3): reward, actor, critic.

All read the latent state under ``latent_key`` (default ``"z"``):

* reward model ``r(z, u)``: ``TensorDictModule`` in ``[latent_key, "action"]`` out
  ``["reward"]``; :func:`reward_head` gives the same network writing ``("next", "reward")``,
  the layout of TorchRL's :class:`~torchrl.modules.WorldModel`;
* actor ``π(u | z)``: a TorchRL ``ProbabilisticActor`` with a tanh-squashed Gaussian, in
  ``[latent_key]`` out ``["action", "action_log_prob"]`` (``"loc"``, ``"scale"`` as
  intermediate keys);
* critic ``V(z)``: a TorchRL ``ValueOperator``, in ``[latent_key]`` out ``["state_value"]``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from mbac_dssm.modules.networks import mlp


class RewardModel(nn.Module):
    """``r(z, u)``: an MLP (Table B.3: 256-256, ReLU) over the latent state and the action.

    With ``reward_range=(low, high)`` the output is squashed into that interval,
    ``low + (high - low) · sigmoid(net)``, starting near ``low``. DMC rewards lie in [0, 1] per
    control step; bounded, the model cannot extrapolate to negative or huge rewards on the
    imagined latents it never saw data for, which the actor would otherwise exploit and the
    critic's bootstrapped targets amplify (in a pixel MBAC run an unbounded model drove imagined
    rewards to -0.9 per decision and λ-returns to ~100 within 800 actor-critic updates).
    """

    def __init__(self, d_z: int, d_u: int, hidden: Sequence[int] = (256, 256),
                 reward_range: tuple[float, float] | None = None):
        super().__init__()
        self.net = mlp(d_z + d_u, 1, hidden)
        self.reward_range = None
        if reward_range is not None:
            low, high = (float(v) for v in reward_range)
            if not high > low:
                raise ValueError(f"reward_range must be (low, high) with high > low, "
                                 f"got {reward_range}")
            self.reward_range = (low, high)
            with torch.no_grad():  # start predicting ~2 % of the range above low
                self.net[-1].bias.fill_(-4.0)

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = self.net(torch.cat([z, u], dim=-1))
        if self.reward_range is None:
            return out
        low, high = self.reward_range
        return low + (high - low) * torch.sigmoid(out)


def make_reward_module(d_z: int, d_u: int, hidden: Sequence[int] = (256, 256), *,
                       reward_range: tuple[float, float] | None = None,
                       latent_key: NestedKey = "z") -> TensorDictModule:
    """The reward model with keys: in ``[latent_key, "action"]``, out ``["reward"]``;
    optionally bounded to ``reward_range``."""
    return TensorDictModule(RewardModel(d_z, d_u, hidden, reward_range),
                            in_keys=[latent_key, "action"], out_keys=["reward"])


def reward_head(reward_model: TensorDictModule) -> TensorDictModule:
    """The same reward network (shared parameters) writing under ``"next"``: ``r(z_t, u_t)``
    as the reward of the step that leaves ``z_t``.

    TorchRL's :class:`~torchrl.modules.WorldModel` runs its ``dynamics`` before its
    ``reward_head`` and :class:`~torchrl.envs.model_based.WorldModelEnv` reads
    ``("next", "reward")``. Our dynamics (:meth:`MultiLevelDVBF.transition_module`) write
    ``("next", "z")`` and leave the root ``"z"`` alone, so this head still reads ``z_t``, not
    ``z_{t+1}``. Out keys already under ``"next"`` are kept.
    :func:`~mbac_dssm.agents.imagined_env.torchrl_world_model_env` assembles the whole
    ``WorldModelEnv``.

    Example:
        >>> from torchrl.modules import WorldModel
        >>> from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
        >>> wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_z=4))
        >>> reward = make_reward_module(4, 1)
        >>> model = WorldModel(wm.filter_module(), wm.transition_module(), reward_head(reward))
        >>> import torch; from tensordict import TensorDict
        >>> td = model.step(TensorDict(z=torch.randn(3, 4), action=torch.zeros(3, 1),
        ...                            batch_size=[3]))
        >>> td["next", "reward"].shape, td["next", "z"].shape
        (torch.Size([3, 1]), torch.Size([3, 4]))
    """
    if type(reward_model) is not TensorDictModule:
        raise TypeError(f"reward_head wraps a TensorDictModule, got {type(reward_model).__name__}")
    out_keys = [key if isinstance(key, tuple) and key[0] == "next" else
                ("next", *(key if isinstance(key, tuple) else (key,)))
                for key in reward_model.out_keys]
    return TensorDictModule(reward_model.module, in_keys=reward_model.in_keys, out_keys=out_keys)


class _ScaleFloor(nn.Module):
    """Keeps the actor's scale at least ``min_scale`` (a never-collapsing exploration)."""

    def __init__(self, min_scale: float):
        super().__init__()
        self.min_scale = min_scale

    def forward(self, loc, scale):
        return loc, scale + self.min_scale


def make_actor(d_z: int, action_spec: Bounded, hidden: Sequence[int] = (128, 128), *,
               min_scale: float = 1e-2, loc_bound: float = 0.0, latent_key: NestedKey = "z",
               log_prob_key: NestedKey = "action_log_prob") -> ProbabilisticActor:
    """``π(u | z)``: MLP (Table B.3: 128-128) → ``(loc, scale)`` → ``TanhNormal`` in the
    action box. ``ExplorationType.RANDOM`` samples (reparameterised), ``DETERMINISTIC`` takes
    the mode. ``loc_bound`` > 0 keeps the location before the tanh in ``(−b, b)`` through
    ``b · tanh(loc / b)`` (TorchRL's ``tanh_loc``; DreamerV1 uses b = 5): a score-function
    gradient cannot then push it to saturations it never returns from."""
    d_u = action_spec.shape[-1]
    net = nn.Sequential(mlp(d_z, 2 * d_u, hidden),
                        NormalParamExtractor(scale_mapping="biased_softplus_1.0"))
    module = TensorDictModule(nn.Sequential(net), in_keys=[latent_key], out_keys=["loc", "scale"])
    floor = TensorDictModule(_ScaleFloor(min_scale), in_keys=["loc", "scale"],
                             out_keys=["loc", "scale"])
    return ProbabilisticActor(
        TensorDictSequential(module, floor), in_keys=["loc", "scale"], out_keys=["action"],
        spec=action_spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high,
                             **({"tanh_loc": True, "upscale": float(loc_bound)}
                                if loc_bound > 0 else {})},
        return_log_prob=True, log_prob_key=log_prob_key, default_interaction_type="random")


def make_critic(d_z: int, hidden: Sequence[int] = (256, 256), *,
                latent_key: NestedKey = "z") -> ValueOperator:
    """``V(z)``: MLP (Table B.3: 256-256), in ``[latent_key]`` out ``["state_value"]``."""
    return ValueOperator(mlp(d_z, 1, hidden), in_keys=[latent_key], out_keys=["state_value"])


class LatentAgent(nn.Module):
    """Reward model, actor and critic over the latent state (Table B.3 sizes by default); the
    reward model is bounded to ``reward_range`` when given (see
    :class:`~mbac_dssm.modules.agent.RewardModel`)."""

    def __init__(self, d_z: int, action_spec, *, reward_hidden=(256, 256),
                 actor_hidden=(128, 128), critic_hidden=(256, 256),
                 reward_range: tuple[float, float] | None = None, actor_loc_bound: float = 0.0):
        super().__init__()
        d_u = action_spec.shape[-1]
        self.reward_model = make_reward_module(d_z, d_u, reward_hidden,
                                               reward_range=reward_range)
        self.actor = make_actor(d_z, action_spec, actor_hidden, loc_bound=actor_loc_bound)
        self.critic = make_critic(d_z, critic_hidden)
