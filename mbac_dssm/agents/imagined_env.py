"""Imagination: the world model's latent transition and a reward model as a TorchRL env."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from mbac_dssm.modules.world_model import MultiLevelDVBF


class _LatentStep(nn.Module):
    """``z' ~ q_trans(z' | z, u)`` (a reparameterised draw, or the mean)."""

    def __init__(self, world_model: MultiLevelDVBF, sample: bool):
        super().__init__()
        self.world_model = world_model
        self.sample = sample

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.world_model.transition_step(z, u, sample_next=self.sample)[0]


class LatentImaginationEnv(ModelBasedEnvBase):
    """Roll the latent dynamics ``z' ~ q_trans(z' | z, u)`` with a learnt reward ``r(z, u)``.

    A TorchRL :class:`~torchrl.envs.ModelBasedEnvBase`, so any TorchRL policy reading ``"z"``
    can ``rollout`` in it. Reset it from posterior latents (``env.reset(TensorDict(z=...))``) or,
    without a TensorDict, from the prior ``N(0, I)``. Imagination never terminates.

    Keys: observation and state ``"z"`` ``[d_z]``; ``"action"`` ``[d_u]`` in ``[-1, 1]``;
    ``"reward"`` ``[1]`` (``r(z_t, u_t)``, the reward of the step that leaves ``z_t``).

    Args:
        world_model: supplies the transition.
        reward_model: ``TensorDictModule`` in ``["z", "action"]`` out ``["reward"]``.
        sample: draw the next latent (default) or follow the transition's mean.
        batch_size: the env's batch size (imagination starts), may be changed by ``reset``.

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
                 sample: bool = True, batch_size=(), device="cpu"):
        # reward first (it reads z_t), then the transition overwrites "z" with z_{t+1}
        dynamics = TensorDictSequential(
            reward_model,
            TensorDictModule(_LatentStep(world_model, sample), in_keys=["z", "action"],
                             out_keys=["z"]))
        super().__init__(dynamics, device=device, batch_size=torch.Size(batch_size),
                         allow_done_after_reset=True)
        c = world_model.config
        self.d_z = c.d_z
        self.observation_spec = Composite(z=Unbounded(shape=(*self.batch_size, c.d_z)),
                                          shape=self.batch_size)
        self.state_spec = self.observation_spec.clone()
        self.action_spec = Bounded(-1.0, 1.0, shape=(*self.batch_size, c.action_dim))
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1))
        flag = Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=self.batch_size)

    def any_done(self, tensordict) -> bool:
        return False

    def maybe_reset(self, tensordict):
        return tensordict

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or "z" not in tensordict.keys():
            shape = tensordict.batch_size if tensordict is not None else self.batch_size
            z = torch.randn(*shape, self.d_z, device=self.device)
            tensordict = TensorDict(z=z, batch_size=shape, device=self.device)
        out = tensordict.select("z").clone()
        false = torch.zeros(*out.batch_size, 1, dtype=torch.bool, device=out.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        false = torch.zeros(*out.batch_size, 1, dtype=torch.bool, device=out.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return out
