"""Does imagination stay where the world model was trained? Diagnostics of MBAC runs.

    python -m mbac_dssm.diagnostics imagination_support runs/mbac-pix runs/mbac-pix-bu

For each MBAC run folder (read from a copy, so a run may still be training), on windows replayed
from its own buffer:

* the transition's one-step error ``‖μ_trans(z_t, u_t) − z_{t+1}‖`` between filtered posterior
  means, as a ratio to the naive predictor ``z_{t+1} ≈ z_t`` (< 1: the transition predicts);
* the share of imagined latents outside the box of the batch's posterior latents (widened by
  10 % of its span per dimension) after 1, 5 and H steps, for the actor's actions (the
  actor-critic loss's own imagination, ``ImaginedActorCriticLoss.imagine``) and for uniformly
  random ones (``MultiLevelDVBF.imagine``);
* the mean reward per decision: observed in the batch, predicted on the posterior latents, and
  predicted along the actor's imagined rollouts; the critic's mean value on posterior latents
  against the largest possible one, ``r_max / (1 − γ)``.

A transition that does not predict lets imagined latents leave the data in one step; the actor
then optimises what the reward model and critic extrapolate there (docs/results.md, "REWO's
initial phase through the means").
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.diagnostics.common import diagnostic_parser, resumed_copy


def outside_share(z: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> float:
    margin = 0.1 * (high - low)
    return float(((z < low - margin) | (z > high + margin)).any(-1).float().mean())


@torch.no_grad()
def diagnose(run: MBACAgent, starts: int, batches: int) -> dict:
    wm, d_z = run.world_model, run.cfg.d_z
    rows = []
    for _ in range(batches):
        batch = run.loader.sample()
        u = batch.get("action")
        z = wm.filter(batch.get(run.obs_key), u, sample_latents=False).z_loc
        flat = z.reshape(-1, d_z)
        low, high = flat.min(0).values, flat.max(0).values
        pred = wm.transition_step(z[:, :-1].reshape(-1, d_z), u[:, :-1].reshape(-1, u.shape[-1]),
                                  sample_next=False)[0]
        target = z[:, 1:].reshape(-1, d_z)
        err = (pred - target).norm(dim=-1).mean()
        naive = (z[:, :-1].reshape(-1, d_z) - target).norm(dim=-1).mean()
        pick = torch.randperm(flat.shape[0])[:starts]
        traj = run.ac_trainer.loss.imagine(TensorDict(z=flat[pick], batch_size=[len(pick)]))
        actor_z = traj.get(("next", "z"))
        random_z = wm.imagine(flat[pick], lambda zz: torch.rand(len(zz), u.shape[-1]) * 2 - 1,
                              run.cfg.horizon).z[:, 1:]
        steps = sorted({0, 4, run.cfg.horizon - 1})
        r_post = run.agent.reward_model(TensorDict(z=flat, action=u.reshape(-1, u.shape[-1]),
                                                   batch_size=[flat.shape[0]]))["reward"]
        value = run.agent.critic(TensorDict(z=flat, batch_size=[flat.shape[0]]))["state_value"]
        rows.append({
            "one_step_error_ratio": float(err / naive),
            **{f"outside_actor_h{s + 1}": outside_share(actor_z[:, s], low, high) for s in steps},
            **{f"outside_random_h{s + 1}": outside_share(random_z[:, s], low, high)
               for s in steps},
            "reward_observed": float(batch.get(("next", "reward")).mean()),
            "reward_model_posterior": float(r_post.mean()),
            "reward_model_imagined": float(traj.get(("next", "reward")).mean()),
            "value_posterior": float(value.mean()),
        })
    out = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}
    out["value_bound"] = run.cfg.action_repeat / (1.0 - run.cfg.gamma)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("runs", nargs="+", help="MBAC run folders")
    parser.add_argument("--starts", type=int, default=256, help="imagination starts per batch")
    parser.add_argument("--batches", type=int, default=4, help="replayed batches per run")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for folder in args.runs:
        torch.manual_seed(0)
        with resumed_copy(folder, progress=False) as run:
            d = diagnose(run, args.starts, args.batches)
        actor = " / ".join(f"{v:.2f}" for k, v in d.items() if k.startswith("outside_actor"))
        rand = " / ".join(f"{v:.2f}" for k, v in d.items() if k.startswith("outside_random"))
        print(f"{folder}\n  one-step error / naive {d['one_step_error_ratio']:.3f}"
              f"\n  outside the data after 1 / 5 / H steps: actor {actor}, random actions {rand}"
              f"\n  reward per decision: observed {d['reward_observed']:.3f}, model on posterior "
              f"{d['reward_model_posterior']:.3f}, model along imagination "
              f"{d['reward_model_imagined']:.3f}"
              f"\n  critic on posterior {d['value_posterior']:.1f} (largest possible "
              f"{d['value_bound']:.0f})")


if __name__ == "__main__":
    main()
