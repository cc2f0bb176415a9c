"""World-model training throughput: our multi-level DVBF against TorchRL's Dreamer (RSSM).

One iteration is one training step on a ``[B, T]`` batch of 64x64 RGB frames: forward through the
loss module, backward, ``Adam(lr=3e-4).step()``. Throughput is ``B * T`` frames per iteration
over the wall-clock time of ``--iters`` iterations (after ``--warmup`` untimed ones), on the CPU,
with the same torch threads for both models. Each model's GFLOP per iteration (forward and
backward, counted once by ``torch.utils.flop_counter``) is printed beside its time, so the ratio can
be read as work per frame times speed per FLOP.

* **ours**: :class:`mbac_dssm.modules.MultiLevelDVBF` (``d_y``/``d_z`` from the command line,
  thesis sizes otherwise, ``σ_x = 1/sqrt(2π)``) trained through
  :class:`mbac_dssm.objectives.DVBFLoss` with ``REWO(zeta_rec=3, lambda_init=100)`` put in its
  main phase, so that the reconstruction and both KL terms are active; the REWO update after each
  step is timed too. It reads the uint8 frames and scales them itself.
* **dreamer**: TorchRL's Dreamer (v1) world model as its ``sota-implementations/dreamer`` builds it,
  with that example's default sizes: ``ObsEncoder``/``ObsDecoder`` (32 channels, 4 layers, a 1024
  embedding), ``RSSMPrior``/``RSSMPosterior`` (stochastic state 30, deterministic belief 200,
  hidden 200) rolled out by ``RSSMRollout``, a reward ``MLP`` (2 x 400, ELU), wrapped in a
  ``WorldModelWrapper`` and trained with ``DreamerModelLoss`` (KL with free nats, pixel and reward
  L2). Its frames are given as floats in [0, 1], converted once beforehand, as the example's
  replay buffer stores them.

Both models see the same random clips of ``T + 1`` frames and ``T`` actions: ours filters frames
``0..T-1`` (``"pixels"``), Dreamer's encoder reads the next observations, frames ``1..T``
(``("next", "pixels")``); each encodes and reconstructs ``T`` frames per sequence. Gradient
clipping is left out of both.

    MUJOCO_GL=egl .venv/bin/python benchmarks/world_model_throughput.py [--batch-size 16]
        [--seq-len 32] [--iters 10] [--warmup 2] [--threads N] [--d-y 32] [--d-z 8] [--json PATH]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import (MLP, ObsDecoder, ObsEncoder, RSSMPosterior, RSSMPrior, RSSMRollout,
                             WorldModelWrapper)
from torchrl.objectives import DreamerModelLoss

from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.objectives import REWO, DVBFLoss

IMAGE_SHAPE = (3, 64, 64)
ACTION_DIM = 1
# TorchRL's sota-implementations/dreamer/config.yaml defaults (networks.*)
DREAMER_STATE_DIM = 30
DREAMER_BELIEF_DIM = 200  # rssm_hidden_dim: the GRU's size and the RSSM MLPs' width
DREAMER_HIDDEN_DIM = 400  # reward model width
DREAMER_CHANNELS = 32


def make_data(batch: int, seq_len: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random uint8 frames ``[B, T + 1, 3, 64, 64]`` and actions ``[B, T, 1]`` in [-1, 1]."""
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (batch, seq_len + 1, *IMAGE_SHAPE), generator=gen,
                           dtype=torch.uint8)
    actions = torch.rand(batch, seq_len, ACTION_DIM, generator=gen) * 2 - 1
    return frames, actions


# -- ours ---------------------------------------------------------------------------------------
def make_ours(frames: torch.Tensor, actions: torch.Tensor, d_y: int, d_z: int,
              precision: str = "float32"
              ) -> tuple[nn.Module, Callable[[], torch.Tensor], Callable[[], None]]:
    """The DVBF loss module, a closure giving the summed loss and the post-step hook (REWO).

    ``precision="bfloat16"`` runs our frame convolutions under bfloat16 autocast
    (``WorldModelConfig.conv_precision``); the filter and the loss stay float32.
    """
    config = WorldModelConfig(obs_shape=IMAGE_SHAPE, action_dim=ACTION_DIM, d_y=d_y, d_z=d_z,
                              obs_scale=1 / math.sqrt(2 * math.pi), conv_precision=precision)
    loss_module = DVBFLoss(MultiLevelDVBF(config), REWO(zeta_rec=3.0, lambda_init=100.0))
    loss_module.rewo.update(-1e9)  # below ζ_rec: enter the main phase (λ_rec · rec + KL_z + KL_y)
    assert not loss_module.rewo.initial_phase
    seq_len = actions.shape[1]
    batch = TensorDict(pixels=frames[:, :seq_len], action=actions,
                       batch_size=actions.shape[:2])
    last = {}

    def loss() -> torch.Tensor:
        out = last["out"] = loss_module(batch)
        return sum(v for k, v in out.items() if k.startswith("loss_"))

    def after_step() -> None:
        loss_module.update_constraints(last["out"])

    return loss_module, loss, after_step


# -- TorchRL's Dreamer --------------------------------------------------------------------------
def _encoder_out_dim(image_size: int, channels: int, num_layers: int = 4) -> int:
    """Flattened size of ``ObsEncoder``'s output (4x4 convolutions, stride 2)."""
    for _ in range(num_layers):
        image_size = (image_size - 4) // 2 + 1
    return channels * 2 ** (num_layers - 1) * image_size ** 2


def make_dreamer_world_model() -> WorldModelWrapper:
    """TorchRL's Dreamer world model, wired with the keys of its ``sota-implementations/dreamer``.

    The decoder and reward heads are plain TensorDict modules: the example's unit-scale
    ``IndependentNormal`` on top of each returns its mean outside exploration, and that mean is
    what ``DreamerModelLoss`` compares to the targets.
    """
    state, belief = DREAMER_STATE_DIM, DREAMER_BELIEF_DIM
    action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,))
    embed_dim = _encoder_out_dim(IMAGE_SHAPE[-1], DREAMER_CHANNELS)
    encoder = ObsEncoder(channels=DREAMER_CHANNELS, in_channels=IMAGE_SHAPE[0])
    decoder = ObsDecoder(channels=DREAMER_CHANNELS, latent_dim=state + belief,
                         out_channels=IMAGE_SHAPE[0])
    prior = RSSMPrior(action_spec, hidden_dim=belief, rnn_hidden_dim=belief, state_dim=state,
                      action_dim=ACTION_DIM)
    posterior = RSSMPosterior(hidden_dim=belief, state_dim=state, rnn_hidden_dim=belief,
                              obs_embed_dim=embed_dim)
    reward = MLP(in_features=state + belief, out_features=1, depth=2,
                 num_cells=DREAMER_HIDDEN_DIM, activation_class=nn.ELU)

    rollout = RSSMRollout(
        TensorDictModule(prior, in_keys=["state", "belief", "action"],
                         out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_",
                                   ("next", "belief")]),
        TensorDictModule(posterior, in_keys=[("next", "belief"), ("next", "encoded_latents")],
                         out_keys=[("next", "posterior_mean"), ("next", "posterior_std"),
                                   ("next", "state")]),
    )
    latent = [("next", "state"), ("next", "belief")]
    transition_model = TensorDictSequential(
        TensorDictModule(encoder, in_keys=[("next", "pixels")],
                         out_keys=[("next", "encoded_latents")]),
        rollout,
        TensorDictModule(decoder, in_keys=latent, out_keys=[("next", "reco_pixels")]),
    )
    reward_model = TensorDictModule(reward, in_keys=latent, out_keys=[("next", "reward")])
    return WorldModelWrapper(transition_model, reward_model)


def make_dreamer(frames: torch.Tensor, actions: torch.Tensor, precision: str = "float32"
                 ) -> tuple[nn.Module, Callable[[], torch.Tensor], Callable[[], None]]:
    """``DreamerModelLoss`` over a replay-buffer-like batch, and a closure giving the summed loss.

    ``precision="bfloat16"`` runs its whole forward under bfloat16 autocast (the way TorchRL's
    Dreamer example enables mixed precision), so both models get the same help.

    Like the example's replay buffer, the batch holds float frames in [0, 1] and, per step, the
    ``state``/``belief`` the collecting actor carried (zeros here; the rollout reads only the
    first step's) and the reward.
    """
    batch_size, seq_len = actions.shape[:2]
    pixels = frames.float().div_(255.0)
    zeros = lambda dim: torch.zeros(batch_size, seq_len, dim)  # noqa: E731
    batch = TensorDict({
        "pixels": pixels[:, :-1],
        "action": actions,
        "state": zeros(DREAMER_STATE_DIM),
        "belief": zeros(DREAMER_BELIEF_DIM),
        "next": {"pixels": pixels[:, 1:], "reward": torch.randn(batch_size, seq_len, 1)},
    }, batch_size=[batch_size, seq_len])
    loss_module = DreamerModelLoss(make_dreamer_world_model())

    def loss() -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            out, _ = loss_module(batch)
        return sum(v.float().sum() for k, v in out.items() if k.startswith("loss_"))

    return loss_module, loss, lambda: None


# -- timing -------------------------------------------------------------------------------------
def time_training(module: nn.Module, loss: Callable[[], torch.Tensor],
                  after_step: Callable[[], None], iters: int, warmup: int) -> float:
    """Seconds per training iteration (forward, backward, Adam step), after ``warmup`` ones."""
    optim = torch.optim.Adam(module.parameters(), lr=3e-4)

    def step() -> None:
        optim.zero_grad(set_to_none=True)
        loss().backward()
        optim.step()
        after_step()

    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(iters):
        step()
    return (time.perf_counter() - start) / iters


def count_gflop(loss: Callable[[], torch.Tensor]) -> float:
    """GFLOP of one forward + backward (torch's FLOP counter: matmuls and convolutions)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        loss().backward()
    return counter.get_total_flops() / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=16, help="B, sequences per batch")
    parser.add_argument("--seq-len", type=int, default=32, help="T, steps per sequence")
    parser.add_argument("--iters", type=int, default=10, help="timed iterations per model")
    parser.add_argument("--warmup", type=int, default=2, help="untimed iterations first")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's, all cores)")
    parser.add_argument("--d-y", type=int, default=32, help="our auxiliary observation size")
    parser.add_argument("--d-z", type=int, default=8, help="our latent state size")
    parser.add_argument("--precision", choices=("float32", "bfloat16", "both"), default="both",
                        help="float32, bfloat16 autocast for both models, or both in turn")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()
    if args.seq_len < 3:
        parser.error("--seq-len must be at least 3 (our initial network reads 3 frames)")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    frames, actions = make_data(args.batch_size, args.seq_len)
    frames_per_iter = args.batch_size * args.seq_len
    print(f"B={args.batch_size} T={args.seq_len} ({frames_per_iter} frames/iteration), "
          f"{args.iters} timed + {args.warmup} warm-up iterations, "
          f"{torch.get_num_threads()} torch threads, CPU")

    precisions = ("float32", "bfloat16") if args.precision == "both" else (args.precision,)
    results, ratios = {}, {}
    for precision in precisions:
        for name, make in (("ours", lambda: make_ours(frames, actions, args.d_y, args.d_z,
                                                      precision)),
                           ("dreamer", lambda: make_dreamer(frames, actions, precision))):
            torch.manual_seed(0)
            module, loss, after_step = make()
            params = sum(p.numel() for p in module.parameters())
            gflop = count_gflop(loss)
            seconds = time_training(module, loss, after_step, args.iters, args.warmup)
            results[f"{name}_{precision}"] = {"ms_per_iter": 1e3 * seconds,
                                              "frames_per_s": frames_per_iter / seconds,
                                              "params": params, "gflop_per_iter": gflop,
                                              "gflop_per_s": gflop / seconds}
            label = ("ours (MultiLevelDVBF + DVBFLoss)" if name == "ours"
                     else "TorchRL Dreamer (RSSM + DreamerModelLoss)")
            print(f"{label:42s} {precision:8s} {1e3 * seconds:9.1f} ms/iteration "
                  f"{frames_per_iter / seconds:9.0f} frames/s  {gflop:6.1f} GFLOP/iteration "
                  f"({gflop / seconds:5.1f} GFLOP/s, {params / 1e6:.2f} M parameters)")
        ratios[precision] = (results[f"ours_{precision}"]["frames_per_s"]
                             / results[f"dreamer_{precision}"]["frames_per_s"])
        work = (results[f"ours_{precision}"]["gflop_per_iter"]
                / results[f"dreamer_{precision}"]["gflop_per_iter"])
        print(f"ratio ours/dreamer, both {precision}: {ratios[precision]:.2f}x "
              f"(>1 means ours is faster); ours does {work:.2f}x Dreamer's FLOPs per frame")

    if args.json:
        with open(args.json, "w") as f:
            json.dump({"batch_size": args.batch_size, "seq_len": args.seq_len,
                       "iters": args.iters, "warmup": args.warmup,
                       "threads": torch.get_num_threads(), "d_y": args.d_y, "d_z": args.d_z,
                       "device": "cpu", "cpu_count": os.cpu_count(), "torch": torch.__version__,
                       "results": results, "ratio_ours_over_dreamer": ratios}, f, indent=2)


if __name__ == "__main__":
    main()
