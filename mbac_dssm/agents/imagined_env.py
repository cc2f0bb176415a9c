"""Imagination: the world model's latent transition and a reward model as a TorchRL env."""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (ProbabilisticTensorDictModule, TensorDictModule,
                           TensorDictModuleBase, TensorDictSequential)
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase
from torchrl.envs.model_based import WorldModelEnv
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import SafeProbabilisticModule, WorldModel
from torchrl.modules.distributions.utils import sample_and_log_prob

from mbac_dssm.modules.agent import reward_head
from mbac_dssm.modules.world_model import MultiLevelDVBF

DONE_KEYS = ("done", "terminated", "truncated")


class LatentImaginationEnv(ModelBasedEnvBase):
    """Roll the latent dynamics ``z' ~ q_trans(z' | z, u)`` with a learnt reward ``r(z, u)``.

    A TorchRL :class:`~torchrl.envs.ModelBasedEnvBase` stepping in the layout of TorchRL's
    :class:`~torchrl.modules.WorldModel`: the world model's
    :meth:`~mbac_dssm.modules.world_model.MultiLevelDVBF.transition_module` writes
    ``("next", latent_key)`` and :func:`~mbac_dssm.modules.agent.reward_head` writes
    ``("next", "reward")`` from the *current* latent. Any TorchRL policy reading ``latent_key``
    can ``rollout`` in it. Reset it from posterior latents (``env.reset(TensorDict(z=...))``,
    any batch size, whatever the env's own) or, without a TensorDict, from the prior
    ``N(0, I)``. Imagination never terminates.

    The next latent follows the exploration type (``set_exploration_type``): a reparameterised
    draw under ``RANDOM``, the transition's mean under ``DETERMINISTIC`` (and ``MODE``,
    ``MEAN``), ``default_interaction_type`` when none is set; always the mean with
    :attr:`transition_mean`.

    Keys: observation and state ``latent_key`` ``[d_z]``; ``"action"`` ``[d_u]`` in ``[-1, 1]``;
    the reward model's out key (``"reward"``) ``[1]``: ``r(z_t, u_t)``, the reward of the step
    that leaves ``z_t``.

    Args:
        world_model: supplies the transition.
        reward_model: ``TensorDictModule`` in ``[latent_key, "action"]`` out ``["reward"]``
            (or already ``[("next", "reward")]``).
        latent_key: where the latent lives in the TensorDicts (``"z"``).
        default_interaction_type: the transition's behaviour outside any
            ``set_exploration_type`` (``RANDOM``: draw).
        batch_size: the env's batch size (imagination starts); ``reset`` may change it.
        device: where the env's tensors live.

    Example:
        >>> from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
        >>> from mbac_dssm.modules.agent import make_reward_module
        >>> wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_z=4))
        >>> env = LatentImaginationEnv(wm, make_reward_module(4, 1), batch_size=[8])
        >>> td = env.rollout(15, auto_reset=False,
        ...                  tensordict=env.reset(TensorDict(z=torch.randn(8, 4), batch_size=[8])))
        >>> td["next", "reward"].shape
        torch.Size([8, 15, 1])
    """

    def __init__(self, world_model: MultiLevelDVBF, reward_model: TensorDictModule, *,
                 latent_key: NestedKey = "z",
                 default_interaction_type: ExplorationType = ExplorationType.RANDOM,
                 batch_size=(), device="cpu"):
        transition = world_model.transition_module(
            latent_key, default_interaction_type=default_interaction_type)
        # the reward reads the root latent z_t and the transition writes ("next", z): either
        # order gives r(z_t, u_t); reward first keeps the state_dict keys of earlier versions
        super().__init__(TensorDictSequential(reward_head(reward_model), transition),
                         device=device, batch_size=torch.Size(batch_size),
                         allow_done_after_reset=True)
        self.latent_key = latent_key
        self.d_z, self.d_u = world_model.config.d_z, world_model.config.action_dim
        self._set_specs(self.batch_size)

    @property
    def transition(self) -> TensorDictModule:
        """The world model's transition face (:meth:`MultiLevelDVBF.transition_module`)."""
        return self.world_model.module[1]

    @property
    def transition_mean(self) -> bool:
        """Step with the transition's mean whatever the exploration type (the policy still
        follows it: a sampled actor on noiseless imagined dynamics); default ``False``."""
        return self.transition.module.mean_only

    @transition_mean.setter
    def transition_mean(self, value: bool) -> None:
        self.transition.module.mean_only = bool(value)

    @property
    def support(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(low, high)`` per latent dimension: each imagined next latent is clamped into that
        box (None, the default: unbounded)."""
        return self.transition.module.support

    @support.setter
    def support(self, box: tuple[torch.Tensor, torch.Tensor] | None) -> None:
        self.transition.module.support = box

    @property
    def reward(self) -> TensorDictModule:
        """The reward model as a :func:`~mbac_dssm.modules.agent.reward_head`."""
        return self.world_model.module[0]

    def _set_specs(self, shape: torch.Size) -> None:
        """Specs for a batch of ``shape`` starts (installed as ``set_specs_from_env`` does)."""
        shape, device = torch.Size(shape), self.device
        latent = Composite({self.latent_key: Unbounded(shape=(*shape, self.d_z))}, shape=shape)
        reward_key = _strip_next(self.reward.out_keys[0])
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool)
        output_spec = Composite(
            full_observation_spec=latent,
            full_reward_spec=Composite({reward_key: Unbounded(shape=(*shape, 1))}, shape=shape),
            full_done_spec=Composite({k: flag.clone() for k in DONE_KEYS}, shape=shape),
            shape=shape)
        input_spec = Composite(
            full_state_spec=latent.clone(),
            full_action_spec=Composite(action=Bounded(-1.0, 1.0, shape=(*shape, self.d_u)),
                                       shape=shape),
            shape=shape)
        self.__dict__["_batch_size"] = shape
        self.__dict__["_output_spec"] = output_spec.to(device)
        self.__dict__["_input_spec"] = input_spec.to(device)
        self.empty_cache()

    def reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """As :meth:`EnvBase.reset`; a TensorDict of another batch size than a batched env's
        re-batches the env (its specs follow) to that size."""
        if (tensordict is not None and self.batch_size
                and tensordict.batch_size != self.batch_size):
            self._set_specs(tensordict.batch_size)
        return super().reset(tensordict, **kwargs)

    def any_done(self, tensordict) -> bool:
        return False

    def maybe_reset(self, tensordict):
        return tensordict

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or self.latent_key not in tensordict.keys(True):
            shape = tensordict.batch_size if tensordict is not None else self.batch_size
            z = torch.randn(*shape, self.d_z, device=self.device)
            tensordict = TensorDict({self.latent_key: z}, batch_size=shape, device=self.device)
        out = tensordict.select(self.latent_key).clone()
        return out.update(_flags(out.batch_size, out.device))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.world_model(tensordict.copy())
        keys = [self.latent_key, *self.reward_keys]
        return out.get("next").select(*keys).update(_flags(out.batch_size, out.device))

    # -- the training path ----------------------------------------------------------------------
    def fast_rollout(self, max_steps: int, policy: TensorDictModuleBase,
                     tensordict: TensorDictBase) -> TensorDictBase:
        """``rollout(max_steps, policy, auto_reset=False, tensordict=reset(tensordict))`` with
        the same numbers and layout, rolled as tensors in one loop.

        The transition, the policy's networks and its distribution run on tensors (no env
        step, no TensorDict per step); the reward ``r(z_t, u_t)`` reads no recurrence, so it
        runs once on the stacked ``[N, H]`` trajectory. A policy that is not a chain of plain
        ``TensorDictModule`` links ending in a probabilistic module (TorchRL's
        ``ProbabilisticActor`` is one), or a reward model that reads other keys than the
        latent and the action, falls back to :meth:`rollout`.
        """
        act = _as_tensor_policy(policy, self.latent_key)
        if act is None or not set(self.reward.in_keys) <= {self.latent_key, "action"}:
            return self.rollout(max_steps, policy, auto_reset=False,
                                tensordict=self.reset(tensordict))
        start = self.reset(tensordict)
        written: list[dict] = []

        def action(z: torch.Tensor) -> torch.Tensor:
            values = act(z)
            written.append(values)
            return values["action"]

        face = self.transition.module
        imagined = face.world_model.imagine(start.get(self.latent_key), action, max_steps,
                                            sample_next=face.samples(), support=face.support)
        step_dim = start.batch_dims
        batch = (*start.batch_size, int(max_steps))
        root = {key: torch.stack([v[key] for v in written], dim=step_dim) for key in written[0]}
        root[self.latent_key] = imagined.z.narrow(step_dim, 0, max_steps)
        inputs = {self.latent_key: root[self.latent_key], "action": imagined.action}
        reward = self.reward.module(*[inputs[k] for k in self.reward.in_keys])
        nxt = {self.latent_key: imagined.z.narrow(step_dim, 1, max_steps)}
        nxt.update(zip([_strip_next(k) for k in self.reward.out_keys],
                       reward if isinstance(reward, tuple) else (reward,)))
        flags = _flags(batch, imagined.z.device)
        traj = TensorDict(root, batch_size=batch, device=start.device).update(flags)
        traj.set("next", TensorDict(nxt, batch_size=batch, device=start.device).update(flags))
        return traj


def torchrl_world_model_env(world_model: MultiLevelDVBF, reward_model: TensorDictModule,
                            batch_size, *, latent_key: NestedKey = "z",
                            obs_key: str = "observation") -> WorldModelEnv:
    """TorchRL's own :class:`~torchrl.envs.model_based.WorldModelEnv` over our parts: a
    :class:`~torchrl.modules.WorldModel` of the filter (encoder), the transition (dynamics) and
    the reward model as a :func:`~mbac_dssm.modules.agent.reward_head`. It steps as
    :class:`LatentImaginationEnv` does, with the same rewards ``r(z_t, u_t)``.

    The specs come from a :class:`LatentImaginationEnv`; the action and reward specs are
    re-expanded here because ``WorldModelEnv`` expands leaf specs by the batch size alone
    (torchrl 0.14: an unbatched ``[1]`` reward spec would become ``[B]``).
    """
    batch_size = torch.Size(batch_size)
    base = LatentImaginationEnv(world_model, reward_model, latent_key=latent_key)
    model = WorldModel(world_model.filter_module(obs_key), base.transition, base.reward)
    env = WorldModelEnv(model, base, batch_size=batch_size, latent_key=latent_key)
    env.action_spec = base.action_spec.expand(*batch_size, *base.action_spec.shape)
    env.reward_spec = base.reward_spec.expand(*batch_size, *base.reward_spec.shape)
    return env


def _strip_next(key: tuple) -> NestedKey:
    return key[1] if len(key) == 2 else key[1:]


def _flags(batch_size, device) -> dict:
    false = torch.zeros(*batch_size, 1, dtype=torch.bool, device=device)
    return {key: false.clone() for key in DONE_KEYS}


def _as_tensor_policy(policy: TensorDictModuleBase, latent_key: NestedKey
                      ) -> Callable[[torch.Tensor], dict] | None:
    """``policy`` as ``z -> {key: tensor}`` (every key it writes), or ``None`` when it is not a
    chain of plain ``TensorDictModule`` and ``ProbabilisticTensorDictModule`` links that read
    only ``latent_key`` and what earlier links wrote."""
    leaves = _leaves(policy)
    if leaves is None:
        return None
    known = {latent_key}
    for leaf in leaves:
        if not set(leaf.in_keys) <= known:
            return None
        known.update(leaf.out_keys)
    if "action" not in known:
        return None

    def act(z: torch.Tensor) -> dict:
        values = {latent_key: z}
        for leaf in leaves:
            if isinstance(leaf, ProbabilisticTensorDictModule):
                values.update(_sample(leaf, values))
            else:
                out = leaf.module(*[values[k] for k in leaf.in_keys])
                values.update(zip(leaf.out_keys, out if isinstance(out, tuple) else (out,)))
        del values[latent_key]
        return values

    return act


def _leaves(module) -> list | None:
    if isinstance(module, TensorDictSequential):
        if module._forward_hooks or getattr(module, "partial_tolerant", False):
            return None
        leaves = []
        for sub in module.module:
            sub_leaves = _leaves(sub)
            if sub_leaves is None:
                return None
            leaves += sub_leaves
        return leaves
    if module._forward_hooks or module._forward_pre_hooks:
        return None
    if isinstance(module, ProbabilisticTensorDictModule):
        mode = exploration_type() or module.default_interaction_type
        plain = (module.num_samples is None and len(module.dist_sample_keys) == 1
                 and type(module) in (ProbabilisticTensorDictModule, SafeProbabilisticModule)
                 and mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC))
        return [module] if plain else None
    if type(module) is TensorDictModule and module._kwargs is None and module.method is None:
        return [module]
    return None


def _sample(leaf: ProbabilisticTensorDictModule, values: dict) -> dict:
    """What ``leaf`` writes, from tensors, as its own ``forward`` would: a reparameterised draw
    under ``RANDOM``, the distribution's ``deterministic_sample`` under ``DETERMINISTIC``."""
    params = {dist_key: values[key] for dist_key, key in zip(leaf.dist_keys, leaf.in_keys)}
    dist = leaf.distribution_class(**params, **leaf.distribution_kwargs)
    (key,) = leaf.dist_sample_keys
    if (exploration_type() or leaf.default_interaction_type) is ExplorationType.RANDOM:
        if leaf.return_log_prob and isinstance(leaf, SafeProbabilisticModule):
            action, log_prob = sample_and_log_prob(dist, reparameterize=dist.has_rsample)
            return {key: action, leaf.log_prob_key: log_prob}
        action = dist.rsample() if dist.has_rsample else dist.sample()
    else:
        action = dist.deterministic_sample
    out = {key: action}
    if leaf.return_log_prob:
        out[leaf.log_prob_key] = dist.log_prob(action)
    return out
