"""The multi-level fusion Deep Variational Bayes Filter (thesis §3.2.2, Appendix A.1).

Generative model::

    z_1 ~ N(0, I),  z_{t+1} ~ q_trans(z_{t+1} | z_t, u_t),  y_t ~ p(y_t | z_t),  x_t ~ p(x_t | y_t)

Inference::

    y_t ~ q(y_t | x_t)                                   y-encoder
    z_1 ~ q_init(z_1 | y_{1:k})                          initial network (k = 3)
    z_t ~ q(z_t | .) ∝ q_meas(z_t | y_t) · q_trans(z_t | z_{t-1}, u_{t-1})     t >= 2 (fusion)

Time indices follow TorchRL: ``action[t]`` is the action taken at observation ``x[t]``, so it
drives the transition from ``z[t]`` to ``z[t+1]`` (the thesis' ``u_{t+1}``).

The transferable parameters ψ are the z-encoder, the transition and the initial network
(:data:`PSI_MODULES`); the y-encoder, x-decoder and y-decoder are new for every task, as is the
optional action gain (:attr:`WorldModelConfig.action_gain`) the transition reads its action through.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Iterator, NamedTuple

import torch
from torch import nn

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

from mbac_dssm.modules.distributions import (gaussian_nll, kl_diag_gaussians,
                                             kl_to_standard_normal, product_of_gaussians, sample)
from mbac_dssm.modules.networks import (ConvDecoder, ConvEncoder, GaussianMLP, Transition, mlp,
                                        set_mlp_precision)

PSI_MODULES: tuple[str, ...] = ("z_encoder", "transition", "initial_net")
"""the shared, transferable parts ψ (grey block of Figure 3.1)"""


@dataclasses.dataclass
class WorldModelConfig:
    """Sizes of the multi-level DVBF. Defaults are the thesis' (Tables B.1, B.2)."""

    obs_shape: tuple[int, ...]
    """``(d_x,)`` for vector observations, ``(3, H, W)`` for frames"""
    action_dim: int = 1
    """d_u"""
    d_y: int = 8
    """auxiliary observation y (the interface between task-specific and shared parts)"""
    d_z: int = 4
    """latent state z"""
    k_init: int = 3
    """observations the initial network reads"""
    vector_hidden: tuple[int, ...] = (512, 512)
    """y-encoder and x-decoder widths for vector observations"""
    conv_channels: tuple[int, ...] = (32, 64, 128)
    """y-encoder conv channels for frames (the x-decoder mirrors them)"""
    conv_precision: str = "float32"
    """precision of the frame convolutions: ``"float32"`` or ``"bfloat16"`` (autocast; weights,
    the filter and every loss term stay float32)"""
    mlp_precision: str = "float32"
    """precision of every MLP's matmuls: ``"float32"`` or ``"bfloat16"`` (autocast; weights,
    the filter's Gaussians and every loss term stay float32)"""
    z_hidden: tuple[int, ...] = (256, 256)
    """z-encoder q_meas(z|y) widths"""
    y_dec_hidden: tuple[int, ...] = (256, 256)
    """y-decoder p(y|z) widths"""
    transition_hidden: tuple[int, ...] = (128, 128)
    """transition q_trans(z'|z,u) widths"""
    init_hidden: tuple[int, ...] = (256, 256)
    """initial network q_init(z_1|y_{1:k}) widths"""
    obs_scale: float = 0.1
    """σ_x of the Gaussian likelihood p(x|y) = N(x; decoder(y), σ_x² I)"""
    min_scale: float = 1e-3
    """floor of every predicted standard deviation"""
    action_gain: bool = False
    """the transition reads ``g ⊙ u`` with a learnt per-dimension gain ``g = exp(log g)``
    (initialised to 1), a task-specific parameter outside ψ: a heavier body answers the same
    torque with less acceleration, so a frozen base transition keeps the base's dynamics (and
    latent coordinates) while ``g`` learns how strongly this body responds to the motor"""
    frame_encoder_norm: bool = False
    """a LayerNorm on the frame encoder's mean before its Tanh (SAC-AE's and DrQ's encoder
    head): the pre-activations keep unit scale across y, so the Tanh cannot saturate on every
    frame at once (a saturated encoder gives every frame the same y and nothing reaches z)"""
    filter_scale_floor: float = 0.0
    """σ_f added in quadrature to the transition's scale where the filter takes it as z's prior
    (the fusion and KL_z's prior: ``sqrt(σ_trans² + σ_f²)``), not in imagination: process-noise
    inflation, so that a sharp base transition beside a new, vaguer measurement does not leave
    the filter open loop (docs/method.md)"""

    @property
    def pixels(self) -> bool:
        return len(self.obs_shape) == 3

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldModelConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()
                      if k in fields})


class FilterOutput(NamedTuple):
    """What filtering a ``[B, T]`` batch gives, every field ``[B, T, d]``."""

    y_loc: torch.Tensor
    y_scale: torch.Tensor
    y: torch.Tensor
    z_loc: torch.Tensor
    z_scale: torch.Tensor
    z: torch.Tensor
    prior_loc: torch.Tensor
    """``q_trans(z_t | z_{t-1}, u_{t-1})`` for t >= 2 and N(0, I) at t = 1"""
    prior_scale: torch.Tensor


class Gaussian(NamedTuple):
    """A diagonal Gaussian as its ``(loc, scale)`` tensors."""

    loc: torch.Tensor
    scale: torch.Tensor


class LatentFilterOutput(NamedTuple):
    """The z-level of the filter (:meth:`MultiLevelDVBF.filter_y`), every field ``[B, T, d_z]``."""

    z_loc: torch.Tensor
    z_scale: torch.Tensor
    z: torch.Tensor
    prior_loc: torch.Tensor
    prior_scale: torch.Tensor


class TransitionStep(NamedTuple):
    """One latent step ``z' ~ q_trans(z' | z, u)``."""

    z: torch.Tensor
    """the next latent: a reparameterised draw, or the mean"""
    loc: torch.Tensor
    scale: torch.Tensor


class Imagination(NamedTuple):
    """Latent dynamics rolled under a policy (:meth:`MultiLevelDVBF.imagine`)."""

    z: torch.Tensor
    """``[*B, H + 1, d_z]``: the start latent, then the latent after each action"""
    action: torch.Tensor
    """``[*B, H, d_u]``: ``action[..., t, :]`` taken at ``z[..., t, :]``"""


class Report(NamedTuple):
    """Open-loop predictions beside the truth (:meth:`MultiLevelDVBF.report`), each
    ``[B, H, *obs_shape]`` floats (frames in [0, 1])."""

    truth: torch.Tensor
    prediction: torch.Tensor
    error: torch.Tensor
    """``prediction - truth``"""


class ELBOTerms(NamedTuple):
    """Per-step averages (over batch and time) of the multi-level ELBO's terms, in nats."""

    rec: torch.Tensor
    """``-log p(x_t | ŷ_t)``, ``ŷ_t ~ p(y_t | z_t)``: reconstruction through the latent path"""
    kl_z: torch.Tensor
    """``KL(q(z_t | .) || q_trans(z_t | z_{t-1}, u_{t-1}))``, against N(0, I) at t = 1"""
    kl_y: torch.Tensor
    """``KL(q(y_t | x_t) || p(y_t | z_t))``"""
    rec_meas: torch.Tensor | None = None
    """``-log p(x_t | ŷ_t)`` with ``ŷ_t ~ p(y_t | z_t)``, ``z_t ~ q_meas(z_t | y_t)`` alone (no
    fusion, no transition): only when :meth:`MultiLevelDVBF.elbo` is asked for it"""


class ELBO(NamedTuple):
    """What :meth:`MultiLevelDVBF.elbo` gives: the terms and the posterior draws they used."""

    terms: ELBOTerms
    z: torch.Tensor
    """the posterior draws (or means) ``[B, T, d_z]``"""


class MultiLevelDVBF(nn.Module):
    """The world model: filter, predict, imagine, report -- over plain tensors.

    The surface, by what a reader does with it:

    * **filter** a ``[B, T]`` batch into posteriors (:meth:`filter`; its parts :meth:`encode`
      ``q(y|x)``, :meth:`initial_state` ``q_init``, :meth:`filter_y` the z-level, :meth:`fuse`
      one fusion step);
    * **predict** open loop from a filtered context (:meth:`predict`, the MSE-30 protocol);
    * **imagine** latent futures under a policy (:meth:`imagine`; its parts
      :meth:`transition_step` and :meth:`rollout` for open-loop actions; :meth:`decode`
      back to observations);
    * **report** true frames, open-loop predictions and their error (:meth:`report`);
    * the **loss** terms of the ELBO (:meth:`elbo`, :meth:`elbo_terms`) and the parameter
      groups ψ and task (:meth:`psi_named_parameters`, :meth:`task_named_parameters`);
    * **TorchRL faces** (``TensorDictModule`` wrappers over the same parameters):
      :meth:`filter_module`, :meth:`transition_module` (what
      :class:`~mbac_dssm.agents.imagined_env.LatentImaginationEnv` steps with, and the
      ``dynamics`` of a :class:`torchrl.modules.WorldModel`), :meth:`decoder_module`.

    Every return value with more than one tensor is a ``NamedTuple``.

    Args:
        config: sizes (:class:`WorldModelConfig`).

    Example:
        >>> wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_y=8, d_z=4))
        >>> x, u = torch.randn(5, 20, 2), torch.rand(5, 20, 1) * 2 - 1
        >>> out = wm.filter(x, u)
        >>> out.z.shape
        torch.Size([5, 20, 4])
        >>> wm.predict(x, u).shape  # filter 3 steps, then predict the other 17 open loop
        torch.Size([5, 17, 2])
        >>> wm.imagine(out.z[:, -1], lambda z: torch.tanh(z[..., :1]), horizon=15).z.shape
        torch.Size([5, 16, 4])
    """

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        c = self.config = config
        if c.k_init < 1:
            raise ValueError(f"k_init must be >= 1, got {c.k_init}")
        if not c.filter_scale_floor >= 0:
            raise ValueError(f"filter_scale_floor must be >= 0, got {c.filter_scale_floor}")
        if c.pixels:
            self.y_encoder = ConvEncoder(c.obs_shape[-1], c.d_y, c.conv_channels, c.min_scale,
                                         precision=c.conv_precision,
                                         layer_norm=c.frame_encoder_norm)
            self.x_decoder = ConvDecoder(c.obs_shape[-1], c.d_y, c.conv_channels,
                                         precision=c.conv_precision)
        else:
            (d_x,) = c.obs_shape
            self.y_encoder = GaussianMLP(d_x, c.d_y, c.vector_hidden, tanh_loc=True,
                                         min_scale=c.min_scale)
            self.x_decoder = mlp(c.d_y, d_x, c.vector_hidden)
        self.z_encoder = GaussianMLP(c.d_y, c.d_z, c.z_hidden, min_scale=c.min_scale)
        self.y_decoder = GaussianMLP(c.d_z, c.d_y, c.y_dec_hidden, min_scale=c.min_scale)
        self.transition = Transition(c.d_z, c.action_dim, c.transition_hidden, c.min_scale)
        self.initial_net = GaussianMLP(c.k_init * c.d_y, c.d_z, c.init_hidden,
                                       min_scale=c.min_scale)
        self.log_action_gain = (nn.Parameter(torch.zeros(c.action_dim)) if c.action_gain
                                else None)
        set_mlp_precision(self, c.mlp_precision)

    # -- parameter groups ---------------------------------------------------------------------
    def psi_named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """The transferable parameters ψ, named as in ``state_dict`` (``z_encoder.net.0.weight``…)."""
        for name, p in self.named_parameters():
            if name.split(".", 1)[0] in PSI_MODULES:
                yield name, p

    def task_named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """The task-specific parameters (y-encoder, x-decoder, y-decoder; the action gain where
        the config has one)."""
        for name, p in self.named_parameters():
            if name.split(".", 1)[0] not in PSI_MODULES:
                yield name, p

    def reset_task_parts(self) -> None:
        """Draw the task-specific modules' parameters anew from torch's generator (their
        constructors' initialisation); ψ stays as it is."""
        for name, module in self.named_children():
            if name not in PSI_MODULES:
                for m in module.modules():
                    if hasattr(m, "reset_parameters"):
                        m.reset_parameters()

    # -- observation handling -------------------------------------------------------------------
    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """Observations in the model's dtype: uint8 frames are scaled to [0, 1]."""
        dtype = self.z_encoder.net[0].weight.dtype
        if x.dtype == torch.uint8:
            return x.to(dtype).div_(255.0)
        return x.to(dtype)

    @property
    def obs_event_dims(self) -> int:
        return len(self.config.obs_shape)

    # -- inference ----------------------------------------------------------------------------
    def encode(self, x: torch.Tensor) -> Gaussian:
        """``q(y | x)`` for observations of any batch shape."""
        return Gaussian(*self.y_encoder(self.preprocess(x)))

    def initial_state(self, y: torch.Tensor) -> Gaussian:
        """``q_init(z_1 | y_{1:k})`` from the first k auxiliary observations ``y[:, :k]``."""
        k = self.config.k_init
        if y.shape[-2] < k:
            raise ValueError(f"the initial network needs {k} observations, got {y.shape[-2]}")
        return Gaussian(*self.initial_net(y[..., :k, :].flatten(-2)))

    def filter(self, x: torch.Tensor, action: torch.Tensor, *,
               sample_latents: bool | float = True) -> FilterOutput:
        """Posterior over y and z for every step of a ``[B, T]`` batch (fusion DVBF filter).

        Args:
            x: observations ``[B, T, *obs_shape]`` (uint8 frames or floats).
            action: ``[B, T, d_u]``, ``action[:, t]`` taken at ``x[:, t]``.
            sample_latents: draw y and z by reparameterisation (training) or take the means
                (evaluation, deterministic); a number in (0, 1) draws with that share of each
                standard deviation (REWO's switch from means to draws, eased).
        """
        y_loc, y_scale = self.encode(x)
        noise = float(sample_latents)
        y = sample(y_loc, y_scale, noise) if noise else y_loc
        z_loc, z_scale, z, prior_loc, prior_scale = self.filter_y(y, action,
                                                                  sample_latents=sample_latents)
        return FilterOutput(y_loc, y_scale, y, z_loc, z_scale, z, prior_loc, prior_scale)

    def filter_y(self, y: torch.Tensor, action: torch.Tensor, *,
                 sample_latents: bool | float = True) -> LatentFilterOutput:
        """The z-level of :meth:`filter` from auxiliary observations ``y`` ``[B, T, d_y]``."""
        meas_loc, meas_scale = self.z_encoder(y)  # q_meas for all steps at once
        z_loc, z_scale = self.initial_state(y)
        noise = float(sample_latents)
        z = sample(z_loc, z_scale, noise) if noise else z_loc
        locs, scales, zs = [z_loc], [z_scale], [z]
        prior_locs, prior_scales = [torch.zeros_like(z_loc)], [torch.ones_like(z_scale)]
        for t in range(1, y.shape[1]):
            p_loc, p_scale = self.filter_prior(z, action[:, t - 1])
            z_loc, z_scale = product_of_gaussians(meas_loc[:, t], meas_scale[:, t], p_loc, p_scale)
            z = sample(z_loc, z_scale, noise) if noise else z_loc
            locs.append(z_loc), scales.append(z_scale), zs.append(z)
            prior_locs.append(p_loc), prior_scales.append(p_scale)
        stack = lambda seq: torch.stack(seq, dim=1)  # noqa: E731
        return LatentFilterOutput(stack(locs), stack(scales), stack(zs), stack(prior_locs),
                                  stack(prior_scales))

    def fuse(self, y: torch.Tensor, z_prev: torch.Tensor, action_prev: torch.Tensor
             ) -> Gaussian:
        """One fusion step ``q(z_t) ∝ q_meas(z_t | y_t) · q_trans(z_t | z_{t-1}, u_{t-1})``, the
        transition as :meth:`filter_prior` gives it."""
        p_loc, p_scale = self.filter_prior(z_prev, action_prev)
        m_loc, m_scale = self.z_encoder(y)
        return Gaussian(*product_of_gaussians(m_loc, m_scale, p_loc, p_scale))

    # -- generation ---------------------------------------------------------------------------
    def action_gain(self) -> torch.Tensor | None:
        """``g`` of :attr:`WorldModelConfig.action_gain` ``[d_u]``, or ``None`` without one."""
        return None if self.log_action_gain is None else self.log_action_gain.exp()

    def latent_transition(self, z: torch.Tensor, action: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of ``q_trans(z' | z, u)``, the action scaled by the gain if any."""
        gain = self.action_gain()
        return self.transition(z, action if gain is None else action * gain)

    def filter_prior(self, z: torch.Tensor, action: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of z's prior where the filter fuses it with the measurement: the
        transition's, its scale widened by :attr:`WorldModelConfig.filter_scale_floor`."""
        loc, scale = self.latent_transition(z, action)
        floor = self.config.filter_scale_floor
        return (loc, scale) if floor == 0 else (loc, torch.sqrt(scale.square() + floor ** 2))

    def decode(self, z: torch.Tensor, *, sample_y: bool = False) -> torch.Tensor:
        """The mean of ``p(x | y)`` with ``y`` the mean of (or a draw from) ``p(y | z)``."""
        y_loc, y_scale = self.y_decoder(z)
        return self.x_decoder(sample(y_loc, y_scale) if sample_y else y_loc)

    def transition_step(self, z: torch.Tensor, action: torch.Tensor, *, sample_next: bool = True
                        ) -> TransitionStep:
        """One latent step ``z' ~ q_trans(z' | z, u)`` (Eq. 2.11): a draw, or the mean."""
        loc, scale = self.latent_transition(z, action)
        if not sample_next:
            return TransitionStep(loc, loc, scale)
        return TransitionStep(sample(loc, scale), loc, scale)

    def imagine(self, z: torch.Tensor, policy: Callable[[torch.Tensor], torch.Tensor],
                horizon: int, *, sample_next: bool = True,
                support: tuple[torch.Tensor, torch.Tensor] | None = None) -> Imagination:
        """Latent futures under a closed-loop policy: ``u_t = policy(z_t)``, ``z_{t+1} ~
        q_trans(z_{t+1} | z_t, u_t)`` for ``t < horizon`` (thesis §2.4.4, the imagined
        rollouts of Algorithm 1).

        Args:
            z: start latents ``[*B, d_z]`` (e.g. posterior draws).
            policy: maps latents ``[*B, d_z]`` to actions ``[*B, d_u]``.
            horizon: steps H.
            sample_next: draw each next latent (reparameterised) or follow the mean.
            support: ``(low, high)`` per latent dimension: each next latent is clamped into
                that box (None: unbounded).

        Returns:
            :class:`Imagination` with ``z`` ``[*B, H + 1, d_z]`` and ``action`` ``[*B, H, d_u]``.
        """
        zs, actions = [z], []
        for _ in range(int(horizon)):
            u = policy(z)
            z = self.transition_step(z, u, sample_next=sample_next).z
            if support is not None:
                z = torch.maximum(torch.minimum(z, support[1]), support[0])
            zs.append(z), actions.append(u)
        time = z.dim() - 1
        return Imagination(torch.stack(zs, dim=time), torch.stack(actions, dim=time))

    def rollout(self, z: torch.Tensor, actions: torch.Tensor, *, sample_next: bool = False
                ) -> torch.Tensor:
        """Latents ``[B, H, d_z]`` after applying ``actions[:, 0..H-1]`` from ``z`` (open loop)."""
        out = []
        for t in range(actions.shape[1]):
            z = self.transition_step(z, actions[:, t], sample_next=sample_next).z
            out.append(z)
        return torch.stack(out, dim=1)

    def predict(self, x: torch.Tensor, action: torch.Tensor, context: int | None = None
                ) -> torch.Tensor:
        """Open-loop prediction (the MSE-30 protocol of §4.2.2).

        Filters the first ``context`` observations (means, no sampling), then rolls the
        transition's mean forward with the true actions and decodes the means.

        Args:
            x: ``[B, T', *obs_shape]``; only ``x[:, :context]`` is read.
            action: ``[B, context + H, d_u]`` aligned with ``x`` (``action[:, t]`` taken at
                ``x[:, t]``); the last one is not needed.
            context: observations filtered before predicting (default ``k_init``).

        Returns:
            predicted means ``[B, H, *obs_shape]`` of ``x[:, context:context + H]``.
        """
        context = self.config.k_init if context is None else int(context)
        horizon = action.shape[1] - context
        if horizon < 1:
            raise ValueError(f"need more than {context} actions to predict, got {action.shape[1]}")
        out = self.filter(x[:, :context], action[:, :context], sample_latents=False)
        z = self.rollout(out.z_loc[:, -1], action[:, context - 1:context - 1 + horizon])
        return self.decode(z)

    @torch.no_grad()
    def report(self, x: torch.Tensor, action: torch.Tensor, context: int | None = None
               ) -> Report:
        """True observations, open-loop predictions (:meth:`predict`) and their error, side
        by side, as DreamerV3's ``report``. Arguments as :meth:`predict`; ``x`` must hold the
        ``context + H`` observations that are predicted."""
        context = self.config.k_init if context is None else int(context)
        prediction = self.predict(x, action, context)
        horizon = prediction.shape[1]
        if x.shape[1] < context + horizon:
            raise ValueError(f"report needs {context + horizon} observations, got {x.shape[1]}")
        truth = self.preprocess(x[:, context:context + horizon])
        return Report(truth, prediction, prediction - truth)

    # -- the loss terms -----------------------------------------------------------------------
    def elbo(self, x: torch.Tensor, action: torch.Tensor, *,
             sample_latents: bool | float = True, measurement_rec: bool = False,
             measurement_draws: bool = False) -> ELBO:
        """The multi-level ELBO's terms (Appendix A.1) for a ``[B, T]`` batch, per step, and the
        posterior latents they were computed on.

        Reconstruction goes through the whole latent path ``x → y → z → ŷ → x̂`` with
        ``ŷ ~ p(y | z)``, so that it trains ψ too (the initial phase of REWO relies on it). With
        ``p(y | z)`` also serving as the auxiliary reverse model of ``q(y | x)``, ``-(rec + kl_z +
        kl_y)`` is a lower bound of ``log p(x_{1:T} | u_{1:T}) / T`` (docs/method.md).
        ``sample_latents=False`` replaces every draw by its mean (a deterministic surrogate), a
        number in (0, 1) scales every draw's standard deviation by it (the KLs are unchanged).
        ``measurement_rec=True`` also reconstructs through the measurement alone, ``x → y →
        z ~ q_meas(z | y) → ŷ → x̂`` (:attr:`ELBOTerms.rec_meas`; not part of the bound), with
        ``measurement_draws=True`` through a draw of q_meas even where ``sample_latents`` takes
        the means: q_meas's standard deviations then learn from that reconstruction how sharply
        the observations fix each dimension of z.
        """
        target = self.preprocess(x)  # once: filter's own preprocess is then a no-op
        out = self.filter(target, action, sample_latents=sample_latents)
        y_hat_loc, y_hat_scale = self.y_decoder(out.z)
        noise = float(sample_latents)
        y_hat = sample(y_hat_loc, y_hat_scale, noise) if noise else y_hat_loc
        x_loc = self.x_decoder(y_hat)
        rec = gaussian_nll(target, x_loc, self.config.obs_scale, self.obs_event_dims)
        rec_meas = (self._measurement_rec(target, out.y, sample_latents, measurement_draws)
                    if measurement_rec else None)
        kl_y = kl_diag_gaussians(out.y_loc, out.y_scale, y_hat_loc, y_hat_scale)
        kl_z = torch.cat([kl_to_standard_normal(out.z_loc[:, :1], out.z_scale[:, :1]),
                          kl_diag_gaussians(out.z_loc[:, 1:], out.z_scale[:, 1:],
                                            out.prior_loc[:, 1:], out.prior_scale[:, 1:])], dim=1)
        return ELBO(ELBOTerms(rec.mean(), kl_z.mean(), kl_y.mean(), rec_meas), out.z)

    def _measurement_rec(self, target: torch.Tensor, y: torch.Tensor, sample_latents: bool,
                         draws: bool = False) -> torch.Tensor:
        """Mean NLL of ``target`` reconstructed through ``q_meas(z | y)`` alone (every step): a
        draw of z (with ``sample_latents`` or ``draws``) or its mean."""
        m_loc, m_scale = self.z_encoder(y)
        z = sample(m_loc, m_scale) if sample_latents or draws else m_loc
        x_loc = self.decode(z, sample_y=sample_latents)
        return gaussian_nll(target, x_loc, self.config.obs_scale, self.obs_event_dims).mean()

    def elbo_terms(self, x: torch.Tensor, action: torch.Tensor, *, sample_latents: bool = True,
                   return_latents: bool = False) -> ELBOTerms | ELBO:
        """The terms of :meth:`elbo` alone. ``return_latents=True`` is kept for old callers:
        it returns the whole :class:`ELBO` ``(terms, z)``; call :meth:`elbo` instead."""
        out = self.elbo(x, action, sample_latents=sample_latents)
        return out if return_latents else out.terms


    # -- TorchRL faces ------------------------------------------------------------------------
    def filter_module(self, obs_key: str = "observation") -> TensorDictModule:
        """The filter as a ``TensorDictModule`` over ``[B, T]`` TensorDicts.

        in_keys: ``obs_key``, ``"action"``. out_keys: ``("posterior", "y_loc")``,
        ``("posterior", "y_scale")``, ``("posterior", "y")``, ``("posterior", "z_loc")``,
        ``("posterior", "z_scale")``, ``("posterior", "z")``, ``("prior", "z_loc")``,
        ``("prior", "z_scale")`` (all ``[B, T, d]``).
        """
        return TensorDictModule(_Face(self, "filter"), in_keys=[obs_key, "action"],
                                out_keys=FILTER_OUT_KEYS)

    def transition_module(self, latent_key: NestedKey = "z", *,
                          default_interaction_type: ExplorationType = ExplorationType.RANDOM
                          ) -> TensorDictModule:
        """One latent step as a ``TensorDictModule`` in TorchRL's ``("next", ...)`` layout: the
        ``dynamics`` of a :class:`torchrl.modules.WorldModel` and the step of
        :class:`~mbac_dssm.agents.imagined_env.LatentImaginationEnv`.

        in_keys: ``latent_key``, ``"action"``. out_keys: ``("next", latent_key)``, and
        ``("next", latent_key + "_loc")``, ``("next", latent_key + "_scale")`` (the Gaussian).
        The next latent follows :func:`~torchrl.envs.utils.exploration_type`: a draw under
        ``RANDOM``, the mean under ``DETERMINISTIC`` / ``MODE`` / ``MEAN``, and
        ``default_interaction_type`` when none is set (TorchRL's convention for probabilistic
        modules).
        """
        out_keys = [("next", *_as_tuple(latent_key)),
                    ("next", *_suffixed(latent_key, "_loc")),
                    ("next", *_suffixed(latent_key, "_scale"))]
        return TensorDictModule(TransitionFace(self, default_interaction_type),
                                in_keys=[latent_key, "action"], out_keys=out_keys)

    def decoder_module(self, obs_key: str = "observation", latent_key: NestedKey = "z"
                       ) -> TensorDictModule:
        """``z`` → the mean observation, as a ``TensorDictModule``: in_keys ``latent_key``;
        out_keys ``("reconstruction", obs_key)`` (floats; frames in [0, 1])."""
        return TensorDictModule(_Face(self, "decode"), in_keys=[latent_key],
                                out_keys=[("reconstruction", obs_key)])


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def _suffixed(key: NestedKey, suffix: str) -> tuple[str, ...]:
    *head, leaf = _as_tuple(key)
    return (*head, leaf + suffix)


FILTER_OUT_KEYS = [("posterior", "y_loc"), ("posterior", "y_scale"), ("posterior", "y"),
                   ("posterior", "z_loc"), ("posterior", "z_scale"), ("posterior", "z"),
                   ("prior", "z_loc"), ("prior", "z_scale")]


class TransitionFace(nn.Module):
    """``forward(z, u)`` = :meth:`MultiLevelDVBF.transition_step`, drawing or not by the
    current exploration type (see :meth:`MultiLevelDVBF.transition_module`)."""

    def __init__(self, world_model: MultiLevelDVBF,
                 default_interaction_type: ExplorationType = ExplorationType.RANDOM):
        super().__init__()
        self.world_model = world_model
        self.default_interaction_type = ExplorationType(default_interaction_type)
        self.mean_only = False
        """always the mean, whatever the exploration type (a sampled policy beside a noiseless
        transition: ``LatentImaginationEnv.transition_mean``)"""
        self.support: tuple[torch.Tensor, torch.Tensor] | None = None
        """``(low, high)``: each next latent is clamped into that box (None: unbounded)"""

    def samples(self) -> bool:
        """Whether a step now draws (``RANDOM``, unless ``mean_only``) or takes the mean."""
        return (not self.mean_only and (exploration_type() or self.default_interaction_type)
                is ExplorationType.RANDOM)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> TransitionStep:
        step = self.world_model.transition_step(z, action, sample_next=self.samples())
        if self.support is None:
            return step
        low, high = self.support
        return step._replace(z=torch.maximum(torch.minimum(step.z, high), low))


class _Face(nn.Module):
    """``forward`` = one method of the world model, so ``TensorDictModule`` can wrap it."""

    def __init__(self, world_model: MultiLevelDVBF, method: str):
        super().__init__()
        self.world_model = world_model
        self.method = method

    def forward(self, *args):
        return getattr(self.world_model, self.method)(*args)
