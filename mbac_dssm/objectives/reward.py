"""The reward model's regression loss on posterior latents (trained with the world model)."""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule


class RewardModelLoss(LossModule):
    """``loss_reward = ½ E[(r(z_t, u_t) - r_t)²]`` over a ``[B, T]`` batch.

    The latents are the world model's posterior draws, written into the batch by
    :class:`~mbac_dssm.objectives.DVBFLoss`; they are detached, so the reward model learns on top
    of the latent space without reshaping it (the ELBO and its constraints alone train ψ).

    Args:
        reward_model: ``TensorDictModule`` in ``["z", "action"]`` out ``["reward"]``.
    """

    @dataclass
    class _AcceptedKeys:
        """Attributes:
            latent: posterior latents ``[B, T, d_z]``.
            action: ``[B, T, d_u]``.
            reward: the observed reward of each action, ``[B, T, 1]``.
        """

        latent: NestedKey = ("posterior", "z")
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, reward_model: TensorDictModule):
        super().__init__()
        self.reward_model = reward_model

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = tensordict.get(self.tensor_keys.latent).detach()
        u = tensordict.get(self.tensor_keys.action)
        inputs = TensorDict(z=z, action=u, batch_size=z.shape[:-1])
        pred = self.reward_model(inputs).get("reward")
        err = pred - tensordict.get(self.tensor_keys.reward)
        return TensorDict({"loss_reward": 0.5 * err.pow(2).mean(),
                           "reward_mse": err.pow(2).mean().detach()}, batch_size=[])
