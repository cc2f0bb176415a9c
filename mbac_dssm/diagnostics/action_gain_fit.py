"""Which action gain do a run's own latent coordinates imply?

    python -m mbac_dssm.diagnostics action_gain_fit runs/heavy --windows 48

Reads the run's ``checkpoint.pt`` and the replay snapshot it names, filters ``--windows``
replayed windows (the run's ``--seq-len``, inside one trajectory) with the run's world model,
and prints, for each gain g of a grid, the one-step negative log-likelihood of the posterior
means z_{t+1} under the run's transition from z_t driven by g ⊙ u_t (summed over d_z, averaged
over steps). With ``--freeze transition`` the transition is the base's, so the minimum says
which motor the run's frame encoder and filter have made the data look like; the run's own g
(learnt or fixed) is printed beside it. A pendulum run's true gain on the heavy body is 0.5.
``--top DEG`` keeps only the steps from a pole within DEG of upright: the gain the transition
needs where the balance is held (a base that under-learnt the motor there wants a larger one).
"""
from __future__ import annotations

import math
from pathlib import Path

import torch

from mbac_dssm.agents.transfer import with_action_gain, world_model_of
from mbac_dssm.data import obs_key_for
from mbac_dssm.data.dataset import TRAJ_KEY
from mbac_dssm.data.memmap import read_memmap_tree
from mbac_dssm.diagnostics.common import diagnostic_parser
from mbac_dssm.modules.distributions import gaussian_nll

GRID = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0)


@torch.no_grad()
def gain_nll(model, ckpt: dict, run: Path, windows: int, seed: int = 0,
             top: float | None = None) -> tuple[dict[float, float], int]:
    """One-step NLL of the run's posterior z under its transition, for every g of the grid
    (``model``, ``ckpt``: the run's, from :func:`world_model_of`), and the steps averaged; with
    ``top`` (degrees) only the steps that leave a pole within ``top`` of upright (the replay's
    ``physics_state``)."""
    replay = ckpt["replay"]
    steps = read_memmap_tree(run / replay["folder"], replay["len"])
    seq_len = ckpt["config"]["seq_len"]
    episode = steps[TRAJ_KEY].reshape(-1)
    starts = torch.tensor([i for i in range(0, len(steps) - seq_len + 1, seq_len // 2)
                           if episode[i] == episode[i + seq_len - 1]])
    if len(starts) == 0:
        raise SystemExit(f"error: {run} holds no {seq_len}-step window inside one trajectory")
    pick = starts[torch.randperm(len(starts), generator=torch.Generator().manual_seed(seed))
                  [:windows]]
    batch = steps[pick[:, None] + torch.arange(seq_len)]
    obs_key = obs_key_for(model.config.pixels)
    u = batch["action"].float()
    z = model.filter(batch[obs_key], u, sample_latents=False).z_loc
    keep = torch.ones(z.shape[:2], dtype=torch.bool)[:, :-1]
    if top is not None:
        theta = batch["physics_state"][..., 0].float()[:, :-1]
        keep = torch.cos(theta) > math.cos(math.radians(top))
        if not keep.any():
            raise SystemExit(f"error: no replayed step within {top}° of upright in {windows} "
                             "windows (more --windows)")
    out = {}
    for g in GRID:
        gained = with_action_gain(model, torch.full((u.shape[-1],), g))
        loc, scale = gained.latent_transition(z[:, :-1], u[:, :-1])
        out[g] = float(gaussian_nll(z[:, 1:], loc, scale)[keep].mean())
    return out, int(keep.sum())


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder")
    parser.add_argument("--windows", type=int, default=48)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--top", type=float, help="only steps from a pole within this many "
                        "degrees of upright (pendulum runs; their replay keeps the true state)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    run = Path(args.run)
    model, ckpt = world_model_of(run / "checkpoint.pt")
    own = model.action_gain()
    own = None if own is None else own.detach()
    nll, steps = gain_nll(model, ckpt, run, args.windows, args.seed, args.top)
    best = min(nll, key=nll.get)
    print(f"{run}: the run's own gain "
          f"{'none (1)' if own is None else ', '.join(f'{float(g):.3f}' for g in own)}; "
          f"{steps} steps" + (f" within {args.top}° of upright" if args.top else ""))
    for g, value in nll.items():
        print(f"  g = {g:.1f}: one-step NLL of the posterior z {value:9.2f}"
              f"{'   <- best' if g == best else ''}")


if __name__ == "__main__":
    main()
