"""How precisely a frame holds the pole's angle: a ridge probe from pixels to the angle, per band.

For each pixel task and frame size, the pole is posed at random angles within a band (±8° about
upright, about horizontal and about hanging; the cart-pole's cart at the rail's middle), the
frames are rendered by the task's own renderer, and a linear (ridge) map from the frame's pixels
to the angle is fitted on 400 frames and scored on 200 others: its mean absolute error, beside the
naive predictor's (the band's mean angle) and the ratio of the two. It bounds what the frames
themselves lose: a learnt encoder that reads the pole more coarsely than the probe loses it in
the model, not in the frames.

    MUJOCO_GL=egl .venv/bin/python benchmarks/frame_angle_probe.py [--envs pendulum-pixels
        cartpole-pixels] [--sizes 32 64]
"""
from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

BANDS = {"upright": 0.0, "horizontal": 90.0, "hanging": 180.0}
HALF_WIDTH = 8.0


def pose(env, degrees: float) -> np.ndarray:
    """The frame of the pole at ``degrees`` from upright (the cart-pole's cart at 0), at rest."""
    physics = env.sim.physics
    physics.data.qvel[:] = 0.0
    angle = np.radians(degrees)
    physics.data.qpos[:] = (angle,) if env.sim.spec.domain == "pendulum" else (0.0, angle)
    physics.forward()
    return env.sim.pixels().reshape(-1) / 255.0


def probe_error(frames: np.ndarray, angles: np.ndarray, train: int) -> float:
    """Held-out mean |error| (degrees) of the best ridge probe over a few penalties."""
    x = np.c_[frames, np.ones(len(frames))]
    fit, test = slice(0, train), slice(train, None)
    gram = x[fit] @ x[fit].T  # the dual form: fewer frames than pixels
    errors = []
    for penalty in (1e-3, 1e-2, 1e-1, 1.0):
        w = x[fit].T @ np.linalg.solve(gram + penalty * np.eye(train), angles[fit])
        errors.append(float(np.abs(x[test] @ w - angles[test]).mean()))
    return min(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["pendulum-pixels", "cartpole-pixels"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[32, 64])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from mbac_dssm.envs import make_env

    rng = np.random.default_rng(args.seed)
    train = args.frames * 2 // 3
    print(f"{'env':>16} {'size':>4} {'band':>10} {'probe |err|':>12} {'naive |err|':>12} "
          f"{'naive / probe':>14}")
    for name in args.envs:
        for size in args.sizes:
            env = make_env(name, image_size=size, seed=args.seed)
            env.reset()
            for band, centre in BANDS.items():
                angles = centre + rng.uniform(-HALF_WIDTH, HALF_WIDTH, args.frames)
                frames = np.stack([pose(env, a) for a in angles])
                probe = probe_error(frames, angles, train)
                naive = float(np.abs(angles[train:] - angles[:train].mean()).mean())
                print(f"{name:>16} {size:>4} {band:>10} {probe:>11.3f}° {naive:>11.3f}° "
                      f"{naive / probe:>14.1f}", flush=True)
            env.close()


if __name__ == "__main__":
    main()
