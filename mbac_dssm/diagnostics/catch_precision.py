"""Where the catch is decided, does a transferred run's filter read the pole as its base's does?

    python -m mbac_dssm.diagnostics catch_precision runs/curriculum/pixels --episodes 10

Plays the run's deterministic policy from DMC's start (the evaluation's episodes), filters them
with the run's world model (its own observations, e.g. frames) and with its state base's (the
true cos θ, sin θ; the base is the run's ``--init-from``, followed to the state model, or
``--base``), and prints :func:`mbac_dssm.evaluation.metrics.precision_by_band` in bands of cos θ:
the angle and angular velocity each z carries, and how far the base's actor moves when it reads
the run's z instead of its own (``a_base(z) − a_base(z_base)``), beside the run's actor on its z.
A base actor that is near bang-bang at the top flips on a filter error of a degree or two there,
so a large gap in the upright band says the carried-over actor cannot act on the run's z as it is
and must relearn the catch. The base must be an MBAC run (its actor is read).
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.agents.transfer import state_base_of
from mbac_dssm.diagnostics.common import diagnostic_parser, evaluation_episodes, resumed_copy
from mbac_dssm.evaluation.metrics import observed_angle, precision_by_band, state_observation


def deterministic(actor):
    """``z ↦`` the actor's deterministic action."""
    def act(z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(TensorDict({actor.in_keys[0]: z}, batch_size=z.shape[:1])).get("action")
    return act


def base_actor(actor, base_ckpt: dict):
    """A copy of the run's ``actor`` with the base checkpoint's actor weights."""
    state = base_ckpt.get("agent")
    if state is None:
        raise SystemExit("error: the base is not an MBAC run (its checkpoint has no actor)")
    own = {k[len("actor."):]: v for k, v in state.items() if k.startswith("actor.")}
    twin = copy.deepcopy(actor)
    twin.load_state_dict(own)
    return twin


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="a transferred MBAC run folder on a pendulum task")
    parser.add_argument("--base", help="the base MBAC checkpoint (default: the run's "
                        "--init-from, followed to its state model)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    with resumed_copy(args.run) as agent:
        if not agent.cfg.env.startswith("pendulum"):
            raise SystemExit(f"error: catch_precision reads a pendulum's state, not "
                             f"{agent.cfg.env}")
        try:
            base_model, base_ckpt = state_base_of(args.run, agent.cfg.init_from, args.base,
                                                  gain=agent.world_model.action_gain())
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        played = torch.stack(evaluation_episodes(agent, agent.policy, args.episodes, args.seed))
        physics, action = played.get("physics_state"), played.get("action")
        k = agent.world_model.config.k_init
        with torch.no_grad():
            z = agent.world_model.filter(played.get(agent.obs_key), action,
                                         sample_latents=False).z_loc
            z_base = base_model.filter(state_observation(physics, "pendulum"), action,
                                       sample_latents=False).z_loc
        flat = lambda x: x[:, k:].flatten(0, 1)  # noqa: E731 (the filters' start left out)
        rows = precision_by_band(
            flat(physics[..., 0]).float(), flat(physics[..., 1]).float(), flat(z), flat(z_base),
            lambda zz: observed_angle(base_model.decode(zz), "pendulum"),
            deterministic(agent.agent.actor), deterministic(base_actor(agent.agent.actor,
                                                                       base_ckpt)))
    print(f"{args.run}: {args.episodes} episodes of its policy from DMC's start (seed "
          f"{args.seed}), steps after the filter's first {k}")
    print(f"{'cos θ band':>16} {'steps':>6} {'angle err z / z_base':>22} "
          f"{'ω err z / z_base':>20} {'|a_base(z) − a_base(z_base)|':>30} "
          f"{'|a_run(z) − a_base(z_base)|':>29}")
    for r in rows:
        band = f"[{r['cos_band'][0]:+.2f}, {r['cos_band'][1]:+.2f})"
        if not r["steps"]:
            print(f"{band:>16} {0:>6}")
            continue
        print(f"{band:>16} {r['steps']:>6} {r['angle_err_z']:>9.2f}° / {r['angle_err_z_base']:.2f}°"
              f" {r['omega_err_z']:>10.3f} / {r['omega_err_z_base']:.3f}"
              f" {r['action_gap_base']:>30.3f} {r['action_gap_run']:>29.3f}")


if __name__ == "__main__":
    main()
