"""The five partially observed DMC tasks: what each observes, how it resets, which variants exist.

A task is a DeepMind Control Suite domain (its MuJoCo model, dynamics and reward) plus our
choices of what the model may see (thesis §4.1): angles without velocities, or pixels. The
:class:`Simulator` below is the one place that steps the physics; the TorchRL env
(:mod:`mbac_dssm.envs.torchrl_env`) and the Gymnasium env (:mod:`mbac_dssm.envs.gym_env`) are thin
faces over it, so both give the same rollouts for the same seed.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from mbac_dssm.envs.render import FastRenderer


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What defines one of our named tasks."""

    name: str
    domain: str
    """DMC domain (``pendulum`` or ``cartpole``)"""
    pixels: bool
    """whether the model observes RGB frames (``"pixels"``) instead of ``"observation"``"""
    observation_names: tuple[str, ...]
    """the entries of ``"observation"`` (state tasks)"""
    physics_names: tuple[str, ...]
    """the entries of ``"physics_state"`` (all positions, then all velocities)"""
    reset_modes: tuple[str, ...]
    """allowed ``reset_mode`` values; the first is DMC's standard one (used for RL)"""
    data_reset_mode: str
    """the reset used to collect sequence-model data (thesis §4.1.2)"""
    default_action_repeat: int
    variant_defaults: Mapping[str, Any]


_PENDULUM_VARIANTS = {"reset_mode": "swingup", "mass_scale": 1.0, "background": "default",
                      "init_velocity": 6.0}
_CARTPOLE_VARIANTS = {"reset_mode": "swingup", "mass_scale": 1.0}
_CARTPOLE_PHYSICS = ("cart_pos", "phi", "cart_vel", "phi_dot")
_CARTPOLE_RESETS = ("swingup", "upright", "random")

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("pendulum-state", "pendulum", False, ("cos_theta", "sin_theta"),
                 ("theta", "theta_dot"), ("swingup", "random"), "random", 4,
                 _PENDULUM_VARIANTS),
        TaskSpec("pendulum-pixels", "pendulum", True, (), ("theta", "theta_dot"),
                 ("swingup", "random"), "random", 4, _PENDULUM_VARIANTS),
        TaskSpec("pendulum-pixels-heavy", "pendulum", True, (), ("theta", "theta_dot"),
                 ("swingup", "random"), "random", 4,
                 {**_PENDULUM_VARIANTS, "mass_scale": 2.0, "background": "green"}),
        TaskSpec("cartpole-state", "cartpole", False, ("cart_pos", "sin_phi", "cos_phi"),
                 _CARTPOLE_PHYSICS, _CARTPOLE_RESETS, "upright", 4, _CARTPOLE_VARIANTS),
        TaskSpec("cartpole-pixels", "cartpole", True, (), _CARTPOLE_PHYSICS, _CARTPOLE_RESETS,
                 "upright", 4, _CARTPOLE_VARIANTS),
    )
}
ENV_NAMES: tuple[str, ...] = tuple(TASKS)
IMAGE_SIZES: tuple[int, ...] = (32, 64)
BACKGROUNDS: tuple[str, ...] = ("default", "green")
STANDARD_EPISODE_ENV_STEPS = 1000
"""a DMC episode: 20 s of pendulum (dt 0.02), 10 s of cart-pole (dt 0.01)"""
CARTPOLE_RAIL = 1.8
"""the cart's range of motion: DMC's ``slider`` joint is limited to [-1.8, 1.8] m (a soft limit:
a cart driven full force into it overshoots by up to ~0.25 m)"""
CARTPOLE_RANDOM_START = {"cart_pos": 0.8 * CARTPOLE_RAIL, "cart_vel": 2.0, "phi_dot": 6.0}
"""bounds of the cart-pole's ``random`` start, each drawn uniformly in [-bound, bound] (the pole
angle over the whole circle). Cart: 80 % of the rail, and from 2 m/s full braking (10 N on 1.1 kg)
stops it within ~0.2 m, short of the rail's end. Pole: one that just swings up (the energy of rest
upright) passes 115 deg from upright at 6.3 rad/s and the bottom at 7.5 rad/s, so 6 rad/s holds
that orbit over the upper two thirds of the circle and the faster states below follow within a
fraction of a second; faster starts near the top spin the pole over, which a swing-up agent avoids
(DMC's reward scales by 0.55 at 5 rad/s). For scale, uniform random actions from the
swing-up start reach 1.8 m/s and 4.9 rad/s (99 % of the steps) at action repeat 1, 3.0 m/s and
8.6 rad/s at the default 4 (the cart then beats against the rail's ends)."""
CAMERAS: dict[str, dict[str, Any]] = {
    "pendulum": {"lookat": (0.0, 0.0, 0.6), "distance": 1.5, "elevation": -25.0},
    # MuJoCo's 45 deg field of view at 7.1 m spans +-2.94 m at the rail: the cart's whole range
    # (+-1.8 m) plus a horizontal pole (1 m, drawn with its 0.14 m caps) at either end.
    "cartpole": {"lookat": (0.0, 0.0, 1.0), "distance": 7.1, "elevation": -10.0},
}
"""the free camera of each domain's frames: the pendulum's swing, the cart-pole's whole rail with
the pole at every angle"""
VISUAL_GEOM_SIZES: dict[str, dict[str, tuple[float, ...]]] = {
    # The pendulum's pole 3.5 cm in radius instead of 2 cm, so that it stays at least ~1.5 pixels
    # wide in a 32x32 frame (without multisampling a thinner one vanishes at some angles).
    "pendulum": {"pole": (0.035,)},
    # The cart-pole's frame spans ~0.18 m a pixel at 32x32: DMC's pole (4.5 cm radius) vanishes
    # at many angles and DMC's cart (0.4 x 0.2 m) is 2 x 1 pixels. A 14 cm pole radius keeps at
    # least 4 pole pixels in every frame (upright, hanging, diagonal, at the rail's ends); a
    # 0.6 x 0.3 m cart, at least 3 pixels wide, stands out from the pole (2 wide) at its base.
    "cartpole": {"pole_1": (0.14,), "cart": (0.3, 0.15, 0.15)},
}
"""geoms drawn larger than DMC's in our frames (name -> leading entries of ``geom_size``). Visual
only: these geoms' mass and inertia were fixed when the model was compiled and both domains
disable contacts, so the dynamics do not change (``tests/test_envs.py`` compares rollouts)."""


def get_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` called ``name``, or a ``ValueError`` listing the known names."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}; choose one of {list(ENV_NAMES)}") from None


def resolve_variant(spec: TaskSpec, variant: Mapping[str, Any]) -> dict[str, Any]:
    """Merge user variant options over the task's defaults, rejecting unknown or bad values."""
    unknown = sorted(set(variant) - set(spec.variant_defaults))
    if unknown:
        raise ValueError(f"unknown variant option(s) {unknown} for {spec.name!r}; "
                         f"allowed: {sorted(spec.variant_defaults)}")
    options = {**spec.variant_defaults, **variant}
    if options["reset_mode"] not in spec.reset_modes:
        raise ValueError(f"reset_mode={options['reset_mode']!r} is not allowed for {spec.name!r}; "
                         f"choose one of {list(spec.reset_modes)}")
    if not float(options["mass_scale"]) > 0:
        raise ValueError(f"mass_scale must be > 0, got {options['mass_scale']!r}")
    if "background" in options and options["background"] not in BACKGROUNDS:
        raise ValueError(f"background={options['background']!r} is not allowed; "
                         f"choose one of {list(BACKGROUNDS)}")
    if "init_velocity" in options and not float(options["init_velocity"]) >= 0:
        raise ValueError(f"init_velocity must be >= 0, got {options['init_velocity']!r}")
    return options


def _wrap_angle(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


class Simulator:
    """One DMC physics with our observations, resets, variants and (optionally) fast pixels.

    Args:
        spec: the task.
        image_size: side of the square RGB frame (the observation of pixel tasks; the frame a
            state task renders when asked, e.g. by Gymnasium's ``render``).
        action_repeat: physics control steps per agent decision; rewards are summed over them.
        seed: seeds the reset distribution (``None``: fresh entropy).
        options: resolved variant options (:func:`resolve_variant`).
    """

    def __init__(self, spec: TaskSpec, *, image_size: int, action_repeat: int,
                 seed: int | None, options: Mapping[str, Any]):
        from dm_control import suite  # imported late: MUJOCO_GL must be set first

        self.spec = spec
        self.options = dict(options)
        self.action_repeat = int(action_repeat)
        self._dmc = suite.load(spec.domain, "swingup", task_kwargs={"random": seed})
        self.physics = self._dmc.physics
        self.task = self._dmc.task
        self.image_size = int(image_size)
        self._apply_variant()
        self.renderer = None
        if spec.pixels:  # state tasks build theirs at the first frame asked for (Gym's render)
            self.renderer = self._make_renderer()

    # -- variants ----------------------------------------------------------------------------
    def _apply_variant(self) -> None:
        model = self.physics.model.ptr
        scale = float(self.options["mass_scale"])
        if scale != 1.0:
            # Scale the moving bodies' mass and inertia: the pendulum's bob (or the cart-pole's
            # pole) becomes heavier, so the same torque accelerates it less.
            body = "pole" if self.spec.domain == "pendulum" else "pole_1"
            bid = model.body(body).id
            model.body_mass[bid] *= scale
            model.body_inertia[bid] *= scale
        if self.options.get("background", "default") == "green":
            # Recolour the checkered floor, the frame's background: (r, g, b) -> (g, b, r) turns
            # DMC's blue checker into an olive-green one. Textures reach the GPU when the
            # renderer is built, which happens after this.
            tid = model.texture("grid").id
            start, n = model.tex_adr[tid], model.tex_width[tid] * model.tex_height[tid] * 3
            tex = model.tex_data[start:start + n].reshape(-1, 3)
            model.tex_data[start:start + n] = tex[:, [1, 2, 0]].reshape(-1)

    # -- dynamics ----------------------------------------------------------------------------
    def reset(self, mode: str | None = None) -> None:
        """Start an episode: DMC's standard start, or the data-collection start of §4.1.2."""
        mode = mode or self.options["reset_mode"]
        physics, rng = self.physics, self.task.random
        with physics.reset_context():
            self.task.initialize_episode(physics)  # DMC's own start (and its RNG draws)
            if mode == "random" and self.spec.domain == "pendulum":  # uniform angle, velocity
                vmax = float(self.options["init_velocity"])
                physics.named.data.qpos["hinge"] = rng.uniform(-np.pi, np.pi)
                physics.named.data.qvel["hinge"] = rng.uniform(-vmax, vmax)
            elif mode == "random":  # cart-pole: what a swing-up agent meets (CARTPOLE_RANDOM_START)
                bound = CARTPOLE_RANDOM_START
                physics.named.data.qpos["slider"] = rng.uniform(-bound["cart_pos"],
                                                                bound["cart_pos"])
                physics.named.data.qpos["hinge_1"] = rng.uniform(-np.pi, np.pi)
                physics.named.data.qvel["slider"] = rng.uniform(-bound["cart_vel"],
                                                                bound["cart_vel"])
                physics.named.data.qvel["hinge_1"] = rng.uniform(-bound["phi_dot"],
                                                                 bound["phi_dot"])
            elif mode == "upright":  # cart-pole: DMC's balance start, pole near upright
                physics.named.data.qpos["slider"] = rng.uniform(-0.1, 0.1)
                physics.named.data.qpos["hinge_1"] = rng.uniform(-0.034, 0.034)
                physics.named.data.qvel[:] = 0.01 * rng.randn(physics.model.nv)

    def step(self, action: np.ndarray) -> float:
        """Apply ``action`` for ``action_repeat`` control steps; return the summed reward."""
        physics, task = self.physics, self.task
        reward = 0.0
        for _ in range(self.action_repeat):
            task.before_step(action, physics)
            physics.step()
            task.after_step(physics)
            reward += float(task.get_reward(physics))
        return reward

    @property
    def decision_seconds(self) -> float:
        """Simulated time between two agent decisions (the control step times the repeat)."""
        return float(self._dmc.control_timestep()) * self.action_repeat

    def seed(self, seed: int | None) -> None:
        self.task._random = np.random.RandomState(seed)

    # -- what the agent and the evaluator see ------------------------------------------------
    def observation(self) -> np.ndarray:
        """The partial state (no velocities) of a state task."""
        qpos = self.physics.data.qpos
        if self.spec.domain == "pendulum":
            return np.array([np.cos(qpos[0]), np.sin(qpos[0])], dtype=np.float32)
        return np.array([qpos[0], np.sin(qpos[1]), np.cos(qpos[1])], dtype=np.float32)

    def pixels(self) -> np.ndarray:
        """The current frame, uint8 ``[3, H, W]`` (what a pixel task observes)."""
        if self.renderer is None:
            self.renderer = self._make_renderer()
        return self.renderer.render(self.physics.data.ptr)

    def _make_renderer(self) -> FastRenderer:
        model = self.physics.model.ptr
        for geom, size in VISUAL_GEOM_SIZES[self.spec.domain].items():
            model.geom_size[model.geom(geom).id, :len(size)] = size
        return FastRenderer(model, self.image_size, **CAMERAS[self.spec.domain])

    def physics_state(self) -> np.ndarray:
        """All positions (angles wrapped to [-pi, pi)) then all velocities, for evaluation only."""
        qpos, qvel = self.physics.data.qpos, self.physics.data.qvel
        if self.spec.domain == "pendulum":
            return np.array([_wrap_angle(qpos[0]), qvel[0]], dtype=np.float32)
        return np.array([qpos[0], _wrap_angle(qpos[1]), qvel[0], qvel[1]], dtype=np.float32)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
