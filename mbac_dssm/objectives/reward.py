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
    :class:`~mbac_dssm.objectives.DVBFLoss`. By default they are detached, so the reward model
    learns on top of the latent space without reshaping it (the ELBO and its constraints alone
    train ψ); with ``latent_grad`` > 0 that share of the loss' gradient flows on into the
    latents (the loss' value and the reward model's own gradient are unchanged), as in PlaNet
    and Dreamer, where the reward head shapes the representation.

    With ``balance=True`` the rewarded steps (``r > 0``) weigh ``rewarded_share`` of the loss and
    the others the rest whenever a batch holds both (½ each by default), like the skewed
    reward-prediction sampling of UNREAL (Jaderberg et al., 2017). DMC's swing-up reward is sparse
    (1 within 8° of upright): in random data ~0.3 % of the decisions earn any, and a plain
    mean-squared error lets the model predict ~0 everywhere. The share ``s`` sets the floor
    the model keeps on unrewarded steps: at a latent where a rewarded step has odds ``ρ`` times
    its odds in the batch, the loss' minimiser is ``s·ρ / (s·ρ + 1 - s)`` times the rewarded
    steps' mean there, so where ``ρ`` is small a smaller share scales the floor by about
    ``s / (1 - s)`` and the order of the predictions stays.

    Args:
        reward_model: ``TensorDictModule`` in ``["z", "action"]`` out ``["reward"]``.
        balance: balance rewarded and unrewarded steps in the loss.
        rewarded_share: with ``balance``, the rewarded steps' share of the loss, in (0, 1).
        latent_grad: the share of the gradient that reaches the latents, in [0, 1] (0: none).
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

    def __init__(self, reward_model: TensorDictModule, *, balance: bool = False,
                 rewarded_share: float = 0.5, latent_grad: float = 0.0):
        super().__init__()
        if not 0.0 <= latent_grad <= 1.0:
            raise ValueError(f"latent_grad must lie in [0, 1], got {latent_grad!r}")
        if not 0.0 < rewarded_share < 1.0:
            raise ValueError(f"rewarded_share must lie in (0, 1), got {rewarded_share!r}")
        self.reward_model = reward_model
        self.balance = balance
        self.rewarded_share = float(rewarded_share)
        self.latent_grad = float(latent_grad)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = tensordict.get(self.tensor_keys.latent)
        z = z.detach() if not self.latent_grad else (  # the same value, a share of the gradient
            z.detach() + self.latent_grad * (z - z.detach()))
        u = tensordict.get(self.tensor_keys.action)
        inputs = TensorDict(z=z, action=u, batch_size=z.shape[:-1])
        pred = self.reward_model(inputs).get("reward")
        target = tensordict.get(self.tensor_keys.reward)
        sq = (pred - target).pow(2)
        positive = target > 0
        if self.balance and positive.any() and not positive.all():
            share = self.rewarded_share
            loss = 0.5 * (share * sq[positive].mean() + (1.0 - share) * sq[~positive].mean())
        else:
            loss = 0.5 * sq.mean()
        return TensorDict({"loss_reward": loss, "reward_mse": sq.mean().detach(),
                           "rewarded_share": positive.float().mean()}, batch_size=[])
