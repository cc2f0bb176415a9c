"""Actor-critic in imagined latent rollouts (thesis §2.4.4, Algorithm 1 lines 7-11)."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule, ValueEstimators


@contextlib.contextmanager
def held_out(module: torch.nn.Module):
    """``module``'s parameters out of the graph for the block, each flag restored as it was.

    TorchRL's ``hold_out_net`` reads the first parameter's ``requires_grad`` and afterwards sets
    every parameter's to True: a frozen part behind a trainable one (a transition frozen with
    ``--freeze transition`` behind the reward model) would come back trainable.
    """
    params = list(module.parameters())
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)


class ImaginedActorCriticLoss(LossModule):
    """Actor and critic losses on H-step rollouts imagined from posterior latents.

    From the latents ``z`` of replayed sequences (detached), the actor acts for ``horizon`` steps
    inside ``imagined_env`` (the learnt transition and reward; their parameters are held out, so
    only the actor and critic learn here). λ-returns come from TorchRL's TD(λ) estimator,
    bootstrapped with the *target* critic. The actor maximises the discounted λ-returns by
    back-propagating through the learnt dynamics; the critic regresses on them.

    Returns ``loss_actor``, ``loss_value`` and detached ``imagined_reward`` (mean per step),
    ``lambda_return``, ``state_value``, ``entropy``, ``action_scale`` and ``action_loc`` (the mean
    ``|loc|`` before the tanh: above ~3 the policy saturates and its gradient vanishes).

    With ``fast_imagination`` (default) and an env that offers ``fast_rollout`` (as
    :class:`~mbac_dssm.agents.imagined_env.LatentImaginationEnv` does), the H steps are rolled
    as tensors in one loop instead of ``env.rollout``: the same trajectory, the same numbers,
    less per-step overhead. Other envs are rolled out with ``env.rollout``.

    Args:
        actor: TorchRL probabilistic actor reading the latent (sampled with
            ``ExplorationType.RANDOM``).
        critic: ``ValueOperator`` reading the latent, writing ``"state_value"``. A target copy
            is created (``target_value_network_params``); update it with
            :class:`torchrl.objectives.SoftUpdate`.
        imagined_env: e.g. :class:`~mbac_dssm.agents.imagined_env.LatentImaginationEnv`.
        horizon: imagination steps H.
        gamma, lmbda: discount and λ of the returns.
        entropy_coef: η of the actor's entropy bonus ``-η E[log π(u | z)]`` (as DreamerV2/V3);
            it keeps the policy exploring while the (sparse) reward gives no gradient. Needs an
            actor that writes ``action_log_prob``.
        fast_imagination: roll imagination as tensors when the env offers ``fast_rollout``.
        return_norm: divide the actor's λ-returns by ``max(1, S)``, S an exponential moving
            average (``return_norm_decay``) of their 5th-to-95th percentile range (DreamerV3);
            off: the thesis' plain objective. ``S`` is logged as ``return_range``.
        actor_objective: ``"dynamics"`` (the thesis, Dreamer): the actor maximises the
            λ-returns by back-propagating through the learnt transition and reward;
            ``"advantage"`` (§2.4.4's score-function form, as DreamerV3): the imagination is
            rolled without gradients and the actor follows ``log π(u_t | z_t) · (R^λ_t −
            V(z_t))`` with the λ-returns and values held fixed, so no gradient passes through
            the transition. Through an unstable equilibrium (the pendulum held upright) the
            back-propagated gradient of H steps grows with the transition's Jacobian; the
            advantage form's does not.
        value_range: ``(low, high)`` of the values that can exist (e.g. ``(0, r_max / (1 − γ))``
            for rewards in ``[0, r_max]``): the target critic's bootstrap is clamped into it, so
            the λ-returns (and the critic's targets) stay inside; None: unclamped (the thesis).
        support_margin: > 0: each imagined latent is clamped into the box of the start latents
            widened by this share of its span per dimension (the env's ``support``), so that a
            transition that diverges away from its data (the cart-pole's wide one at the end of
            its warm-up: latents of 10¹² within 30 steps) cannot take the values and gradients
            with it; 0: unbounded (the thesis).

    Example:
        >>> from mbac_dssm.agents.imagined_env import LatentImaginationEnv
        >>> from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
        >>> from mbac_dssm.modules.agent import make_actor, make_critic, make_reward_module
        >>> wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_z=4))
        >>> env = LatentImaginationEnv(wm, make_reward_module(4, 1))
        >>> loss = ImaginedActorCriticLoss(make_actor(4, env.action_spec), make_critic(4), env,
        ...                                horizon=15)
        >>> out = loss(TensorDict(z=torch.randn(8, 4), batch_size=[8]))
        >>> (out["loss_actor"] + out["loss_value"]).backward()
        >>> loss.set_keys(state=("posterior", "z"))  # read the starts where DVBFLoss writes them
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the input and of the imagined trajectories.

        Attributes:
            state: the latent start states in the input TensorDict (any batch shape).
            latent: the latent inside imagination (the env's ``latent_key``, what the actor and
                the critic read); the start states are written there.
            reward: the imagined reward (under ``"next"``).
            value: the critic's output.
            log_prob: the actor's log-probability of its sampled action.
            action_scale: the actor's scale, reported as ``action_scale``.
            action_loc: the actor's location before squashing, reported as mean ``|loc|``.
            action: the imagined action (its log-probability in the advantage form).
            done, terminated: flags of the imagined steps (never set).
        """

        state: NestedKey = "z"
        latent: NestedKey = "z"
        reward: NestedKey = "reward"
        log_prob: NestedKey = "action_log_prob"
        action_scale: NestedKey = "scale"
        action_loc: NestedKey = "loc"
        action: NestedKey = "action"
        value: NestedKey = "state_value"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TDLambda
    actor_network: TensorDictModule
    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, actor: TensorDictModule, critic: TensorDictModule, imagined_env: EnvBase,
                 *, horizon: int = 15, gamma: float = 0.99, lmbda: float = 0.95,
                 entropy_coef: float = 0.0, fast_imagination: bool = True,
                 return_norm: bool = False, return_norm_decay: float = 0.99,
                 value_range: tuple[float, float] | None = None,
                 actor_objective: str = "dynamics", support_margin: float = 0.0):
        super().__init__()
        if actor_objective not in ACTOR_OBJECTIVES:
            raise ValueError(f"actor_objective must be one of {ACTOR_OBJECTIVES}, got "
                             f"{actor_objective!r}")
        self.actor_objective = actor_objective
        self.support_margin = float(support_margin)
        self.actor_network = actor
        self.convert_to_functional(critic, "value_network", create_target_params=True)
        self.imagined_env = imagined_env
        self.horizon = int(horizon)
        self.gamma, self.lmbda = float(gamma), float(lmbda)
        self.entropy_coef = float(entropy_coef)
        self.fast_imagination = bool(fast_imagination)
        self.return_norm, self.return_norm_decay = bool(return_norm), float(return_norm_decay)
        self.value_range = None if value_range is None else tuple(float(v) for v in value_range)
        self.register_buffer("return_range", torch.tensor(float("nan")))
        self.make_value_estimator(ValueEstimators.TDLambda, gamma=self.gamma, lmbda=self.lmbda)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(reward=self.tensor_keys.reward,
                                           value=self.tensor_keys.value,
                                           done=self.tensor_keys.done,
                                           terminated=self.tensor_keys.terminated)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        from torchrl.objectives.value import TDLambdaEstimator

        hyperparams.setdefault("gamma", self.gamma)
        hyperparams.setdefault("lmbda", self.lmbda)
        self._value_estimator = TDLambdaEstimator(value_network=None, vectorized=True,
                                                  differentiable=True, **hyperparams)
        self._forward_value_estimator_keys()
        return self

    def _values(self, states: TensorDictBase, target: bool) -> torch.Tensor:
        params = self.target_value_network_params if target else self.value_network_params
        with params.to_module(self.value_network):
            inputs = states.select(*self.value_network.in_keys).clone(False)
            return self.value_network(inputs).get(self.tensor_keys.value)

    @torch.no_grad()
    def _return_scale(self, lambda_return: torch.Tensor) -> torch.Tensor | float:
        """``max(1, EMA of P95 − P5 of the λ-returns)`` with ``return_norm`` (DreamerV3's
        normalisation: the actor's gradient keeps one scale, and the entropy bonus one weight
        against it, whether the sparse reward has been found yet or not), else 1."""
        if not self.return_norm:
            return 1.0
        spread = _percentile_range(lambda_return)
        if torch.isnan(self.return_range):
            self.return_range.copy_(spread)
        else:
            decay = self.return_norm_decay
            self.return_range.mul_(decay).add_((1 - decay) * spread)
        return self.return_range.clamp(min=1.0)

    def _score(self, traj: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``log π(u_t | z_t)`` of the imagined (fixed) actions, with gradients to the actor's
        parameters only, and the log-probability of a fresh reparameterised sample (the
        entropy estimate, as the dynamics form has it)."""
        states = traj.select(*self.actor_network.in_keys).detach()
        with set_exploration_type(ExplorationType.RANDOM):
            dist = self.actor_network.get_dist(states)
        action = traj.get(self.tensor_keys.action).detach()  # TanhNormal clamps ±1 itself
        log_prob = _event_log_prob(dist, action)
        fresh = dist.rsample()
        return log_prob, _event_log_prob(dist, fresh)

    def imagine(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``[N, H]`` imagined steps from the (flattened, detached) start latents."""
        z = tensordict.get(self.tensor_keys.state).detach()
        start = TensorDict({self.tensor_keys.latent: z.reshape(-1, z.shape[-1])},
                           batch_size=[z[..., 0].numel()])
        env = self.imagined_env
        if self.support_margin:  # the starts' box, widened by the margin's share of its span
            flat = start.get(self.tensor_keys.latent)
            low, high = flat.min(0).values, flat.max(0).values
            pad = self.support_margin * (high - low)
            env.support = (low - pad, high + pad)
        try:
            with held_out(env), set_exploration_type(ExplorationType.RANDOM):
                if self.fast_imagination and hasattr(env, "fast_rollout"):
                    return env.fast_rollout(self.horizon, self.actor_network, start)
                return env.rollout(self.horizon, policy=self.actor_network, auto_reset=False,
                                   tensordict=env.reset(start))
        finally:
            if self.support_margin:
                env.support = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        advantage_form = self.actor_objective == "advantage"
        with torch.set_grad_enabled(torch.is_grad_enabled() and not advantage_form):
            traj = self.imagine(tensordict)
        next_value = self._values(traj.get("next"), target=True)  # V_target(z_{t+1})
        if self.value_range is not None:  # a bootstrap outside the possible values is wrong
            next_value = next_value.clamp(*self.value_range)
        lambda_return = self.value_estimator.value_estimate(traj, next_value=next_value)
        discount = torch.full_like(lambda_return, self.gamma)
        discount[:, 0] = 1.0
        discount = discount.cumprod(dim=1)
        value = self._values(traj.detach(), target=False)  # V(z_t) on imagined states
        scale = self._return_scale(lambda_return)
        if advantage_form:
            log_prob, entropy_sample = self._score(traj)
            advantage = ((lambda_return - value) / scale).detach()
            loss_actor = -(discount * log_prob * advantage).mean()
        else:
            loss_actor = -(discount * lambda_return / scale).mean()
            entropy_sample = traj.get(self.tensor_keys.log_prob, None)
        entropy = -entropy_sample.mean() if entropy_sample is not None else _mean_or_nan(None)
        if self.entropy_coef:
            if entropy_sample is None:
                raise KeyError(f"entropy_coef > 0 needs {self.tensor_keys.log_prob!r} from the "
                               f"actor (return_log_prob=True)")
            loss_actor = loss_actor - self.entropy_coef * entropy
        loss_value = 0.5 * (discount * (value - lambda_return.detach()).pow(2)).mean()
        return TensorDict({
            "loss_actor": loss_actor, "loss_value": loss_value,
            "imagined_reward": traj.get(("next", self.tensor_keys.reward)).mean().detach(),
            "lambda_return": lambda_return.mean().detach(),
            "state_value": value.mean().detach(),
            "entropy": entropy.detach(),
            "return_range": self.return_range.clone(),
            "action_scale": _mean_or_nan(traj.get(self.tensor_keys.action_scale, None)),
            "action_loc": _mean_or_nan(_abs_or_none(traj.get(self.tensor_keys.action_loc, None))),
        }, batch_size=[])


ACTOR_OBJECTIVES = ("dynamics", "advantage")
"""what the actor's gradient is (see :class:`ImaginedActorCriticLoss`)"""


def _event_log_prob(dist, action: torch.Tensor) -> torch.Tensor:
    """``dist.log_prob(action)`` shaped like the λ-returns (``[..., 1]``)."""
    lp = dist.log_prob(action)
    return lp.unsqueeze(-1) if lp.dim() == action.dim() - 1 else lp


def _percentile_range(x: torch.Tensor) -> torch.Tensor:
    """``P95 − P5`` of ``x``'s entries (DreamerV3's return scale)."""
    q = torch.quantile(x.detach().flatten().float(), torch.tensor([0.05, 0.95], device=x.device))
    return q[1] - q[0]


def _abs_or_none(x: torch.Tensor | None) -> torch.Tensor | None:
    return None if x is None else x.abs()


def _mean_or_nan(x: torch.Tensor | None) -> torch.Tensor:
    return x.mean().detach() if x is not None else torch.tensor(float("nan"))
