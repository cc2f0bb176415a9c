"""``python -m mbac_dssm.envs gallery [--domain cartpole] --out PNG``: a domain's pixel tasks
side by side, same states."""
from __future__ import annotations

import argparse
import sys

import numpy as np

PENDULUM_ANGLES = (0.0, 0.8, 1.6, 2.4, 3.14, -2.0, -1.0)
CARTPOLE_ANGLES = (0.0, 0.8, 1.6, 2.4, 3.14, -2.4, -1.6, -0.8)
CARTPOLE_POSITIONS = (-1.8, 0.0, 1.8)
"""the rail's ends and its middle"""


def _rows(domain: str) -> list[tuple[str, int, float | None, str]]:
    """(task, frame size, cart position or None, row label) for each row of the gallery."""
    if domain == "pendulum":
        return [(name, size, None, f"{name.replace('pendulum-', '')}\n{size}×{size}")
                for name in ("pendulum-pixels", "pendulum-pixels-heavy") for size in (32, 64)]
    return [("cartpole-pixels", size, x, f"x={x:+.1f}\n{size}×{size}")
            for size in (32, 64) for x in CARTPOLE_POSITIONS]


def gallery(out: str, domain: str = "pendulum", angles=None) -> str:
    """Render a domain's pixel tasks at both sizes at the same ``angles``; save a PNG.

    Pendulum: both pixel pendulums, angle θ. Cart-pole: ``cartpole-pixels`` with the cart at the
    rail's ends and its middle, pole angle φ. Angles are 0 upright.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbac_dssm.envs import make_env

    if domain not in ("pendulum", "cartpole"):
        raise ValueError(f"domain={domain!r}; choose 'pendulum' or 'cartpole'")
    if angles is None:
        angles = PENDULUM_ANGLES if domain == "pendulum" else CARTPOLE_ANGLES
    symbol = "θ" if domain == "pendulum" else "φ"
    rows = _rows(domain)
    fig, axes = plt.subplots(len(rows), len(angles), figsize=(1.3 * len(angles), 1.45 * len(rows)),
                             squeeze=False)
    for i, (name, size, cart_pos, label) in enumerate(rows):
        env = make_env(name, image_size=size, seed=0)
        env.reset()
        qpos = env.sim.physics.data.qpos  # the angle is the last position in both domains
        for j, angle in enumerate(angles):
            qpos[-1] = angle
            if cart_pos is not None:
                qpos[0] = cart_pos
            env.sim.physics.forward()
            axes[i, j].imshow(np.transpose(env.sim.pixels(), (1, 2, 0)))
            axes[i, j].set_xticks([]), axes[i, j].set_yticks([])
            if i == 0:
                axes[i, j].set_title(f"{symbol}={angle:+.1f}", fontsize=8)
        axes[i, 0].set_ylabel(label, fontsize=7)
        env.close()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mbac_dssm.envs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("gallery", help="frames of a domain's pixel tasks at the same angles")
    g.add_argument("--out", required=True)
    g.add_argument("--domain", choices=("pendulum", "cartpole"), default="pendulum",
                   help="pendulum: both pixel pendulums; cartpole: cartpole-pixels at the rail's "
                        "ends and middle")
    args = parser.parse_args(argv)
    print(gallery(args.out, domain=args.domain))
    return 0


if __name__ == "__main__":
    sys.exit(main())
