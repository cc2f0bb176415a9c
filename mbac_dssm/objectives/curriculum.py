"""Curriculum learning as a Bayesian update (thesis §3.2.1, Eq. 3.3, Algorithm 2).

After the base task, the shared parameters ψ* and the diagonal empirical Fisher F of the base
task's negative ELBO are stored. On the target task the constraint

    cur(ψ) = γ · Σ_i F_i (ψ_i - ψ*_i)²   ≤ ζ_bu

keeps ψ near ψ* (a second-order stand-in for ``γ KL(p(D_A | ψ) || p(D_A | ψ*))``), with its own
multiplier λ_bu. This module gives the Fisher, the constraint as a ``LossModule``, and the
optimiser parameter groups of the initial phase.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.func import functional_call, grad, vmap
from torchrl.objectives import LossModule

from mbac_dssm.objectives.constraints import ConstraintMultiplier

METHODS: tuple[str, ...] = ("scratch", "pt", "bu")
"""``scratch``: DVBF-REWO; ``pt``: pre-trained ψ; ``bu``: pre-trained ψ with the constraint"""


# -- the Fisher --------------------------------------------------------------------------------
def diagonal_fisher(module: nn.Module, per_sequence_loss: Callable[..., torch.Tensor],
                    batches: Iterable[tuple[torch.Tensor, ...]], param_names: Iterable[str],
                    *, randomness: str = "different") -> dict[str, torch.Tensor]:
    """Diagonal empirical Fisher ``F_i = E_n[(∂ℓ_n / ∂θ_i)²]`` over sequences n.

    Per-sequence gradients come from ``torch.func`` (``vmap`` of ``grad`` over the batch), so a
    batch costs one vectorised backward instead of B.

    Args:
        module: the model whose parameters are differentiated.
        per_sequence_loss: ``f(module, *tensors) -> scalar``, the loss of ONE sequence; called
            with each tensor of a batch without its batch dimension (``x[n]``, ``u[n]``).
        batches: tuples of tensors with a leading batch dimension.
        param_names: the parameters to differentiate (e.g. ψ's names).
        randomness: ``vmap``'s randomness mode: ``"different"`` draws independent latent noise
            per sequence, as a loop over sequences would.

    Returns:
        ``{name: F}`` with each ``F`` shaped like its parameter.
    """
    names = list(param_names)
    params = dict(module.named_parameters())
    missing = [n for n in names if n not in params]
    if missing:
        raise KeyError(f"module has no parameters named {missing}")
    wrapper = _LossOf(module, per_sequence_loss)
    wrt = {f"module.{n}": params[n].detach() for n in names}
    fixed = {f"module.{n}": t.detach() for n, t in [*params.items(), *module.named_buffers()]
             if n not in names}

    def loss_of(wrt_params, *sequence):
        batched = tuple(t.unsqueeze(0) for t in sequence)
        return functional_call(wrapper, {**fixed, **wrt_params}, batched)

    grad_of = grad(loss_of)
    total = {n: torch.zeros_like(p) for n, p in wrt.items()}
    count = 0
    for batch in batches:
        in_dims = (None,) + (0,) * len(batch)
        grads = vmap(grad_of, in_dims=in_dims, randomness=randomness)(wrt, *batch)
        for n in total:
            total[n] += grads[n].pow(2).sum(0)
        count += batch[0].shape[0]
    if count == 0:
        raise ValueError("no data to estimate the Fisher from")
    return {n[len("module."):]: t / count for n, t in total.items()}


class _LossOf(nn.Module):
    """``forward(*args) = loss(module, *args)``, so ``functional_call`` can swap parameters."""

    def __init__(self, module: nn.Module, loss: Callable[..., torch.Tensor]):
        super().__init__()
        self.module = module
        self.loss = loss

    def forward(self, *args):
        return self.loss(self.module, *args)


def negative_elbo(world_model, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``rec + kl_z + kl_y`` (nats per step) of a batch: the loss the Fisher is taken of."""
    terms = world_model.elbo_terms(x, u)
    return terms.rec + terms.kl_z + terms.kl_y


def world_model_fisher(world_model, loader, obs_key: str, batches: int) -> dict[str, torch.Tensor]:
    """Diagonal empirical Fisher of ψ on ``batches`` batches of base-task windows (§3.2.1).

    ``loader.sample()`` gives ``[B, T]`` windows (a :class:`~mbac_dssm.data.SequenceLoader` over
    a dataset split or over the MBAC replay buffer); ``world_model`` is a
    :class:`~mbac_dssm.modules.MultiLevelDVBF` (ψ = its ``psi_named_parameters``).
    """
    def data():
        for _ in range(batches):
            b = loader.sample()
            yield b.get(obs_key), b.get("action")

    was_training = world_model.training
    world_model.eval()
    try:
        return diagonal_fisher(world_model, negative_elbo, data(),
                               [n for n, _ in world_model.psi_named_parameters()])
    finally:
        world_model.train(was_training)


# -- the constraint ----------------------------------------------------------------------------
class BayesianUpdateLoss(LossModule):
    """The curriculum constraint ``cur = γ Σ F (ψ - ψ*)²`` with its multiplier λ_bu.

    Works on any module exposing the named parameters of ``psi_star`` (e.g. ``"z_encoder.net.0.
    weight"`` of a :class:`~mbac_dssm.modules.MultiLevelDVBF`), so other agents can reuse it with
    their own world model. It reads nothing from the input TensorDict.

    Returns ``loss_bu = λ · cur`` with ``λ = λ_bu^init`` during REWO's initial phase (Algorithm 2,
    line 10) and the updated ``λ_bu`` after (line 12), plus detached ``cur`` and ``lambda_bu``.

    Args:
        module: holds the parameters ψ.
        psi_star: ``{name: ψ*}`` from the base task.
        fisher: ``{name: F}`` (same names and shapes).
        gamma: γ (replaces N_A of the Laplace approximation).
        zeta_bu: ζ_bu (Table B.1: 0.001 cart-pole; Table B.2: 0.3 pixel pendulum).
        nu_bu: ν_bu (100 in both tables).
        lambda_init: λ_bu^init (5 cart-pole, 4 pixel pendulum).
        ma_rate, tau1, tau2, max_log_step: see :class:`ConstraintMultiplier`.

    Example:
        >>> net = nn.Linear(2, 2)
        >>> star = {n: p.detach().clone() for n, p in net.named_parameters()}
        >>> F = {n: torch.ones_like(p) for n, p in star.items()}
        >>> bu = BayesianUpdateLoss(net, star, F, zeta_bu=0.1, lambda_init=4.0)
        >>> float(bu(TensorDict())["cur"])
        0.0
    """

    @dataclass
    class _AcceptedKeys:
        """This loss reads no TensorDict keys: its input is the module's parameters."""

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, module: nn.Module, psi_star: Mapping[str, torch.Tensor],
                 fisher: Mapping[str, torch.Tensor], *, gamma: float = 1.0, zeta_bu: float = 0.3,
                 nu_bu: float = 100.0, lambda_init: float = 4.0, ma_rate: float = 0.99,
                 tau1: float = 1.0, tau2: float = 1.0, max_log_step: float = 0.1):
        super().__init__()
        params = dict(module.named_parameters())
        if set(psi_star) != set(fisher):
            raise ValueError("psi_star and fisher must name the same parameters")
        problems = [f"{n}: missing" for n in psi_star if n not in params]
        problems += [f"{n}: shape {tuple(params[n].shape)} vs stored {tuple(psi_star[n].shape)}"
                     for n in psi_star if n in params and params[n].shape != psi_star[n].shape]
        if problems:
            raise ValueError("the module does not expose the stored shared parameters: "
                             + "; ".join(problems))
        self.names = sorted(psi_star)
        self._module = [module]  # not a submodule: its parameters belong to the world model
        for i, n in enumerate(self.names):
            self.register_buffer(f"psi_star_{i}", psi_star[n].detach().clone().float())
            self.register_buffer(f"fisher_{i}", fisher[n].detach().clone().float())
        self.gamma = float(gamma)
        self.multiplier = ConstraintMultiplier(zeta_bu, nu_bu, lambda_init, tau1=tau1,
                                               tau2=tau2, ma_rate=ma_rate,
                                               max_log_step=max_log_step)
        self.register_buffer("main_phase", torch.tensor(False))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def module(self) -> nn.Module:
        return self._module[0]

    def curriculum(self) -> torch.Tensor:
        """``γ Σ_i F_i (ψ_i - ψ*_i)²``."""
        params = dict(self.module.named_parameters())
        total = torch.zeros((), device=self.fisher_0.device)
        for i, n in enumerate(self.names):
            diff = params[n] - getattr(self, f"psi_star_{i}")
            total = total + (getattr(self, f"fisher_{i}") * diff.pow(2)).sum()
        return self.gamma * total

    @property
    def lambda_bu(self) -> float:
        return float(self.multiplier.value.item()) if self.main_phase else self.multiplier.init

    def forward(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        cur = self.curriculum()
        lam = self.lambda_bu
        return TensorDict({"loss_bu": lam * cur, "cur": cur.detach(),
                           "lambda_bu": torch.tensor(lam)}, batch_size=[])

    @torch.no_grad()
    def update_constraints(self, loss_td: TensorDictBase, *, main_phase: bool) -> None:
        """After an optimiser step: fold ``cur`` into its moving average and, in the main phase,
        update λ_bu (Algorithm 2, lines 5 and 14). The first main-phase update starts from
        λ_bu^init."""
        self.multiplier.observe(loss_td.get("cur"))
        if main_phase:
            if not self.main_phase:
                self.main_phase.fill_(True)
                self.multiplier.reset_value()
            self.multiplier.step()


# -- the initial phase's parameter groups -------------------------------------------------------
def initial_lr_scales(method: str, *, psi_lr_scale: float, lambda_bu_init: float,
                      new_lr_scale: float | None = None) -> tuple[float, float]:
    """``(ψ scale, new-parts scale)`` of the learning rate during REWO's initial phase.

    * ``scratch``: ``(1, 1)``;
    * ``pt``: ``(psi_lr_scale, 1)`` -- a smaller learning rate on the pre-trained ψ (§4.2.1);
    * ``bu``: ``(psi_lr_scale, λ_bu^init)`` -- only a small share of the reconstruction gradient
      reaches ψ and the new parts' learning rate is scaled by λ_bu^init (end of §3.2.2, §4.2.1).

    ``new_lr_scale``, when given, replaces the new parts' scale of ``pt`` and ``bu``. After the
    initial phase every group uses the base learning rate.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {list(METHODS)}")
    if method == "scratch":
        return 1.0, 1.0
    if new_lr_scale is not None:
        return float(psi_lr_scale), float(new_lr_scale)
    return float(psi_lr_scale), (float(lambda_bu_init) if method == "bu" else 1.0)


def world_model_param_groups(world_model, lr: float, *, method: str = "scratch",
                             psi_lr_scale: float = 0.1, lambda_bu_init: float = 1.0,
                             new_lr_scale: float | None = None) -> list[dict]:
    """Adam parameter groups ``psi`` and ``task`` with their initial-phase learning rates.

    Each group remembers its ``base_lr`` and ``initial_scale``; :func:`set_phase_lr` switches.
    """
    psi_scale, new_scale = initial_lr_scales(method, psi_lr_scale=psi_lr_scale,
                                             lambda_bu_init=lambda_bu_init,
                                             new_lr_scale=new_lr_scale)
    return [
        {"params": [p for _, p in world_model.psi_named_parameters()], "name": "psi",
         "base_lr": lr, "initial_scale": psi_scale, "lr": lr * psi_scale},
        {"params": [p for _, p in world_model.task_named_parameters()], "name": "task",
         "base_lr": lr, "initial_scale": new_scale, "lr": lr * new_scale},
    ]


def set_phase_lr(optimizer: torch.optim.Optimizer, *, initial_phase: bool) -> None:
    """Learning rates of the initial phase (scaled) or of the main phase (all ``base_lr``)."""
    for group in optimizer.param_groups:
        if "base_lr" in group:
            scale = group.get("initial_scale", 1.0) if initial_phase else 1.0
            group["lr"] = group["base_lr"] * scale
