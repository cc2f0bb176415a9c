"""Algorithm 2 in the package: the world model's config, its assembly, and one training step.

* :class:`WorldModelTrainingConfig`: every value that building and training a world model uses
  (sizes, likelihood, REWO, the curriculum, the optimiser). Both recipes' configs extend it.
* :func:`build_world_model_training`: the one place that builds the DVBF, loads ψ from a base
  checkpoint (with the mismatch check), and assembles REWO, the ELBO, the curriculum constraint
  and the :class:`WorldModelTrainer`.
* :class:`WorldModelTrainer`: Algorithm 2's loop body.
* :func:`transfer_payload_of`: the finish, ψ* and the Fisher F for later transfer.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, ClassVar, Literal, NamedTuple

import torch
from tensordict import TensorDictBase

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.cli import ConfigError, Groups, check_device, check_fields
from mbac_dssm.agents.transfer import (check_transferable, load_psi, load_task_parts,
                                     transfer_payload)
from mbac_dssm.modules.world_model import PSI_MODULES, MultiLevelDVBF, WorldModelConfig
from mbac_dssm.objectives.constraints import REWO
from mbac_dssm.objectives.curriculum import (BayesianUpdateLoss, set_phase_lr,
                                             world_model_fisher, world_model_param_groups)
from mbac_dssm.objectives.elbo import DVBFLoss

EnvName = Literal["pendulum-state", "pendulum-pixels", "pendulum-pixels-heavy", "cartpole-state",
                  "cartpole-pixels"]
Method = Literal["scratch", "pt", "bu"]


LOGGING_FLAGS = ("logging", "where the run logs and what it shows",
                 ("logger", "project", "run_name", "progress"))
"""the logging section every recipe's flags end with (a recipe adds its own logging fields)"""


@dataclasses.dataclass
class WorldModelTrainingConfig:
    """What building and training a multi-level DVBF needs (Algorithm 2). The defaults are the
    pixel pendulum's cpu preset; the recipes' command lines replace them with the chosen
    ``--env`` / ``--preset``'s values (:mod:`mbac_dssm.agents.presets`)."""

    env: EnvName = "pendulum-pixels"
    """task"""
    method: Method = "scratch"
    """scratch (DVBF-REWO), pt (pre-trained ψ) or bu (pre-trained ψ + curriculum constraint)"""
    init_from: str | None = None
    """base checkpoint (sequence-model or MBAC run) whose ψ is loaded (pt, bu)"""
    seed: int = 0
    """seeds torch, data collection, the envs and sampling"""
    preset: Literal["auto", "cpu", "full"] = "auto"
    """the defaults of every other flag: full (thesis tables, for a GPU) or cpu (two cores);
    auto: full on a GPU, cpu otherwise"""
    device: str = "auto"
    """torch device (auto: cuda if available, else cpu)"""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice, the machine's cores)"""
    d_y: int = 8
    """auxiliary observation size d_y"""
    d_z: int = 4
    """latent state size d_z"""
    k_init: int = 3
    """observations read by the initial network"""
    conv_channels: tuple[int, ...] = (16, 32, 64)
    """pixel encoder channels (the decoder mirrors them; Table B.2: 32 64 128)"""
    conv_precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """frame convolutions: float32, bfloat16 (autocast; weights and losses stay float32), or
    auto: bfloat16 on a CPU with native AVX-512 BF16, float32 elsewhere"""
    mlp_precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """the MLPs' matmuls: float32, bfloat16 (autocast; weights, Gaussians and losses stay
    float32), or auto: bfloat16 where the CPU has native AVX-512 BF16 (or on a GPU)"""
    vector_hidden: tuple[int, ...] = (512, 512)
    """y-encoder and x-decoder widths for vector observations (Table B.1)"""
    z_hidden: tuple[int, ...] = (256, 256)
    """z-encoder q_meas(z|y) widths (part of ψ)"""
    y_dec_hidden: tuple[int, ...] = (256, 256)
    """y-decoder p(y|z) widths"""
    transition_hidden: tuple[int, ...] = (128, 128)
    """transition q_trans(z'|z,u) widths (part of ψ)"""
    init_hidden: tuple[int, ...] = (256, 256)
    """initial network q_init(z_1|y_1:k) widths (part of ψ)"""
    obs_scale: float = 0.3989422804014327
    """σ_x of the Gaussian likelihood p(x|y) (frames: 1/sqrt(2π), so the NLL is π·SSE)"""
    zeta_rec: float = 10.0
    """ζ_rec, REWO's threshold on the reconstruction NLL in nats per step"""
    nu_rec: float = 1.0
    """ν_rec, rate of λ_rec's update"""
    lambda_rec_init: float = 100.0
    """λ_rec^init (Table B.1: 10, B.2: 100)"""
    tau1: float = 1.0
    """τ1 of Klushyn's update (relaxation toward 1)"""
    tau2: float = 1.0
    """τ2 of Klushyn's update (growth while violated)"""
    ma_rate: float = 0.99
    """α of the constraints' moving averages"""
    lambda_rec_step: float = 0.1
    """largest change of log λ_rec per update (Klushyn's step, clipped; docs/method.md)"""
    initial_phase_means: bool = False
    """reconstruct through the latents' means during REWO's initial phase, draws in the main
    phase (docs/method.md)"""
    initial_phase_measurement: bool = False
    """during REWO's initial phase, also reconstruct through the measurement q_meas(z | y) alone,
    without the fusion (docs/method.md): the frame encoder's whole gradient when a sharp, frozen
    transition would leave it a few per cent"""
    measurement_draws: bool = False
    """with --initial-phase-measurement, that reconstruction draws z from q_meas(z | y) even
    under --initial-phase-means, so that q_meas learns how sharply the observations fix each
    dimension of z, and the fusion weighs it by that beside a sharp transition (docs/method.md)"""
    frame_encoder_norm: bool = False
    """pixels: a LayerNorm on the frame encoder's mean before its Tanh (SAC-AE, DrQ), so that
    the Tanh cannot saturate on every frame (y the same for all, nothing reaches z: REWO's
    initial phase never ends); off: the thesis' head"""
    filter_scale_floor: float = 0.0
    """σ_f added in quadrature to the transition's scale where the filter fuses it with the
    measurement (and in KL_z's prior), not in imagination: beside a sharp, frozen base transition
    a new measurement keeps a share of the fusion (docs/method.md)"""
    initial_phase_kl_z: bool = False
    """during REWO's initial phase, also minimise KL_z (the posterior held to the transition's
    prediction, KL_y still off): beside a base's transition it pins z to the base's coordinates,
    which reconstruction alone leaves free (docs/method.md)"""
    noise_ramp_updates: int = 0
    """with --initial-phase-means, updates after REWO's switch over which the draws' noise rises
    from 0 to their standard deviations (0: at once; docs/method.md)"""
    psi_lr_scale: float = 0.1
    """pt / bu: learning-rate scale of ψ during the initial phase"""
    new_lr_scale: float | None = None
    """pt / bu: learning-rate scale of the new parts (y-encoder, decoders) during the initial
    phase (default: the thesis' λ_bu^init for bu, 1 for pt)"""
    freeze: tuple[str, ...] = ()
    """pt / bu: parts of ψ that stay the base's, never trained (the Bayesian update's λ_bu → ∞
    limit for them), any of z_encoder, transition, initial_net: a frozen transition pins the
    latent coordinates, so a base agent's actor, critic and reward model read the target's z"""
    init_task_parts: bool = False
    """pt / bu: also start the task-specific parts (frame encoder, decoders) from the base's,
    where the base saw the same observations (the heavy pixel pendulum from the pixel one): the
    target's z starts in the base's coordinates, which a fresh frame encoder need not find even
    beside a frozen transition (off: fresh, the thesis)"""
    action_gain: bool = False
    """learn a task-specific gain on the action the transition reads (z' from z and g ⊙ u, g
    initialised to 1, outside ψ and the constraint): with --freeze transition a heavier body
    keeps the base's dynamics and latent coordinates, and g learns the weaker torque"""
    action_gain_fixed: float | None = None
    """with --action-gain, a known gain g kept fixed instead of learnt (the body change the
    user knows: the heavy pendulum's doubled mass and inertia halve the motor's angular
    acceleration, g = 0.5); none: g is learnt"""
    gamma_bu: float = 1.0
    """bu: γ, scale of the curriculum term"""
    zeta_bu: float = 0.3
    """bu: ζ_bu, threshold of the curriculum constraint (B.1: 0.001, B.2: 0.3)"""
    nu_bu: float = 100.0
    """bu: ν_bu, rate of λ_bu's update"""
    lambda_bu_init: float = 4.0
    """bu: λ_bu^init (B.1: 5, B.2: 4); also scales the new parts' initial learning rate"""
    lr_model: float = 3e-4
    """world-model Adam learning rate"""
    grad_clip: float = 100.0
    """max global gradient norm of the world-model step (0: no clipping)"""
    batch_size: int = 16
    """windows per batch B"""
    seq_len: int = 32
    """steps per window T"""
    logger: Literal["csv", "tensorboard", "wandb"] = "csv"
    """TorchRL logger (docs/recipes.md, "Logging")"""
    project: str = ""
    """the sweep the run belongs to: the W&B project (empty: mbac-dssm); for csv / tensorboard a
    folder gathering the sweep's runs as <project>/<run-name>/ (empty: each run's <out>/logs/)"""
    run_name: str | None = None
    """the run's name in the logger (default: the run folder's name)"""
    progress: bool = True
    """show tqdm progress bars"""

    FLAG_GROUPS: ClassVar[Groups] = (
        ("run and budget", "the task, the method, the seed and the machine",
         ("env", "method", "init_from", "seed", "preset", "device", "threads")),
        ("world model", "the multi-level DVBF: sizes, likelihood, batches and optimiser "
         "(Appendix A.1, Tables B.1-B.3)",
         ("d_y", "d_z", "k_init", "conv_channels", "vector_hidden", "z_hidden", "y_dec_hidden",
          "transition_hidden", "init_hidden", "obs_scale", "batch_size", "seq_len", "lr_model",
          "grad_clip", "conv_precision", "mlp_precision", "frame_encoder_norm",
          "filter_scale_floor")),
        ("REWO", "the reconstruction constraint and its initial phase (§2.2.4, Algorithm 2)",
         ("zeta_rec", "nu_rec", "lambda_rec_init", "tau1", "tau2", "ma_rate", "lambda_rec_step",
          "initial_phase_means", "initial_phase_measurement", "measurement_draws",
          "initial_phase_kl_z", "noise_ramp_updates")),
        ("transfer and curriculum", "what pt / bu take from the base, and the Bayesian update "
         "that holds ψ near it (§3.2.1)",
         ("psi_lr_scale", "new_lr_scale", "freeze", "init_task_parts", "action_gain",
          "action_gain_fixed", "gamma_bu", "zeta_bu", "nu_bu", "lambda_bu_init")),
    )
    """the flags' sections in ``--help`` and ``--print-config`` (a recipe's config adds its own
    and ends with :data:`LOGGING_FLAGS`'s)"""

    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("project", "run_name", "freeze",
                                                "initial_phase_measurement", "new_lr_scale",
                                                "action_gain", "action_gain_fixed",
                                                "init_task_parts", "initial_phase_kl_z",
                                                "lambda_rec_step", "noise_ramp_updates",
                                                "measurement_draws", "filter_scale_floor",
                                                "frame_encoder_norm")
    """fields that configs saved before them lack: a resumed run takes their defaults"""
    REMOVED_FIELDS: ClassVar[dict[str, object]] = {"initial_phase_measurement_every": 1}
    """levers removed since (their measurements are in docs/results.md), with the value the
    code now always runs: a saved config holding it resumes, any other is refused"""

    def ranges(self) -> dict[str, tuple[str, ...]]:
        """The fields that may be 0 (``non_negative``), must be above 0 (``positive``), or lie
        in [0, 1] (``unit``) or (0, 1] (``open_unit``); every other integer is at least 1 and
        every float finite (:func:`~mbac_dssm.cli.check_fields`)."""
        return dict(non_negative=("seed", "grad_clip", "gamma_bu", "nu_bu", "nu_rec",
                                  "noise_ramp_updates", "filter_scale_floor",
                                  "lambda_bu_init", "zeta_bu"),
                    positive=("obs_scale", "lr_model", "tau1", "tau2", "lambda_rec_init",
                              "lambda_rec_step", "psi_lr_scale", "new_lr_scale"),
                    unit=(), open_unit=("ma_rate",))

    def validate(self) -> None:
        """Refuse values that cannot run, naming the flag, before anything is built.

        Raises:
            ConfigError: e.g. ``--seq-len must be at least 1, got 0``.
        """
        check_fields(self, **self.ranges())
        check_device(self.device)
        if self.k_init > self.seq_len:
            raise ConfigError(f"--k-init {self.k_init} is longer than the windows (--seq-len "
                              f"{self.seq_len}): the initial network reads the first k steps")
        if self.method != "scratch" and not self.init_from:
            raise ConfigError(f"--method {self.method} needs --init-from a base checkpoint")
        unknown = [part for part in self.freeze if part not in PSI_MODULES]
        if unknown:
            raise ConfigError(f"--freeze {' '.join(unknown)}: not a part of ψ; choose from "
                              f"{' '.join(PSI_MODULES)}")
        if self.init_task_parts and self.method == "scratch":
            raise ConfigError("--init-task-parts starts from a base's networks: it needs "
                              "--method pt or bu and --init-from")
        if self.freeze and self.method == "scratch":
            raise ConfigError("--freeze keeps parts of the base's ψ: it needs --method pt or bu "
                              "and --init-from")
        if self.action_gain_fixed is not None and not self.action_gain:
            raise ConfigError("--action-gain-fixed sets the gain of --action-gain: give "
                              "--action-gain too")
        if self.action_gain_fixed is not None and not self.action_gain_fixed > 0:
            raise ConfigError(f"--action-gain-fixed must be above 0, got {self.action_gain_fixed}")
        if self.init_from and not Path(self.init_from).is_file():
            raise ConfigError(f"--init-from {self.init_from}: no such checkpoint")
        if self.measurement_draws and not self.initial_phase_measurement:
            raise ConfigError("--measurement-draws draws the measurement's own reconstruction in "
                              "REWO's initial phase: give --initial-phase-measurement too")

    def world_model_config(self, obs_shape: tuple[int, ...], action_dim: int
                           ) -> WorldModelConfig:
        """The DVBF's sizes for observations of ``obs_shape``."""
        return WorldModelConfig(
            obs_shape=tuple(obs_shape), action_dim=action_dim, d_y=self.d_y, d_z=self.d_z,
            k_init=self.k_init, vector_hidden=self.vector_hidden,
            conv_channels=self.conv_channels, conv_precision=self.conv_precision,
            mlp_precision=self.mlp_precision,
            z_hidden=self.z_hidden, y_dec_hidden=self.y_dec_hidden,
            transition_hidden=self.transition_hidden, init_hidden=self.init_hidden,
            obs_scale=self.obs_scale, action_gain=self.action_gain,
            filter_scale_floor=self.filter_scale_floor,
            frame_encoder_norm=self.frame_encoder_norm)


class MissingFisherError(ConfigError):
    """``--method bu`` from a checkpoint that holds no ψ* and F."""


class WorldModelTraining(NamedTuple):
    """What :func:`build_world_model_training` assembles."""

    world_model: MultiLevelDVBF
    loss: DVBFLoss
    """the ELBO with REWO (``loss.rewo``)"""
    curriculum: BayesianUpdateLoss | None
    """the Bayesian-update constraint (``bu`` only)"""
    trainer: "WorldModelTrainer"
    base: dict[str, Any] | None
    """the base checkpoint (pt, bu)"""


def build_world_model_training(cfg: WorldModelTrainingConfig, obs_shape: tuple[int, ...],
                               action_dim: int, obs_key: str, *, extra_losses=(),
                               extra_param_groups=()) -> WorldModelTraining:
    """Build the DVBF, load ψ from ``cfg.init_from`` (pt, bu), and assemble REWO, the ELBO, the
    curriculum constraint (bu) and the trainer over one Adam with the phase learning rates.

    ``extra_losses`` (e.g. the reward model's) are trained in the same step; their parameters
    come in ``extra_param_groups`` (Adam groups; ``base_lr`` keeps them at their rate).
    """
    if cfg.method != "scratch" and not cfg.init_from:
        raise ConfigError(f"--method {cfg.method} needs --init-from a base checkpoint")
    world_model = MultiLevelDVBF(cfg.world_model_config(obs_shape, action_dim)).to(cfg.device)
    base = load_checkpoint(cfg.init_from) if cfg.method != "scratch" else None
    if base is not None:
        check_transferable(WorldModelConfig.from_dict(base["world_model_config"]),
                           world_model.config)
        load_psi(world_model, base["world_model"])
        if cfg.init_task_parts:
            load_task_parts(world_model, base["world_model"])
    rewo = REWO(cfg.zeta_rec, cfg.nu_rec, cfg.lambda_rec_init, tau1=cfg.tau1, tau2=cfg.tau2,
                ma_rate=cfg.ma_rate, max_log_step=cfg.lambda_rec_step).to(cfg.device)
    loss = DVBFLoss(world_model, rewo, initial_phase_means=cfg.initial_phase_means,
                    initial_phase_measurement=cfg.initial_phase_measurement,
                    initial_phase_kl_z=cfg.initial_phase_kl_z,
                    noise_ramp_updates=cfg.noise_ramp_updates,
                    measurement_draws=cfg.measurement_draws)
    loss.set_keys(observation=obs_key)
    curriculum = None
    if cfg.method == "bu":
        if "fisher" not in base:
            raise MissingFisherError(
                f"{cfg.init_from} holds no Fisher information (ψ*, F): it is written when a "
                f"sequence-model or MBAC run finishes; use a finished run's checkpoint")
        curriculum = BayesianUpdateLoss(world_model, base["psi_star"], base["fisher"],
                                        gamma=cfg.gamma_bu, zeta_bu=cfg.zeta_bu, nu_bu=cfg.nu_bu,
                                        lambda_init=cfg.lambda_bu_init, tau1=cfg.tau1,
                                        tau2=cfg.tau2, ma_rate=cfg.ma_rate).to(cfg.device)
    groups = world_model_param_groups(world_model, cfg.lr_model, method=cfg.method,
                                      psi_lr_scale=cfg.psi_lr_scale,
                                      lambda_bu_init=cfg.lambda_bu_init,
                                      new_lr_scale=cfg.new_lr_scale)
    frozen = {name for name, _ in world_model.psi_named_parameters()
              if name.split(".", 1)[0] in cfg.freeze}
    for name, p in world_model.named_parameters():
        if name in frozen:
            p.requires_grad_(False)
    if cfg.action_gain_fixed is not None:
        with torch.no_grad():
            world_model.log_action_gain.fill_(math.log(cfg.action_gain_fixed))
        world_model.log_action_gain.requires_grad_(False)
    for group in groups:
        group["params"] = [p for p in group["params"] if p.requires_grad]
    groups = [g for g in groups if g["params"]]
    optimizer = adam([*groups, *extra_param_groups])
    trainer = WorldModelTrainer(loss, optimizer, curriculum=curriculum, extra_losses=extra_losses,
                                grad_clip=cfg.grad_clip or None)
    return WorldModelTraining(world_model, loss, curriculum, trainer, base)


def adam(params, **kwargs) -> torch.optim.Adam:
    """``torch.optim.Adam`` with its fused kernel (one kernel per step for all tensors; on a CPU,
    torch's default is a loop of ~10 small ops per tensor) where every parameter allows it:
    floating point, on a device with fused kernels. The same update up to rounding."""
    groups = list(params)
    tensors = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
    fused = bool(tensors) and all(
        p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in tensors)
    return torch.optim.Adam(groups, fused=fused or None, **kwargs)


def transfer_payload_of(world_model: MultiLevelDVBF, loader, obs_key: str, batches: int
                        ) -> dict[str, Any]:
    """The end of a base-task run: ψ* and the diagonal Fisher F on ``batches`` of its windows."""
    return transfer_payload(world_model, world_model_fisher(world_model, loader, obs_key,
                                                            batches))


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
                f"({terms}); lower --lr-model, lower --grad-clip or check the data for NaNs.")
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
        gain = self.loss.world_model.action_gain()
        if gain is not None:  # the learnt action gain, one scalar per action dimension
            logs.update({f"action_gain_{i}": float(g) for i, g in enumerate(gain.detach())})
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
