"""What a run's world model knows of the hidden state: linear probes of its filtered z on the run's
own replayed trajectories (the velocities the observations lack, above all).

    python -m mbac_dssm.diagnostics latent_probe runs/cartpole/state --trajectories 200

Reads the run's replay as its checkpoint left it (warm-up and collected trajectories, in the
order they came), filters the last ``--trajectories`` of them with the run's world model
(posterior means, every step), fits a least-squares probe z → hidden quantity on every other
trajectory and prints its R² on the others
(:func:`mbac_dssm.evaluation.metrics.linear_probe_r2`: angles as cos and sin, positions and
velocities as they are, and each angular velocity ω also as the rotating vector ω · (cos, sin) of
its angle, the way a latent space that puts the angle on a circle can hold it), leaving out each
trajectory's first ``--skip`` steps (the filter's start).

Beside the linear read it prints a k-nearest-neighbour one (:func:`~mbac_dssm.evaluation.metrics.
knn_probe_r2`: the quantity held in any smooth form), and both at each level an observation
passes (:data:`LEVELS`: the encoder's y, the measurement q_meas(z | y), the fused z), with the
measurement's share of the fusion per dimension of z: a quantity that y and the measurement hold
and z does not is lost in the fusion, where the transition's prediction outweighs the
measurement (a share near 0: that dimension runs open loop).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.diagnostics.common import diagnostic_parser, resumed_copy
from mbac_dssm.envs import get_task
from mbac_dssm.evaluation.metrics import knn_probe_r2, linear_probe_r2


def replay_trajectories(agent: MBACAgent) -> TensorDictBase:
    """The replay's trajectories as one ``[N, traj_len]`` TensorDict, oldest first.

    Raises:
        ValueError: the replay is not whole trajectories of ``traj_len`` steps in order (a
            buffer that wrapped around, or a run that changed its trajectory length).
    """
    length, n = agent.cfg.traj_len, len(agent.replay)
    if not n or n % length:
        raise ValueError(f"the replay holds {n} steps, not whole trajectories of {length}")
    trajectories = agent.replay.storage[:n].reshape(-1, length)
    episode, step = trajectories["episode"], trajectories["step"]
    if (episode != episode[:, :1]).any() or (step != step[:1]).any():
        raise ValueError("the replay's steps are not whole trajectories in order")
    return trajectories


LEVELS = ("y", "meas", "z")
"""the latents a probe reads, in the order an observation passes them: ``y`` the observation
encoder's mean, ``meas`` the measurement q_meas(z | y)'s mean, ``z`` the filter's posterior mean
(q_meas fused with the transition's prediction)"""
READS = {"linear": linear_probe_r2, "knn": knn_probe_r2}


@torch.no_grad()
def filter_levels(agent: MBACAgent, data: TensorDictBase, batch_size: int = 64
                  ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The :data:`LEVELS` of ``[N, T]`` trajectories filtered by the run's world model (means,
    deterministic), ``{level: [N, T, d]}``, and the measurement's share of the fusion per latent
    dimension, ``σ_trans² / (σ_trans² + σ_meas²)`` (the weight of q_meas's mean in the
    posterior's), its median over the steps after the first ``[d_z]``: near 0 on a dimension
    the filter runs open loop, its transition's prediction alone."""
    wm, key, device = agent.world_model, agent.obs_key, agent.cfg.device
    levels, shares = {name: [] for name in LEVELS}, []
    for i in range(0, data.shape[0], batch_size):
        part = data[i:i + batch_size].to(device)
        out = wm.filter(part.get(key), part.get("action"), sample_latents=False)
        meas_loc, meas_scale = wm.z_encoder(out.y_loc)
        for name, value in zip(LEVELS, (out.y_loc, meas_loc, out.z_loc)):
            levels[name].append(value.cpu())
        prior = out.prior_scale[:, 1:].pow(2)
        shares.append((prior / (prior + meas_scale[:, 1:].pow(2))).flatten(0, 1).cpu())
    return ({name: torch.cat(v) for name, v in levels.items()},
            torch.cat(shares).median(0).values)


def latent_probe(agent: MBACAgent, trajectories: int = 200, skip: int = 5, *,
                 levels: tuple[str, ...] = ("z",), reads: tuple[str, ...] = ("linear",)
                 ) -> dict[str, float]:
    """Validation R² of a probe from the world model's latents to each hidden quantity of the
    run's task, on the last ``trajectories`` replayed trajectories (fitted on the even ones,
    scored on the odd ones): ``{name: R²}`` for the one level and read asked for (the default:
    z, linear), else ``{"level/read/name": R²}`` for each of ``levels`` (:data:`LEVELS`) and
    ``reads`` (``linear``, ``knn``).
    """
    unknown = sorted(set(levels) - set(LEVELS)) + sorted(set(reads) - set(READS))
    if unknown:
        raise ValueError(f"unknown level or read {unknown}: levels {list(LEVELS)}, reads "
                         f"{list(READS)}")
    data = probed_trajectories(agent, trajectories)
    return probe_levels(agent, data, filter_levels(agent, data)[0], skip, levels, reads)


def probe_levels(agent: MBACAgent, data: TensorDictBase, latents: dict[str, torch.Tensor],
                 skip: int, levels: tuple[str, ...], reads: tuple[str, ...]) -> dict[str, float]:
    """:func:`latent_probe`'s R² from ``latents`` (:func:`filter_levels` of ``data``)."""
    state = data["physics_state"]
    names = list(get_task(agent.cfg.env).physics_names)
    out = {}
    for level in levels:
        lat = latents[level]
        for read in reads:
            r2 = READS[read](lat[0::2], state[0::2], lat[1::2], state[1::2], names, skip=skip,
                             rotating=True)
            out.update({f"{level}/{read}/{n}": v for n, v in r2.items()})
    if len(levels) == len(reads) == 1:
        return {key.rsplit("/", 1)[1]: v for key, v in out.items()}
    return out


def probed_trajectories(agent: MBACAgent, trajectories: int) -> TensorDictBase:
    """The replay's last ``trajectories`` trajectories (at least 2)."""
    data = replay_trajectories(agent)[-trajectories:]
    if data.shape[0] < 2:
        raise ValueError(f"need at least 2 trajectories in the replay, got {data.shape[0]}")
    return data


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder")
    parser.add_argument("--trajectories", type=int, default=200,
                        help="the last N replayed trajectories")
    parser.add_argument("--skip", type=int, default=5, help="first steps of each left out")
    args = parser.parse_args(argv)
    with resumed_copy(args.run) as agent:
        try:
            data = probed_trajectories(agent, args.trajectories)
            latents, share = filter_levels(agent, data)  # once for every level, read and share
            r2 = probe_levels(agent, data, latents, args.skip, LEVELS, tuple(READS))
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        print(f"{args.run}: {agent.cfg.env}, d_z {agent.cfg.d_z}, at {agent.env_steps} env steps "
              f"(the last {args.trajectories} replayed trajectories, half fitted, half scored)")
    columns = [(level, read) for level in LEVELS for read in READS]
    print(f"  {'R²':22s}" + "".join(f"{level + ' ' + read:>12s}" for level, read in columns))
    for name in dict.fromkeys(key.rsplit("/", 1)[1] for key in r2):
        print(f"  {name:22s}" + "".join(f"{r2[f'{level}/{read}/{name}']:12.3f}"
                                         for level, read in columns))
    print("  the measurement's share of the fusion per dimension of z (median): "
          + " ".join(f"{v:.3f}" for v in share.tolist()))


if __name__ == "__main__":
    main()
