"""Where a pendulum-state MBAC policy earns and loses its reward, and what its model knows there.

    python -m mbac_dssm.diagnostics policy_bands runs/mbac-state --episodes 3

Plays the run's deterministic policy (the filter and the actor, the evaluation's episodes) from
DMC's start on the standard episode and prints, per episode, every 10th decision's reward over
the next 10 decisions, mean |action| and the observation (cos θ, sin θ; θ = 0 upright), then,
pooled over the episodes, the actor's mean |loc| (before the tanh), mean |action| and the share
of saturated actions in bands of cos θ. A policy that swings up and then drifts out of the 8°
band and falls shows rewarded stretches separated by saturated stretches at cos θ in
[0.9, 0.99). Then, by the same bands, what the run's world model knows in those episodes
(:func:`~mbac_dssm.evaluation.metrics.pendulum_model_accuracy`: the filter's angle error, the
one-step and ``--horizon``-decision open-loop errors, the falls it predicts against the true
ones, the motor's effect it believes against the simulator's). Reads ``checkpoint.pt`` only (a
copy of the folder: the run is not changed and may still be training).
"""
from __future__ import annotations

import torch

from mbac_dssm.diagnostics.common import diagnostic_parser, evaluation_episodes, resumed_copy
from mbac_dssm.evaluation.metrics import pendulum_action_effect, pendulum_model_accuracy

BANDS = ((-1.0, 0.0), (0.0, 0.9), (0.9, 0.97), (0.97, 0.99), (0.99, 1.01))


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder on pendulum-state")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=10,
                        help="decisions of the open-loop predictions (default: 10)")
    args = parser.parse_args(argv)
    with resumed_copy(args.run) as agent:
        if agent.obs_key != "observation":
            raise SystemExit("error: policy_bands reads the state observation (cos θ, sin θ)")
        episodes = evaluation_episodes(agent, agent.policy, args.episodes, args.seed)
    for i, td in enumerate(episodes):
        obs, act = td["observation"], td["action"].squeeze(-1)
        reward = td["next", "reward"].squeeze(-1)
        print(f"episode {i}: return {float(reward.sum()):.1f}")
        for s in range(0, reward.shape[0], 10):
            print(f"  {s:3d}: reward {float(reward[s:s + 10].sum()):5.1f}  "
                  f"|a| {float(act[s:s + 10].abs().mean()):.2f}  "
                  f"obs {float(obs[s, 0]):+.2f} {float(obs[s, 1]):+.2f}")
    td = torch.cat(episodes)
    cos, loc = td["observation"][:, 0], td["loc"].squeeze(-1)
    act = td["action"].squeeze(-1)
    print("cos θ band      decisions  |loc|  |a|   share |a| > 0.95")
    for low, high in BANDS:
        m = (cos >= low) & (cos < high)
        if m.any():
            saturated = float((act[m].abs() > 0.95).float().mean())
            print(f"[{low:+.2f}, {high:+.2f})  {int(m.sum()):9d}  "
                  f"{float(loc[m].abs().mean()):5.2f}  {float(act[m].abs().mean()):.2f}  "
                  f"{saturated:.2f}")
    horizon, effect = args.horizon, 3  # decisions: open-loop errors, the motor's effect
    print(f"the world model in these episodes (errors in degrees; open loop {horizon} decisions "
          f"with the actions taken; exits: the pole leaves 12° within {horizon} decisions)")
    print("cos θ band      decisions  filter angle  one-step Δθ  open loop  exits  predicted"
          "  action effect")
    for row in pendulum_model_accuracy(agent.world_model, episodes, horizon=horizon,
                                       effect_horizon=effect):
        low, high = row["band"]
        print(f"[{low:+.2f}, {high:+.2f})  {row['n']:9d}  {row['angle_err']:12.2f}  "
              f"{row['step_err']:11.2f}  {row['open_loop_err']:9.2f}  {row['exits']:5d}  "
              f"{row['exits_predicted']:9d}  {row['action_effect']:13.2f}")
    truth = pendulum_action_effect(effect, agent.cfg.action_repeat)
    print(f"action effect: the angle after {effect} decisions of torque +1 against -1, in the "
          f"model (above) and in the simulator from upright at rest: {truth:.2f}°")


if __name__ == "__main__":
    main()
