"""What return can a controller that knows the pendulum earn? The ceiling of the agents' returns.

    python -m mbac_dssm.diagnostics swingup_reference
    python -m mbac_dssm.diagnostics swingup_reference --mass-scales 2 --episodes 20 \\
        --kp 10 20 --kd 2

On the light and the heavy pole,
:class:`~mbac_dssm.evaluation.reference.SwingUpController` on the simulator's true state, one
action per decision like the agents (action repeat 4, DMC's start and reward, the standard
1000-env-step episode): an energy pump a = sign(ω) below the catch angle while the energy is
under ``E*``, a saturated PD law within the catch angle of upright. Its gains
(k_p, k_d, the catch angle, E*) are chosen per pole on a grid by the mean return over
``--tune-episodes`` episodes of one seed, then evaluated on ``--episodes`` episodes of another,
so the figure is not fitted to the episodes it reports. Per pole it prints the evaluation
return (mean ± std, min, max) and the decisions until the pole is within DMC's 8° for good: the
swing-up time that bounds the return (the reward is 1 per control step within 8°; an episode
is 250 decisions). The heavy pole is ``pendulum-state`` with ``mass_scale=2``, the dynamics of
``pendulum-pixels-heavy`` without its frames: the bob's mass and inertia doubled, so the motor's
angular acceleration halves and the pump needs more swings.
"""
from __future__ import annotations

import itertools
import math

import torch
from tqdm import tqdm

from mbac_dssm.diagnostics.common import diagnostic_parser
from mbac_dssm.envs import make_env
from mbac_dssm.evaluation.reference import SwingUpController, play


def tune(mass_scale: float, grid: dict, episodes: int, seed: int) -> tuple[dict, float]:
    """The grid's gains with the best mean return over ``episodes`` episodes of ``seed``."""
    env = make_env("pendulum-state", mass_scale=mass_scale, seed=seed)
    best, best_return = None, -math.inf
    combos = list(itertools.product(*grid.values()))
    for values in tqdm(combos, desc=f"tuning, mass ×{mass_scale:g}", leave=False):
        gains = dict(zip(grid, values))
        env.set_seed(seed)
        mean = sum(play(env, SwingUpController(**gains), episodes)[0]) / episodes
        if mean > best_return:
            best, best_return = gains, mean
    env.close()
    return best, best_return


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("--mass-scales", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--tune-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (tuning: seed+1)")
    parser.add_argument("--kp", type=float, nargs="+", default=[5.0, 10.0, 20.0])
    parser.add_argument("--kd", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--catch-deg", type=float, nargs="+", default=[20.0, 35.0])
    parser.add_argument("--energy-target", type=float, nargs="+", default=[1.0, 1.1])
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.tune_episodes < 1:
        parser.error("--episodes and --tune-episodes must be at least 1")
    grid = {"kp": args.kp, "kd": args.kd, "catch_deg": args.catch_deg,
            "energy_target": args.energy_target}
    torch.set_num_threads(1)
    rows = ["| pole | gains (k_p, k_d, catch, E*) | tuning mean | return: mean ± std [min, max] "
            "| decisions to stay within 8°: mean [min, max] of 250 |", "|---|---|---|---|---|"]
    for mass in args.mass_scales:
        gains, tuned = tune(mass, grid, args.tune_episodes, args.seed + 1)
        env = make_env("pendulum-state", mass_scale=mass, seed=args.seed)
        returns, times = play(env, SwingUpController(**gains), args.episodes)
        env.close()
        r = torch.tensor(returns)
        rows.append(f"| mass ×{mass:g} | {gains['kp']:g}, {gains['kd']:g}, "
                    f"{gains['catch_deg']:g}°, {gains['energy_target']:g} | {tuned:.1f} | "
                    f"{r.mean():.1f} ± {r.std():.1f} [{r.min():.0f}, {r.max():.0f}] | "
                    f"{sum(times) / len(times):.0f} [{min(times)}, {max(times)}] |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
