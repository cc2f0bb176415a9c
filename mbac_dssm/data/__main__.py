"""``python -m mbac_dssm.data collect|show``: build and look at sequence datasets."""
from __future__ import annotations

import argparse
import sys

from mbac_dssm.envs import ENV_NAMES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mbac_dssm.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="collect random-action trajectories (thesis §4.1.2)")
    c.add_argument("--env", required=True, choices=ENV_NAMES)
    c.add_argument("--episodes", type=int, required=True, help="number of trajectories")
    c.add_argument("--steps", type=int, required=True, help="decisions per trajectory")
    c.add_argument("--out", required=True, help="dataset folder to create")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of episodes held out for validation")
    c.add_argument("--image-size", type=int, default=32, help="frame side (pixel envs): 32 or 64")
    c.add_argument("--action-repeat", type=int, default=None,
                   help="control steps per decision (default: the env's)")
    c.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    s = sub.add_parser("show", help="save a picture of a few trajectories")
    s.add_argument("dir", help="dataset folder")
    s.add_argument("--out", required=True, help="PNG to write")
    s.add_argument("--episodes", type=int, default=4)
    s.add_argument("--split", default="train", choices=("train", "val"))
    args = parser.parse_args(argv)

    if args.command == "collect":
        from mbac_dssm.data.collect import collect_dataset
        try:
            ds = collect_dataset(args.env, args.episodes, args.steps, args.out, seed=args.seed,
                                 val_fraction=args.val_fraction, image_size=args.image_size,
                                 action_repeat=args.action_repeat, overwrite=args.overwrite)
        except (FileExistsError, ValueError) as error:
            parser.exit(2, f"error: {error}\n")
        print(ds)
    else:
        from mbac_dssm.data.show import show_dataset
        try:
            print(show_dataset(args.dir, args.out, episodes=args.episodes, split=args.split))
        except (FileNotFoundError, ValueError) as error:
            parser.exit(2, f"error: {error}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
