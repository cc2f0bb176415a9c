"""Can a run's world model hold the pole up? Its filter, transition, critic and actor where a
controller that knows the physics balances it.

    python -m mbac_dssm.diagnostics balance_support runs/cartpole/state
    python -m mbac_dssm.diagnostics balance_support runs/cp --episodes 20 --noise 0.5

:class:`~mbac_dssm.evaluation.reference.UprightLQR` (LQR on DMC's physics linearised at rest
upright, over the run's decision) plays the task's ``upright`` start on the simulator's true
state, with Gaussian action noise so that the pole wobbles; the run's filter runs beside it
(the evaluation's acting env and filter). On those held episodes it prints:

* the LQR's return without and with the noise (what holding earns here);
* a linear probe of the filtered z to each physics entry near upright, fitted on half of the
  episodes and scored on the others (R² and RMSE); then the LQR acting on that probe's
  estimate instead of the true state, in the real env: does z carry what balancing needs?
* the transition's one-step prediction of the pole angle's change, regressed on (angle,
  angular velocity, action) beside the same regression of the truth, and its mean error
  against the naive "no change": a transition that does not read the velocity regresses to
  the mean flow at each angle;
* imagination from held posteriors (the run's world model, ``H`` steps) under the LQR on the
  probe of the imagined z and under the run's own actor, with the transition's mean and with
  its draws: the share of rollouts within 25° of upright at steps 5, 15 and H, and the
  imagined reward per decision; a model that supports a hold keeps the LQR's rollouts up;
* the critic's mean V(z) on the held states against its mean on the run's own evaluation
  episodes from DMC's start: a critic that never saw a hold values it like anything else.

The run is read from a copy of its folder (it may still be training). State tasks with an
``upright`` start (``cartpole-state``) only.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.agents.online_filter import OnlineFilter, RecordAction, acting_env
from mbac_dssm.diagnostics.common import diagnostic_parser, evaluation_episodes, resumed_copy
from mbac_dssm.envs import get_task
from mbac_dssm.evaluation.reference import ANGLE_NAMES, UprightLQR, upright_lqr_gain
from mbac_dssm.evaluation.rollouts import play_episodes

HELD_DEG = 25.0
"""a rollout counts as held while the pole is within this angle of upright"""


def fit_probe(z: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Least-squares ``W`` of ``state ≈ [z, 1] W`` over every leading index."""
    zz = torch.cat([z, torch.ones(*z.shape[:-1], 1)], -1).reshape(-1, z.shape[-1] + 1)
    return torch.linalg.lstsq(zz, state.reshape(-1, state.shape[-1])).solution


def apply_probe(w: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    return torch.cat([z, torch.ones(*z.shape[:-1], 1)], -1) @ w


def one_step_coefficients(angle: torch.Tensor, velocity: torch.Tensor, action: torch.Tensor,
                          change: torch.Tensor) -> torch.Tensor:
    """``(a, b, c)`` of the least-squares fit ``change ≈ a·angle + b·velocity + c·action + d``
    (flat tensors of one length)."""
    x = torch.stack([angle, velocity, action, torch.ones_like(angle)], -1)
    return torch.linalg.lstsq(x, change[:, None]).solution[:3, 0]


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def balance_support(agent, episodes: int = 20, noise: float = 0.5, horizon: int = 30,
                    seed: int = 0) -> dict:
    """The figures the module docstring lists, as a dict (see :func:`main` for the print)."""
    cfg, wm = agent.cfg, agent.world_model
    task = get_task(cfg.env)
    if "upright" not in task.reset_modes:
        raise ValueError(f"{cfg.env} has no upright start (reset modes {list(task.reset_modes)})")
    if task.pixels:
        raise ValueError(f"{cfg.env} observes frames: the pole's angle is read from the decoded "
                         f"observation, so only state tasks (cartpole-state) are supported")
    angles = [i for i, k in enumerate(task.physics_names) if k in ANGLE_NAMES]
    pole, pole_dot = angles[-1], angles[-1] + len(task.physics_names) // 2
    obs_angle = (task.observation_names.index("sin_phi"), task.observation_names.index("cos_phi"))
    gain = upright_lqr_gain(cfg.env, action_repeat=cfg.action_repeat)
    generator = torch.Generator().manual_seed(seed)
    env = acting_env(agent._on_model_device(agent._make_env(cfg.seed + 7000, agent.eval_len,
                                                            reset_mode="upright")), wm)

    def filtered(actor) -> TensorDictSequential:
        return TensorDictSequential(OnlineFilter(wm, agent.obs_key), actor,
                                    RecordAction(wm.config.k_init))

    def returns(played) -> list[float]:
        return [float(td["next", "reward"].sum()) for td in played]

    out: dict = {}
    torch.manual_seed(seed)
    out["lqr_return"] = returns(play_episodes(env, filtered(UprightLQR(gain, angles)),
                                              episodes=1, max_steps=agent.eval_len))[0]
    held = play_episodes(env, filtered(UprightLQR(gain, angles, noise=noise,
                                                  generator=generator)),
                         episodes=episodes, max_steps=agent.eval_len, deterministic=False)
    out["lqr_noisy_return"] = sum(returns(held)) / len(held)
    skip = wm.config.k_init + 2  # the filter's start
    z = torch.stack([td["z"] for td in held])[:, skip:]
    state = torch.stack([td["physics_state"] for td in held])[:, skip:].clone()
    state[..., angles] = _wrap(state[..., angles])
    action = torch.stack([td["action"] for td in held])[:, skip:, 0]
    w = fit_probe(z[0::2], state[0::2])
    error = apply_probe(w, z[1::2]) - state[1::2]
    scored = state[1::2].reshape(-1, state.shape[-1])
    out["probe"] = {k: {"r2": float(1 - error[..., i].pow(2).mean() / scored[:, i].var()),
                        "rmse": float(error[..., i].pow(2).mean().sqrt())}
                    for i, k in enumerate(task.physics_names)}
    w_all, lqr = fit_probe(z, state), UprightLQR(gain, angles)
    lqr_probe = lambda zz: lqr.act(apply_probe(w_all, zz))  # noqa: E731 -- the LQR on z's probe
    on_probe = TensorDictModule(lqr_probe, in_keys=["z"], out_keys=["action"])
    out["lqr_on_probe_returns"] = returns(play_episodes(env, filtered(on_probe), episodes=5,
                                                        max_steps=agent.eval_len))
    env.close()
    # the transition's one-step change of the pole angle, decoded, against the truth's
    with torch.no_grad():
        now = wm.decode(z[:, :-1])
        nxt = wm.decode(wm.transition_step(z[:, :-1], action[:, :-1, None],
                                           sample_next=False).z)
    angle_of = lambda o: torch.atan2(o[..., obs_angle[0]], o[..., obs_angle[1]])  # noqa: E731
    model_change = _wrap(angle_of(nxt) - angle_of(now)).reshape(-1)
    true_change = _wrap(state[:, 1:, pole] - state[:, :-1, pole]).reshape(-1)
    inputs = (state[:, :-1, pole].reshape(-1), state[:, :-1, pole_dot].reshape(-1),
              action[:, :-1].reshape(-1))
    out["one_step"] = {
        "true": one_step_coefficients(*inputs, true_change).tolist(),
        "model": one_step_coefficients(*inputs, model_change).tolist(),
        "error_deg": math.degrees(float((model_change - true_change).abs().mean())),
        "naive_deg": math.degrees(float(true_change.abs().mean()))}
    # imagination from one held posterior per episode
    starts = z[:, 2 * skip].reshape(-1, z.shape[-1])

    def actor(zz: torch.Tensor) -> torch.Tensor:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return agent.agent.actor(TensorDict({"z": zz}, zz.shape[:-1]))["action"]

    up = math.cos(math.radians(HELD_DEG))
    out["imagined"] = {}
    for name, policy in (("lqr_on_probe", lqr_probe), ("actor", actor)):
        for sample_next in (False, True):
            with torch.no_grad():
                rollout = wm.imagine(starts, policy, horizon, sample_next=sample_next)
                reward = agent.agent.reward_model.module(rollout.z[:, :-1], rollout.action)
                cos = wm.decode(rollout.z)[..., obs_angle[1]]
            share = (cos > up).float().mean(0)
            out["imagined"][(name, "draws" if sample_next else "mean")] = {
                "held": [float(share[min(h, horizon)]) for h in (5, 15, horizon)],
                "reward": float(reward.mean())}
    with torch.no_grad():
        value = lambda zz: agent.agent.critic(TensorDict({"z": zz}, zz.shape[:-1]))  # noqa: E731
        out["value_held"] = float(value(z.reshape(-1, z.shape[-1]))["state_value"].mean())
        own = torch.cat([td["z"].reshape(-1, z.shape[-1])
                         for td in evaluation_episodes(agent, agent.policy, 2, seed)])
        out["value_own"] = float(value(own)["state_value"].mean())
    return out


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder on a task with an upright start")
    parser.add_argument("--episodes", type=int, default=20, help="noisy-LQR held episodes")
    parser.add_argument("--noise", type=float, default=0.5, help="σ of the LQR's action noise")
    parser.add_argument("--horizon", type=int, default=30, help="imagined steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.episodes < 2 or args.horizon < 5:
        raise SystemExit("error: --episodes must be at least 2 and --horizon at least 5")
    with resumed_copy(args.run) as agent:
        try:
            r = balance_support(agent, args.episodes, args.noise, args.horizon, args.seed)
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        print(f"{args.run}: {agent.cfg.env}, d_z {agent.cfg.d_z}, at {agent.env_steps} env steps,"
              f" action repeat {agent.cfg.action_repeat}")
    print(f"LQR on the true state from the upright start: {r['lqr_return']:.1f}; with action "
          f"noise {args.noise}: {r['lqr_noisy_return']:.1f} (mean of {args.episodes})")
    for name, p in r["probe"].items():
        print(f"  probe of z near upright, {name:10s} R² {p['r2']:.3f}  RMSE {p['rmse']:.3f}")
    print("LQR on the probe of z (real env): " + ", ".join(f"{v:.0f}"
                                                          for v in r["lqr_on_probe_returns"]))
    s = r["one_step"]
    print("one-step change of the pole angle ≈ a·angle + b·velocity + c·action: truth "
          + " ".join(f"{v:.3f}" for v in s["true"]) + ", model "
          + " ".join(f"{v:.3f}" for v in s["model"])
          + f"; model error {s['error_deg']:.2f}° against naive {s['naive_deg']:.2f}°")
    for (name, mode), v in r["imagined"].items():
        held = " / ".join(f"{x:.2f}" for x in v["held"])
        print(f"imagined, {name:12s} {mode:5s}: within {HELD_DEG:.0f}° at steps 5 / 15 / "
              f"{args.horizon} {held}; reward per decision {v['reward']:.2f}")
    print(f"critic: mean V {r['value_held']:.0f} on held states, {r['value_own']:.0f} on its own "
          f"evaluation episodes")


if __name__ == "__main__":
    main()
