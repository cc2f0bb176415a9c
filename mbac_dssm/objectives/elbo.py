"""The multi-level DVBF's ELBO as a TorchRL ``LossModule``, weighted by REWO."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from mbac_dssm.modules.world_model import MultiLevelDVBF
from mbac_dssm.objectives.constraints import REWO


class DVBFLoss(LossModule):
    """Negative multi-level ELBO (Appendix A.1) of a ``[B, T]`` batch, weighted by REWO.

    Reads ``observation`` (``"observation"``; set ``"pixels"`` for frames) and ``action`` from the
    input TensorDict. Returns a TensorDict with

    * ``loss_rec`` = ``w_rec · rec``, ``loss_kl_z`` = ``w_kl · kl_z``, ``loss_kl_y`` = ``w_kl · kl_y``
      where ``(w_rec, w_kl)`` is ``(1, 0)`` in REWO's initial phase and ``(λ_rec, 1)`` after
      (``kl_z``'s weight is 1 in the initial phase too with ``initial_phase_kl_z``); their sum is
      the objective to minimise;
    * detached diagnostics: ``rec`` (the reconstruction NLL, nats per step), ``kl_z``, ``kl_y``,
      ``neg_elbo`` (``rec + kl_z + kl_y``), ``lambda_rec``, ``initial_phase``, and, with
      ``initial_phase_measurement`` during the initial phase only, ``rec_meas`` (the
      reconstruction through q_meas alone).

    Call :meth:`update_constraints` with the output after each optimiser step (Algorithm 2,
    lines 4-8 and 13).

    Like TorchRL's ``DreamerModelLoss``, it also writes the sampled posterior latents into the
    *input* TensorDict under ``posterior`` (``("posterior", "z")`` by default, ``[B, T, d_z]``,
    with gradients) so that losses downstream (the reward model, the actor-critic) reuse them.

    Args:
        world_model: the :class:`~mbac_dssm.modules.MultiLevelDVBF`.
        rewo: the REWO controller (its state is part of this loss's ``state_dict``).
        initial_phase_means: in REWO's initial phase, reconstruct through the latents' *means*
            (``sample_latents=False``) instead of draws. With draws, a reconstruction-only
            objective drives every standard deviation to its floor, and the KL terms that the
            main phase switches on start at ~10⁸ nats (measured on pixels); with means the
            scales keep their initial values until the KLs can shape them. Draws again in the
            main phase.
        initial_phase_measurement: in REWO's initial phase, add to the reconstruction the one
            through the measurement alone, ``x → y → q_meas(z | y) → x̂`` (``rec_meas``). When the
            transition is the base's and much sharper than the fresh measurement (a frozen
            transition: σ ≈ 0.013 against the z-encoder's ≈ 0.8), the fusion gives the frame
            encoder ~3 % of the latent and its gradient; this term gives it all of it, while the
            shared y-decoder keeps both paths in one coordinate system. REWO's threshold is still
            read on the fused ``rec``; the main phase drops the term.
        measurement_draws: with ``initial_phase_measurement``, that term reconstructs through a
            draw of q_meas even while ``initial_phase_means`` takes the means elsewhere: q_meas's
            standard deviations then learn how sharply the frames fix each dimension of z,
            which the means leave where they started. Beside a sharp transition the fusion
            weighs the measurement by them; one left at its start (σ ≈ 0.3–0.4 against a
            base's σ_trans ≈ 0.03) gets ~1 % of the posterior, and the filter runs open loop on
            what the frames show (docs/results.md, "Why the pixel cart-pole's latent leaves out
            the pole").
        initial_phase_kl_z: in REWO's initial phase, also minimise ``kl_z`` (weight 1; ``kl_y``
            stays off): the posterior held to the transition's prediction. Reconstruction alone
            is met by fresh decoders in any coordinates of z; beside a base's transition (frozen
            or held by the constraint) ``kl_z`` pins z to the base's coordinates, the ones the
            transition's dynamics define (docs/results.md, "Where the pixel latent space takes
            the base's coordinates"). The main phase weights it as before.
        noise_ramp_updates: with ``initial_phase_means``, the main phase's draws start with no
            noise and reach their standard deviations linearly over this many updates after
            REWO's switch (0: at once). At once, the switch moved a pixel z off a base's
            coordinates within 40 updates (docs/results.md, "Why every pixel stage first falls
            to 0").

    Example:
        >>> from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
        >>> wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,)))
        >>> loss = DVBFLoss(wm, REWO(zeta_rec=-2.0, lambda_init=10.0))
        >>> batch = TensorDict(observation=torch.randn(4, 10, 2), action=torch.rand(4, 10, 1),
        ...                    batch_size=[4, 10])
        >>> out = loss(batch)
        >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
        >>> total.backward(); loss.update_constraints(out)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read from the input TensorDict.

        Attributes:
            observation: the model input, float ``[B, T, d_x]`` or uint8 ``[B, T, 3, H, W]``.
            action: ``[B, T, d_u]``, taken at each observation.
            posterior: where the posterior latents are written (output).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        posterior: NestedKey = ("posterior", "z")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, world_model: MultiLevelDVBF, rewo: REWO, *,
                 initial_phase_means: bool = False, initial_phase_measurement: bool = False,
                 initial_phase_kl_z: bool = False, noise_ramp_updates: int = 0,
                 measurement_draws: bool = False):
        super().__init__()
        self.world_model = world_model
        self.rewo = rewo
        self.initial_phase_means = bool(initial_phase_means)
        self.initial_phase_measurement = bool(initial_phase_measurement)
        self.initial_phase_kl_z = bool(initial_phase_kl_z)
        if measurement_draws and not initial_phase_measurement:
            raise ValueError("measurement_draws draws the measurement's own reconstruction: it "
                             "needs initial_phase_measurement")
        self.measurement_draws = bool(measurement_draws)
        if noise_ramp_updates < 0:
            raise ValueError(f"noise_ramp_updates must be at least 0, got {noise_ramp_updates}")
        self.noise_ramp_updates = int(noise_ramp_updates)
        if world_model.config.pixels:
            self.set_keys(observation="pixels")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.observation, self.tensor_keys.action]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.tensor_keys.observation)
        u = tensordict.get(self.tensor_keys.action)
        initial = self.rewo.initial_phase
        measurement = self.initial_phase_measurement and initial
        terms, z = self.world_model.elbo(x, u, sample_latents=self.draw_noise(),
                                         measurement_rec=measurement,
                                         measurement_draws=self.measurement_draws)
        tensordict.set(self.tensor_keys.posterior, z)
        w_rec, w_kl = self.rewo.weights()
        w_kl_z = 1.0 if initial and self.initial_phase_kl_z else w_kl
        rec = terms.rec + terms.rec_meas if measurement else terms.rec
        out = TensorDict({
            "loss_rec": w_rec * rec,
            "loss_kl_z": w_kl_z * terms.kl_z,
            "loss_kl_y": w_kl * terms.kl_y,
            "rec": terms.rec.detach(),
            "kl_z": terms.kl_z.detach(),
            "kl_y": terms.kl_y.detach(),
            "neg_elbo": (terms.rec + terms.kl_z + terms.kl_y).detach(),
            "lambda_rec": torch.tensor(self.rewo.lambda_rec),
            "initial_phase": torch.tensor(initial),
        }, batch_size=[])
        if measurement:
            out["rec_meas"] = terms.rec_meas.detach()
        return out

    def draw_noise(self) -> float:
        """The share of each standard deviation in this step's draws: 1, or 0 in REWO's initial
        phase with ``initial_phase_means``, rising to 1 over ``noise_ramp_updates`` after it."""
        if not self.initial_phase_means:
            return 1.0
        if self.rewo.initial_phase:
            return 0.0
        if not self.noise_ramp_updates:
            return 1.0
        since = int(self.rewo.updates) - int(self.rewo.switched_at)
        return min(1.0, since / self.noise_ramp_updates)

    def update_constraints(self, loss_td: TensorDictBase) -> bool:
        """Feed this step's reconstruction error to REWO; ``True`` when the main phase begins."""
        return self.rewo.update(loss_td.get("rec"))
