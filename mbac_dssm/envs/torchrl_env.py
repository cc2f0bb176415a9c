"""The TorchRL face of our tasks."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mbac_dssm.envs.tasks import Simulator, TaskSpec


class PartialObservationDMCEnv(EnvBase):
    """A DMC task whose observation hides the velocities (or is a frame), as a TorchRL env.

    Keys written at reset and step:

    * ``"observation"`` (state tasks): float32 ``[d_x]``, angles as cos/sin, no velocity;
    * ``"pixels"`` (pixel tasks): uint8 ``[3, H, W]``;
    * ``"physics_state"``: float32, all positions then all velocities -- for evaluation only;
    * ``"reward"`` (step): float32 ``[1]``, DMC's reward summed over the action repeat;
    * ``"done"``, ``"terminated"``, ``"truncated"``: ``[1]`` bool; episodes end by truncation
      after ``max_steps`` decisions, never by termination (DMC tasks have none).

    Build it with :func:`mbac_dssm.envs.make_env` rather than directly.
    """

    batch_locked = True

    def __init__(self, spec: TaskSpec, *, image_size: int, action_repeat: int, max_steps: int,
                 seed: int | None, options: Mapping[str, Any], device: str | torch.device):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task_spec = spec
        self.image_size = image_size
        self.max_steps = int(max_steps)
        self.sim = Simulator(spec, image_size=image_size, action_repeat=action_repeat,
                             seed=seed, options=options)
        self._steps = 0
        n_phys = len(spec.physics_names)
        observation = {"physics_state": Unbounded(shape=(n_phys,), dtype=torch.float32,
                                                  device=self.device)}
        if spec.pixels:
            observation["pixels"] = Bounded(low=0, high=255, shape=(3, image_size, image_size),
                                            dtype=torch.uint8, device=self.device)
        else:
            observation["observation"] = Unbounded(shape=(len(spec.observation_names),),
                                                   dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(observation, shape=())
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(1,), dtype=torch.float32,
                                   device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=())

    @property
    def action_repeat(self) -> int:
        return self.sim.action_repeat

    @property
    def name(self) -> str:
        return self.task_spec.name

    def _observe(self) -> dict[str, torch.Tensor]:
        sim = self.sim
        out = {"physics_state": torch.from_numpy(sim.physics_state())}
        if self.task_spec.pixels:
            out["pixels"] = torch.from_numpy(sim.pixels())
        else:
            out["observation"] = torch.from_numpy(sim.observation())
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.sim.reset()
        self._steps = 0
        out = self._observe()
        false = torch.zeros(1, dtype=torch.bool)
        out.update(done=false, terminated=false, truncated=false.clone())
        return TensorDict(out, batch_size=(), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        reward = self.sim.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        out = self._observe()
        truncated = torch.tensor([self._steps >= self.max_steps])
        out.update(reward=torch.tensor([reward], dtype=torch.float32), done=truncated,
                   terminated=torch.zeros(1, dtype=torch.bool), truncated=truncated.clone())
        return TensorDict(out, batch_size=(), device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)
