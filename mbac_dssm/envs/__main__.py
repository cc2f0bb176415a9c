"""``python -m mbac_dssm.envs gallery --out PNG``: the pixel tasks side by side, same states."""
from __future__ import annotations

import argparse
import sys

import numpy as np


def gallery(out: str, angles=(0.0, 0.8, 1.6, 2.4, 3.14, -2.0, -1.0)) -> str:
    """Render both pixel pendulums at both sizes at the same ``angles``; save a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbac_dssm.envs import make_env

    rows = [(name, size) for name in ("pendulum-pixels", "pendulum-pixels-heavy")
            for size in (32, 64)]
    fig, axes = plt.subplots(len(rows), len(angles), figsize=(1.3 * len(angles), 1.45 * len(rows)),
                             squeeze=False)
    for i, (name, size) in enumerate(rows):
        env = make_env(name, image_size=size, seed=0)
        env.reset()
        for j, theta in enumerate(angles):
            env.sim.physics.data.qpos[0] = theta
            env.sim.physics.forward()
            axes[i, j].imshow(np.transpose(env.sim.pixels(), (1, 2, 0)))
            axes[i, j].set_xticks([]), axes[i, j].set_yticks([])
            if i == 0:
                axes[i, j].set_title(f"θ={theta:+.1f}", fontsize=8)
        axes[i, 0].set_ylabel(f"{name.replace('pendulum-', '')}\n{size}×{size}", fontsize=7)
        env.close()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mbac_dssm.envs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("gallery", help="frames of the pixel tasks at the same angles")
    g.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    print(gallery(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
