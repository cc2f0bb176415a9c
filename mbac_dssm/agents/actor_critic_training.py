"""One actor-critic step on latent start states (Algorithm 1, lines 7-11)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate

from mbac_dssm.agents.world_model_training import NonFiniteLossError, adam


def imagination_prefixes(loss: LossModule) -> tuple[str, ...]:
    """The state-dict prefixes of the envs ``loss`` imagines through (its submodules that are
    TorchRL envs, e.g. ``imagined_env.``: the world model and reward model it rolls, which are
    not the actor-critic's to save)."""
    return tuple(f"{name}." for name, child in loss.named_children()
                 if isinstance(child, EnvBase))


class ActorCriticTrainer:
    """Optimise the actor and the critic of an imagined actor-critic loss, as
    :class:`~mbac_dssm.agents.world_model_training.WorldModelTrainer` does for the world model.

    Each :meth:`step`: the loss on the start latents (imagination inside), one backward through
    ``loss_actor + loss_value`` (the critic's loss does not reach the actor: its targets are
    detached), gradient clipping per network, one Adam step each, then the Polyak update of the
    target critic. A non-finite loss or gradient stops before any parameter moves.

    Args:
        loss: e.g. :class:`~mbac_dssm.objectives.actor_critic.ImaginedActorCriticLoss`, with
            ``actor_network`` and ``value_network`` (functional, with target parameters).
        lr_actor, lr_critic: Adam learning rates (Table B.3: 1e-4, 3e-4).
        grad_clip: max gradient norm of each network (0: none).
        target_tau: Polyak rate of the target critic.

    Example:
        >>> trainer = ActorCriticTrainer(loss, lr_actor=1e-4, lr_critic=3e-4)  # doctest: +SKIP
        >>> logs = trainer.step(TensorDict(z=posterior_z, batch_size=[256]))
    """

    def __init__(self, loss: LossModule, *, lr_actor: float = 1e-4, lr_critic: float = 3e-4,
                 grad_clip: float = 100.0, target_tau: float = 0.01):
        self.loss = loss
        self.actor_params = list(loss.actor_network.parameters())
        self.critic_params = list(loss.value_network_params.values(True, True))
        self.actor_opt = adam(self.actor_params, lr=lr_actor)
        self.critic_opt = adam(self.critic_params, lr=lr_critic)
        self.grad_clip = float(grad_clip)
        self.target_update = SoftUpdate(loss, tau=target_tau)
        self.updates = 0
        self.imagination = imagination_prefixes(loss)

    def step(self, starts: TensorDictBase) -> dict[str, float]:
        out = self.loss(starts)
        total = out["loss_actor"] + out["loss_value"]
        if not torch.isfinite(total):
            raise NonFiniteLossError(
                f"actor-critic loss is {float(total)} at actor-critic update {self.updates} "
                f"(loss_actor {float(out['loss_actor'])}, loss_value {float(out['loss_value'])}); "
                f"lower --lr-actor / --lr-critic.")
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        total.backward()
        norms = {}
        for name, params in (("actor", self.actor_params), ("critic", self.critic_params)):
            norm = (torch.nn.utils.clip_grad_norm_(params, self.grad_clip) if self.grad_clip
                    else torch.linalg.vector_norm(torch.stack([
                        p.grad.norm() for p in params if p.grad is not None])))
            if not torch.isfinite(norm):
                raise NonFiniteLossError(
                    f"the {name}'s gradient is not finite at actor-critic update {self.updates}; "
                    f"lower --lr-{name}.")
            norms[f"grad_norm_{name}"] = float(norm)
        self.actor_opt.step()
        self.critic_opt.step()
        self.target_update.step()
        self.updates += 1
        logs = {k: float(v.detach()) for k, v in out.items()}
        logs.update(norms)
        return logs

    def state_dict(self) -> dict:
        """The loss's own state (critic, target critic, return range), both optimisers and the
        update count. Not the world model and reward model the loss imagines through: they are
        saved with their owners, and a copy of them here (e.g. a worker process's, see
        :mod:`~mbac_dssm.agents.actor_critic_worker`) must never overwrite theirs."""
        return {"loss": {k: v for k, v in self.loss.state_dict().items()
                         if not k.startswith(self.imagination)},
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict`'s output (a checkpoint's copy of the imagination's models,
        as older versions saved it, is ignored: the world model's own entry loads them)."""
        own = {k: v for k, v in state["loss"].items() if not k.startswith(self.imagination)}
        missing, unexpected = self.loss.load_state_dict(own, strict=False)
        wrong = [k for k in missing if not k.startswith(self.imagination)] + list(unexpected)
        if wrong:
            raise RuntimeError(f"actor-critic trainer state does not match the loss: {wrong}")
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])
