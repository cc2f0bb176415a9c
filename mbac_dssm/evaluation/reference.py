"""A controller that knows the pendulum: the reference ceiling of the agents' returns.

:class:`SwingUpController` reads the simulator's true state (``"physics_state"``: θ, θ = 0
upright, and ω; every env of the package carries it) and acts once per decision like the agents:
below the catch angle it pumps energy bang-bang, a = sign(ω) (a = +1 at rest) while
E = cos θ + ω² / (2 ω₀²) < ``energy_target`` and a = 0 above it; within the catch angle of
upright a saturated PD law a = clip(−k_p θ − k_d ω, −1, 1) catches and holds. It is not optimal;
it says what return a simple controller with the true state earns on the same env, start states
and reward (``python -m mbac_dssm.diagnostics swingup_reference`` tunes its gains per pole and
prints the figures).

Example:
    >>> from mbac_dssm.envs import make_env
    >>> env = make_env("pendulum-state", seed=0)
    >>> returns, times = play(env, SwingUpController(kp=10.0, kd=2.0), episodes=1)
    >>> returns[0] > 500, times[0] < 100
    (True, True)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

PENDULUM_OMEGA0_SQ = 9.81 / 0.5
"""DMC's pendulum: g / l (pole length 0.5 m, the mass at its end)"""
UPRIGHT_COS = math.cos(math.radians(8))
"""DMC's swing-up reward: 1 per control step with the pole within 8° of upright"""


def pendulum_energy(physics_state: torch.Tensor) -> torch.Tensor:
    """cos θ + ω² / (2 ω₀²) of ``[..., (θ, ω)]``: 1 at the top at rest, −1 at the bottom."""
    theta, omega = physics_state[..., 0], physics_state[..., 1]
    return torch.cos(theta) + omega ** 2 / (2 * PENDULUM_OMEGA0_SQ)


class SwingUpController(TensorDictModuleBase):
    """Energy pump below the catch angle, saturated PD within it, on the true state.

    Args:
        kp, kd: the PD law's gains per radian and per rad/s.
        catch_deg: the angle from upright within which the PD law acts.
        energy_target: the pump stops at this energy (1: just enough to reach the top).

    in_keys: ``"physics_state"`` (θ, ω); out_keys: ``"action"`` (shape ``[..., 1]``).
    """

    def __init__(self, kp: float = 10.0, kd: float = 2.0, catch_deg: float = 20.0,
                 energy_target: float = 1.0):
        super().__init__()
        if not 0.0 < catch_deg < 180.0:
            raise ValueError(f"catch_deg must lie in (0, 180), got {catch_deg}")
        self.kp, self.kd, self.energy_target = kp, kd, energy_target
        self.catch_cos = math.cos(math.radians(catch_deg))
        self.in_keys, self.out_keys = ["physics_state"], ["action"]

    def forward(self, tensordict):
        state = tensordict.get("physics_state")
        theta = torch.remainder(state[..., :1] + math.pi, 2 * math.pi) - math.pi  # [−π, π)
        omega = state[..., 1:2]
        below = pendulum_energy(state).unsqueeze(-1) < self.energy_target
        pump = torch.where(omega >= 0, 1.0, -1.0) * below
        catch = (-self.kp * theta - self.kd * omega).clamp(-1.0, 1.0)
        tensordict.set("action", torch.where(torch.cos(theta) > self.catch_cos, catch, pump))
        return tensordict


def swing_up_time(physics_state: torch.Tensor) -> int:
    """Decisions of an episode ``[T, (θ, ω)]`` until the pole stays within 8° of upright for
    the rest of it (T where it ends outside)."""
    outside = (torch.cos(physics_state[:, 0]) <= UPRIGHT_COS).nonzero()
    return int(outside[-1]) + 1 if len(outside) else 0


def top_entries(physics_state: torch.Tensor) -> int:
    """How often an episode ``[T, (θ, ω)]`` enters the 8° band around upright (a start inside
    it counts): one for a swing-up caught at its first pass, more for each pass that fell."""
    up = torch.cos(physics_state[:, 0]) > UPRIGHT_COS
    return int(up[0]) + int((up[1:] & ~up[:-1]).sum())


@torch.no_grad()
def play(env: EnvBase, controller, episodes: int) -> tuple[list[float], list[int]]:
    """The returns and :func:`swing_up_time` of ``episodes`` episodes of ``env`` (one env, its
    ``max_steps`` decisions each) under ``controller``."""
    returns, times = [], []
    for _ in range(episodes):
        td = env.rollout(env.max_steps, policy=controller, break_when_any_done=False)
        returns.append(float(td["next", "reward"].sum()))
        times.append(swing_up_time(td["next", "physics_state"]))
    return returns, times


# -- holding the pole up: LQR on the linearised physics -------------------------------------------
ANGLE_NAMES = ("theta", "phi")
"""the hinge angles among the tasks' ``physics_state`` entries (wrapped to [−π, π))"""


def linearize_upright(name: str, *, action_repeat: int | None = None, eps: float = 1e-5,
                      **variant) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``s' ≈ A s + B u`` over one decision at rest upright (every position and
    velocity 0: the cart centred, the pole up), by central differences of the task's own DMC
    physics over ``action_repeat`` control steps with the action held (zero-order hold);
    ``s`` is ``"physics_state"`` (positions, then velocities)."""
    from mbac_dssm.envs.tasks import Simulator, get_task, resolve_variant

    spec = dataclasses.replace(get_task(name), pixels=False)  # the physics alone
    repeat = spec.default_action_repeat if action_repeat is None else int(action_repeat)
    sim = Simulator(spec, image_size=32, action_repeat=repeat, seed=0,
                    options=resolve_variant(spec, variant))
    physics, nq = sim.physics, sim.physics.model.nq

    def step(state: np.ndarray, u: float) -> np.ndarray:
        with physics.reset_context():
            physics.data.qpos[:], physics.data.qvel[:] = state[:nq], state[nq:]
        physics.set_control(np.array([u]))
        for _ in range(repeat):
            physics.step()
        return np.concatenate([physics.data.qpos, physics.data.qvel])

    n = 2 * nq
    rest, basis = np.zeros(n), np.eye(n) * eps
    A = np.stack([(step(rest + e, 0.0) - step(rest - e, 0.0)) / (2 * eps) for e in basis], 1)
    B = ((step(rest, eps) - step(rest, -eps)) / (2 * eps))[:, None]
    sim.close()
    return A, B


def upright_lqr_gain(name: str, *, action_repeat: int | None = None, angle_cost: float = 20.0,
                     action_cost: float = 1.0, **variant) -> torch.Tensor:
    """The discrete LQR gain ``K`` ``[1, n]`` of :func:`linearize_upright` (``u = −K s``): state
    cost 1 per entry and ``angle_cost`` on the hinge angle, ``action_cost`` on the action."""
    import scipy.linalg

    from mbac_dssm.envs.tasks import get_task

    A, B = linearize_upright(name, action_repeat=action_repeat, **variant)
    names = get_task(name).physics_names
    Q = np.diag([angle_cost if k in ANGLE_NAMES else 1.0 for k in names])
    R = np.array([[action_cost]])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return torch.as_tensor(K, dtype=torch.float32)


class UprightLQR(TensorDictModuleBase):
    """Holds the pole up: ``a = clip(−K s + σ ε, −1, 1)`` on the state under ``state_key`` (the
    simulator's true ``"physics_state"``, or an estimate of it), angles wrapped to [−π, π).

    Args:
        gain: ``K`` ``[1, n]`` (:func:`upright_lqr_gain`).
        angle_index: the entries of the state that are angles.
        noise: σ of Gaussian action noise (0: none), drawn from ``generator``.
        state_key: where the state is read.

    in_keys: ``state_key``; out_keys: ``"action"`` (``[..., 1]``).
    """

    def __init__(self, gain: torch.Tensor, angle_index: Sequence[int], *, noise: float = 0.0,
                 generator: torch.Generator | None = None, state_key: str = "physics_state"):
        super().__init__()
        self.gain, self.angle_index, self.noise = gain, list(angle_index), float(noise)
        self.generator = generator
        self.in_keys, self.out_keys = [state_key], ["action"]

    def act(self, state: torch.Tensor) -> torch.Tensor:
        """The action for states ``[..., n]``."""
        s = state.clone()
        a = s[..., self.angle_index]
        s[..., self.angle_index] = torch.remainder(a + math.pi, 2 * math.pi) - math.pi
        u = -(s @ self.gain.T)
        if self.noise:
            u = u + self.noise * torch.randn(u.shape, generator=self.generator)
        return u.clamp(-1.0, 1.0)

    def forward(self, tensordict):
        tensordict.set("action", self.act(tensordict.get(self.in_keys[0])))
        return tensordict
