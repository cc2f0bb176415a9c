"""A seeded uniform-random policy.

TorchRL's :class:`~torchrl.envs.utils.RandomPolicy` draws from ``action_spec.rand()``, which costs
~200 us a call here (it rebuilds a TensorDict through ``importlib`` look-ups) and uses the global
RNG. This one costs a few microseconds and owns its generator, so a seed fixes the actions.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded


class UniformRandomPolicy:
    """Write ``"action"`` uniform in a bounded spec's box, from a seeded generator.

    Args:
        action_spec: a :class:`~torchrl.data.Bounded` spec (e.g. ``env.action_spec``).
        seed: seeds the generator.
    """

    def __init__(self, action_spec: Bounded, seed: int | None = None):
        self.low = action_spec.space.low.detach().clone()
        self.high = action_spec.space.high.detach().clone()
        self.generator = torch.Generator(device=self.low.device)
        if seed is not None:
            self.generator.manual_seed(int(seed))
        else:
            self.generator.seed()

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size + self.low.shape
        u = torch.rand(shape, generator=self.generator, device=self.low.device)
        return tensordict.set("action", (self.low + (self.high - self.low) * u).to(
            tensordict.device or self.low.device))
