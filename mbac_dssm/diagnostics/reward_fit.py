"""Does a run's reward model find the rewarded steps in its z? Its own fit against fresh ones.

    python -m mbac_dssm.diagnostics reward_fit runs/mbac-pix --batches 60 --steps 3000
    python -m mbac_dssm.diagnostics reward_fit runs/mbac-pix --shares 0.5 0.2 0.05

Filters replayed batches of an MBAC run (its world model's posterior means, as the actor-critic
reads them), keeps the first half of the batches to fit on and the second half to score on, and
prints for the run's own reward model, then for fresh copies of it (the same widths and bound,
new weights) fitted on the first half with the run's loss balanced at each ``--shares`` (the
rewarded steps' share of the loss) and plain (:class:`~mbac_dssm.objectives.RewardModelLoss`),
on the scored half:

* the mean prediction on the unrewarded steps (the truth is 0) and on the rewarded ones (beside
  their true mean);
* the AUC of the prediction for "this step is rewarded" (1: every rewarded step above every
  other; 0.5: chance) and the mean squared error.

A model with a high AUC knows where the reward is in z; its mean on the unrewarded steps is the
floor that the critic sums over every imagined step (a floor f per decision is worth up to
f / (1 − γ)): on a sparse reward a floor near the true mean reward hides the top from the critic.
A fresh fit with a low AUC says z does not hold what tells the rewarded steps apart; a share
whose fit keeps the AUC with a floor nearer the true mean is a candidate for the run's
``--reward-balance-share``.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.diagnostics.common import diagnostic_parser, resumed_copy
from mbac_dssm.objectives.reward import RewardModelLoss


def auc(score: torch.Tensor, positive: torch.Tensor) -> float:
    """The probability that a random positive scores above a random negative (ties count half);
    NaN without both."""
    pos, neg = score[positive], score[~positive]
    if not len(pos) or not len(neg):
        return float("nan")
    # 0-based ranks, a tied group's the mean of its places
    _, inverse, counts = torch.unique(torch.cat([pos, neg]), return_inverse=True,
                                      return_counts=True)
    rank = ((counts.cumsum(0) - counts) + (counts - 1) / 2).double()[inverse]
    n_pos, n_neg = len(pos), len(neg)
    return float((rank[:n_pos].sum() - n_pos * (n_pos - 1) / 2) / (n_pos * n_neg))


@torch.no_grad()
def replayed_latents(run: MBACAgent, batches: int) -> TensorDict:
    """``batches`` replayed batches filtered by the run's world model: the posterior means
    ``z``, the ``action`` and the observed ``reward``, one flat row a step, batch after batch."""
    rows = []
    for _ in range(batches):
        batch = run.loader.sample()
        u = batch.get("action")
        z = run.world_model.filter(batch.get(run.obs_key), u, sample_latents=False).z_loc
        rows.append(TensorDict(z=z.reshape(-1, z.shape[-1]), action=u.reshape(-1, u.shape[-1]),
                               reward=batch.get(("next", "reward")).reshape(-1, 1),
                               batch_size=[z.shape[0] * z.shape[1]]))
    return torch.cat(rows)


@torch.no_grad()
def score(model: TensorDictModule, data: TensorDict) -> dict[str, float]:
    """The floor, the rewarded steps' mean prediction, AUC and MSE of ``model`` on ``data``."""
    pred = model(data.select("z", "action").clone()).get("reward")
    target = data.get("reward")
    positive = (target > 0).reshape(-1)
    p = pred.reshape(-1)
    return {"unrewarded": float(p[~positive].mean()) if (~positive).any() else float("nan"),
            "rewarded": float(p[positive].mean()) if positive.any() else float("nan"),
            "rewarded_true": float(target.reshape(-1)[positive].mean()) if positive.any()
            else float("nan"),
            "auc": auc(p, positive), "mse": float((pred - target).pow(2).mean())}


def fresh_fit(model: TensorDictModule, data: TensorDict, *, share: float | None, steps: int,
              batch_size: int = 1024, lr: float = 3e-4) -> TensorDictModule:
    """A copy of ``model`` with new weights, fitted by Adam on ``data`` with the run's reward
    loss for ``steps`` minibatches: balanced with the rewarded steps' ``share`` of it, or plain
    (``None``)."""
    fresh = copy.deepcopy(model)
    for module in fresh.modules():
        if module is not fresh and hasattr(module, "reset_parameters"):
            module.reset_parameters()
    fresh.requires_grad_(True)
    loss = (RewardModelLoss(fresh) if share is None else
            RewardModelLoss(fresh, balance=True, rewarded_share=share))
    opt = torch.optim.Adam(fresh.parameters(), lr=lr)
    for _ in range(steps):
        pick = data[torch.randint(0, len(data), (batch_size,))]
        td = TensorDict({("posterior", "z"): pick.get("z"), "action": pick.get("action"),
                         ("next", "reward"): pick.get("reward")}, batch_size=pick.batch_size)
        value = loss(td).get("loss_reward")
        opt.zero_grad()
        value.backward()
        opt.step()
    return fresh


def reward_fit(run: MBACAgent, batches: int, steps: int,
               shares: tuple[float, ...] = (0.5,)) -> dict[str, dict[str, float]]:
    """The run's reward model and fresh fits (``"share S"`` balanced with the rewarded steps'
    share ``S``, and ``"plain"``), scored on the held-out half."""
    data = replayed_latents(run, batches)
    half = (batches // 2) * (len(data) // batches)
    fit, held = data[:half], data[half:]
    out = {"run": score(run.agent.reward_model, held)}
    for share in (*shares, None):
        fresh = fresh_fit(run.agent.reward_model, fit, share=share, steps=steps)
        out["plain" if share is None else f"share {share:g}"] = score(fresh, held)
    out["data"] = {"steps": float(len(data)),
                   "rewarded_share": float((data.get("reward") > 0).float().mean()),
                   "mean_reward": float(data.get("reward").mean())}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder")
    parser.add_argument("--batches", type=int, default=60,
                        help="replayed batches (half fitted on, half scored on; at least 2)")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps of each fresh fit")
    parser.add_argument("--shares", type=float, nargs="+", default=[0.5],
                        help="the rewarded steps' shares of the balanced fresh fits, in (0, 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.batches < 2 or args.steps < 0:
        parser.error("--batches must be at least 2 and --steps at least 0")
    if not all(0.0 < s < 1.0 for s in args.shares):
        parser.error(f"--shares must lie in (0, 1), got {args.shares}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    with resumed_copy(args.run, progress=False) as run:
        result = reward_fit(run, args.batches, args.steps, tuple(args.shares))
    d = result.pop("data")
    print(f"{args.run}: {d['steps']:.0f} replayed steps, {100 * d['rewarded_share']:.2f} % "
          f"rewarded, mean reward {d['mean_reward']:.4f} per decision")
    print(f"{'reward model':<22} {'unrewarded':>10} {'rewarded (true)':>18} {'AUC':>6} {'MSE':>8}")
    for key, s in result.items():
        name = "the run's" if key == "run" else f"fresh, {key}"
        print(f"{name:<22} {s['unrewarded']:>10.3f} {s['rewarded']:>9.3f} "
              f"({s['rewarded_true']:>5.2f}) {s['auc']:>6.3f} {s['mse']:>8.4f}")


if __name__ == "__main__":
    main()
