"""Where a pendulum MBAC policy earns and loses its reward: a timeline of evaluation episodes and
its actions by angle band.

    python benchmarks/policy_bands.py runs/mbac-state --episodes 3

Plays the run's deterministic policy (the filter and the actor, as the evaluation does) from
DMC's start on the standard episode and prints, per episode, every 10th decision's reward over
the next 10 decisions, mean |action| and the observation (cos θ, sin θ; θ = 0 upright), then,
pooled over the episodes, the actor's mean |loc| (before the tanh), mean |action| and the share
of saturated actions in bands of cos θ. A policy that swings up and then drifts out of the 8°
band and falls shows rewarded stretches separated by saturated stretches at cos θ in
[0.9, 0.99). Reads ``checkpoint.pt`` only (the run is not changed; copy the folder first if it
is still training).
"""
from __future__ import annotations

import argparse
import shutil
import tempfile

import mbac_dssm  # noqa: F401,I001 -- first: picks MuJoCo's GL backend
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.evaluation.metrics import pendulum_action_effect, pendulum_model_accuracy

BANDS = ((-1.0, 0.0), (0.0, 0.9), (0.9, 0.97), (0.97, 0.99), (0.99, 1.01))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="an MBAC run folder on pendulum-state")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=10,
                        help="decisions of the open-loop predictions (default: 10)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:  # resume reads (and tidies) a folder: a copy
        shutil.copytree(args.run, f"{tmp}/run", ignore=shutil.ignore_patterns(".replay-live"))
        agent = MBACAgent.resume(f"{tmp}/run")
        if agent.obs_key != "observation":
            raise SystemExit("error: policy_bands reads the state observation (cos θ, sin θ)")
        torch.manual_seed(args.seed)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            episodes = [agent.eval_env.rollout(agent.eval_len, policy=agent.policy)
                        for _ in range(args.episodes)]
        agent.close()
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
            print(f"[{low:+.2f}, {high:+.2f})  {int(m.sum()):9d}  {float(loc[m].abs().mean()):5.2f}  "
                  f"{float(act[m].abs().mean()):.2f}  {float((act[m].abs() > 0.95).float().mean()):.2f}")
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
    print(f"action effect: the angle after {effect} decisions of torque +1 against -1, in the model "
          f"(above) and in the simulator from upright at rest: {truth:.2f}°")


if __name__ == "__main__":
    main()
