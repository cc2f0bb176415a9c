"""Does a transferred pendulum agent's latent space mean what its base's does?

    python benchmarks/transfer_alignment.py runs/curriculum/pixels --episodes 8

Reads the run's ``checkpoint.pt`` and its base (the run's ``--init-from`` checkpoint, or
``--base``), plays ``--episodes`` random-action episodes of ``--steps`` decisions from random
states (uniform angle and velocity) in the run's env, filters them with both models (the base
reads the true cos θ, sin θ) and prints :func:`mbac_dssm.evaluation.metrics.latent_alignment`:
how well the run's z equals the base's (an actor, critic and reward model carried over from the
base act correctly only there), the best affine map's R², and the angle the base's decoder reads
from either z.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import mbac_dssm  # noqa: F401,I001 -- first: picks MuJoCo's GL backend
import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.envs import make_env
from mbac_dssm.evaluation.metrics import latent_alignment
from mbac_dssm.modules.world_model import MultiLevelDVBF, WorldModelConfig


def load_world_model(path: str | Path) -> tuple[MultiLevelDVBF, dict]:
    ckpt = load_checkpoint(path)
    model = MultiLevelDVBF(WorldModelConfig.from_dict(ckpt["world_model_config"]))
    model.load_state_dict(ckpt["world_model"])
    return model.eval(), ckpt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="an MBAC run folder (or checkpoint) on a pendulum task")
    parser.add_argument("--base", help="the base checkpoint (default: the run's --init-from)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100, help="decisions per episode")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    path = Path(args.run)
    model, ckpt = load_world_model(path / "checkpoint.pt" if path.is_dir() else path)
    cfg = ckpt["config"]
    base_path = args.base or cfg.get("init_from")
    if not base_path:
        raise SystemExit("error: the run names no base (--init-from); pass --base")
    base, _ = load_world_model(base_path)
    env = make_env(cfg["env"], action_repeat=cfg.get("action_repeat"), max_steps=args.steps,
                   seed=args.seed, reset_mode="random")
    torch.manual_seed(args.seed)
    episodes = torch.stack([env.rollout(args.steps) for _ in range(args.episodes)])
    env.close()
    obs_key = "pixels" if "pixels" in episodes.keys() else "observation"
    out = latent_alignment(model, base, episodes, obs_key)
    print(f"{args.run} against {base_path} ({args.episodes} random-action episodes of "
          f"{args.steps} decisions from random states)")
    print(f"  z = z_base as is (identity R²): {out['identity_r2']:.3f}")
    print(f"  best affine map z → z_base, R²: {out['linear_r2']:.3f}")
    print(f"  angle read by the base's decoder, mean |error|: {out['angle_err']:.1f}° from z, "
          f"{out['base_angle_err']:.1f}° from z_base")


if __name__ == "__main__":
    main()
