"""The same five tasks as Gymnasium envs, for users of other libraries.

>>> import gymnasium as gym, mbac_dssm.envs
>>> env = gym.make("mbac_dssm/PendulumState-v0")
>>> obs, info = env.reset(seed=0)
>>> sorted(obs), info["physics_state"].shape
(['observation'], (2,))
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mbac_dssm.envs.tasks import (IMAGE_SIZES, STANDARD_EPISODE_ENV_STEPS, Simulator, get_task,
                                  resolve_variant)

GYM_IDS: dict[str, str] = {
    "pendulum-state": "mbac_dssm/PendulumState-v0",
    "pendulum-pixels": "mbac_dssm/PendulumPixels-v0",
    "pendulum-pixels-heavy": "mbac_dssm/PendulumPixelsHeavy-v0",
    "cartpole-state": "mbac_dssm/CartpoleState-v0",
    "cartpole-pixels": "mbac_dssm/CartpolePixels-v0",
}


class PartialObservationDMCGymEnv(gym.Env):
    """Gymnasium face of :class:`~mbac_dssm.envs.tasks.Simulator`.

    Observations are a dict with ``"observation"`` (state tasks, float32) or ``"pixels"`` (pixel
    tasks, uint8 ``[3, H, W]``); ``info["physics_state"]`` holds the hidden state. Truncates
    after ``max_steps`` decisions. Arguments as :func:`mbac_dssm.envs.make_env`, plus
    ``render_mode``: ``"rgb_array"`` makes :meth:`render` return the current frame, ``[H, W, 3]``
    uint8 with ``H = W = image_size``, for every task (state tasks draw theirs from the same
    camera); ``metadata["render_fps"]`` is one frame per decision in simulated time.

    A keyword that is neither an argument nor a variant option raises ``TypeError``, as for
    any Python callable: TorchRL's ``GymEnv`` relies on it to drop the ``frameskip`` it offers
    (its own ``frame_skip`` then repeats on top of the task's ``action_repeat``).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, name: str, image_size: int = 32, action_repeat: int | None = None,
                 max_steps: int | None = None, render_mode: str | None = None, **variant: Any):
        spec = get_task(name)
        unknown = sorted(set(variant) - set(spec.variant_defaults))
        if unknown:
            raise TypeError(f"{type(self).__name__}.__init__() got an unexpected keyword argument "
                            f"{unknown[0]!r}; the variant options of {name!r} are "
                            f"{sorted(spec.variant_defaults)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r} is not supported; choose one of "
                             f"{self.metadata['render_modes']} or None")
        if image_size not in IMAGE_SIZES:
            raise ValueError(f"image_size={image_size!r} is not supported; choose one of "
                             f"{list(IMAGE_SIZES)}")
        self.action_repeat = action_repeat or spec.default_action_repeat
        self.max_steps = max_steps or STANDARD_EPISODE_ENV_STEPS // self.action_repeat
        self.render_mode = render_mode
        self.spec_ = spec
        self.sim = Simulator(spec, image_size=image_size, action_repeat=self.action_repeat,
                             seed=None, options=resolve_variant(spec, variant))
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.sim.decision_seconds}
        if spec.pixels:
            obs_space = {"pixels": spaces.Box(0, 255, (3, image_size, image_size), np.uint8)}
        else:
            # cos/sin lie in [-1, 1]; the cart's rail is [-1.8, 1.8] with soft limits.
            low = np.array([-np.inf if n == "cart_pos" else -1.0
                            for n in spec.observation_names], np.float32)
            obs_space = {"observation": spaces.Box(low, -low, dtype=np.float32)}
        self.observation_space = spaces.Dict(obs_space)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._steps = 0

    def _obs(self) -> dict[str, np.ndarray]:
        if self.spec_.pixels:
            return {"pixels": self.sim.pixels()}
        return {"observation": self.sim.observation()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        self.sim.reset((options or {}).get("reset_mode"))
        self._steps = 0
        return self._obs(), {"physics_state": self.sim.physics_state()}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = self.sim.step(action)
        self._steps += 1
        truncated = self._steps >= self.max_steps
        return (self._obs(), reward, False, truncated,
                {"physics_state": self.sim.physics_state()})

    def render(self):
        """The current frame, ``[H, W, 3]`` uint8, under ``render_mode="rgb_array"``; else None."""
        if self.render_mode != "rgb_array":
            return None
        return np.ascontiguousarray(self.sim.pixels().transpose(1, 2, 0))

    def close(self):
        self.sim.close()


def register_gym_envs() -> None:
    """Register :data:`GYM_IDS` with Gymnasium (idempotent)."""
    for name, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=PartialObservationDMCGymEnv,
                         kwargs={"name": name})
