"""One step of Algorithm 2: constrained (REWO, optionally curriculum) world-model training."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from mbac_dssm.objectives.curriculum import BayesianUpdateLoss, set_phase_lr
from mbac_dssm.objectives.elbo import DVBFLoss


class NonFiniteLossError(FloatingPointError):
    """Raised when a training loss is NaN or infinite (the step is not applied)."""


class WorldModelTrainer:
    """Optimise the world model on ``[B, T]`` batches, keeping REWO's (and λ_bu's) bookkeeping.

    Each :meth:`step` is Algorithm 2's loop body: compute the weighted ELBO (and curriculum)
    terms, take an optimiser step on their sum, then update the moving averages, the phase and
    the multipliers. When the initial phase ends, the optimiser's groups return to their base
    learning rate (:func:`~mbac_dssm.objectives.set_phase_lr`).

    Args:
        loss: the :class:`~mbac_dssm.objectives.DVBFLoss` (holds the world model and REWO).
        optimizer: built on :func:`~mbac_dssm.objectives.world_model_param_groups`.
        curriculum: the :class:`~mbac_dssm.objectives.BayesianUpdateLoss` for ``bu``, else None.
        extra_losses: more ``LossModule``s evaluated on the batch after the ELBO (which has
            written the posterior latents into it), e.g. the reward model's; their parameters
            must be in ``optimizer``.
        grad_clip: max global gradient norm (None: no clipping).
    """

    def __init__(self, loss: DVBFLoss, optimizer: torch.optim.Optimizer, *,
                 curriculum: BayesianUpdateLoss | None = None, extra_losses=(),
                 grad_clip: float | None = 100.0):
        self.loss = loss
        self.optimizer = optimizer
        self.curriculum = curriculum
        self.extra_losses = list(extra_losses)
        self.grad_clip = grad_clip
        set_phase_lr(optimizer, initial_phase=loss.rewo.initial_phase)

    @property
    def world_model(self):
        return self.loss.world_model

    def losses(self, batch: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """The objective and the logged terms of one batch (no step taken)."""
        out = self.loss(batch)
        for extra in self.extra_losses:
            out.update(extra(batch))
        if self.curriculum is not None:
            out.update(self.curriculum())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        return total, out

    def step(self, batch: TensorDictBase) -> dict[str, float]:
        total, out = self.losses(batch)
        if not torch.isfinite(total):
            terms = {k: float(v) for k, v in out.items() if v.numel() == 1}
            raise NonFiniteLossError(
                f"world-model loss is {float(total)} at REWO update {int(self.loss.rewo.updates)} "
                f"({terms}); lower the learning rate, raise --grad-clip's strictness or check the "
                f"data for NaNs. The last checkpoint is untouched.")
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        grad_norm = (torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
                     if self.grad_clip else torch.tensor(float("nan")))
        self.optimizer.step()
        switched = self.loss.update_constraints(out)
        if self.curriculum is not None:
            self.curriculum.update_constraints(out, main_phase=not self.loss.rewo.initial_phase)
        if switched:
            set_phase_lr(self.optimizer, initial_phase=False)
        logs = {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}
        logs.update(loss=float(total.detach()), grad_norm=float(grad_norm),
                    rec_ma=float(self.loss.rewo.rec.ma))
        if self.curriculum is not None:
            logs["cur_ma"] = float(self.curriculum.multiplier.ma)
        if not math.isfinite(logs["grad_norm"]):
            logs.pop("grad_norm")
        return logs

    def state_dict(self) -> dict:
        """REWO, optimiser and curriculum state (the world model's weights are saved apart)."""
        state = {"rewo": self.loss.rewo.state_dict(), "optimizer": self.optimizer.state_dict()}
        if self.curriculum is not None:
            state["curriculum"] = self.curriculum.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.loss.rewo.load_state_dict(state["rewo"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.curriculum is not None and "curriculum" in state:
            self.curriculum.load_state_dict(state["curriculum"])
        set_phase_lr(self.optimizer, initial_phase=self.loss.rewo.initial_phase)
