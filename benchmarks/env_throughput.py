"""Pixel-env throughput: our fast renderer against TorchRL's ``DMControlWrapper(from_pixels=True)``.

Both envs run the same DMC pendulum swing-up, one process, action repeat 1 (one rendered frame per
step), the same seeded uniform-random policy, through ``env.rollout``. Each measurement runs in a
fresh subprocess so that the two GL contexts never share a process. Prints frames/s by the wall
clock and per second of the process' CPU time (all its threads): on a shared machine the second
stays comparable when another job takes a core. A last row runs our env at the tasks' default
action repeat of 4, where the physics steps four times per decision and one frame is rendered.

    MUJOCO_GL=egl .venv/bin/python benchmarks/env_throughput.py [--frames 3000] [--sizes 32 64]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def _measure(kind: str, size: int, frames: int, action_repeat: int, queue) -> None:
    import torch

    torch.set_num_threads(1)
    from mbac_dssm.envs import make_env
    from mbac_dssm.envs.policies import UniformRandomPolicy

    if kind == "ours":
        env = make_env("pendulum-pixels", image_size=size, action_repeat=action_repeat, seed=0,
                       max_steps=10 ** 9)
    elif kind == "ours-state":
        env = make_env("pendulum-state", action_repeat=1, seed=0, max_steps=10 ** 9)
    else:
        from dm_control import suite
        from torchrl.envs import DMControlWrapper

        dmc = suite.load("pendulum", "swingup", task_kwargs={"random": 0},
                         environment_kwargs={"flat_observation": False})
        env = DMControlWrapper(dmc, from_pixels=True, pixels_only=True,
                               render_kwargs={"height": size, "width": size, "camera_id": 0})
    policy = UniformRandomPolicy(env.action_spec, seed=0)
    env.rollout(50, policy=policy, break_when_any_done=False)  # warm up GL and caches
    wall, cpu = time.perf_counter(), time.process_time()
    env.rollout(frames, policy=policy, break_when_any_done=False)
    queue.put((frames / (time.perf_counter() - wall), frames / (time.process_time() - cpu)))


def measure(kind: str, size: int, frames: int, action_repeat: int = 1) -> tuple[float, float]:
    """(per wall second, per CPU second) of ``frames`` steps of ``kind``, in a fresh process."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(kind, size, frames, action_repeat, queue))
    proc.start()
    value = queue.get(timeout=1800)
    proc.join()
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=3000, help="frames timed for our env")
    parser.add_argument("--baseline-frames", type=int, default=300,
                        help="frames timed for the (slow) TorchRL DMControl pixel env; 0 skips it")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()

    rows = []
    state, state_cpu = measure("ours-state", 0, args.frames)
    print(f"pendulum-state (no rendering): {state:8.0f} steps/s | {state_cpu:8.0f} per CPU-s")
    for size in args.sizes:
        ours, ours_cpu = measure("ours", size, args.frames)
        row = {"size": size, "ours_fps": ours, "ours_fps_per_cpu_s": ours_cpu}
        line = f"{size}x{size}: ours {ours:6.0f} frames/s ({ours_cpu:6.0f} per CPU-s)"
        if args.baseline_frames > 0:
            base, base_cpu = measure("torchrl-dmcontrol", size, args.baseline_frames)
            row.update(torchrl_dmcontrol_fps=base, torchrl_dmcontrol_fps_per_cpu_s=base_cpu,
                       ratio=ours / base)
            line += (f" | TorchRL DMControlWrapper(from_pixels) {base:5.0f} frames/s "
                     f"({base_cpu:5.0f} per CPU-s) | ratio {ours / base:5.1f}x")
        rows.append(row)
        print(line)
    size = args.sizes[0]
    decisions, decisions_cpu = measure("ours", size, args.frames, action_repeat=4)
    print(f"{size}x{size}, action repeat 4: {decisions:6.0f} decisions/s ({decisions_cpu:6.0f} per "
          f"CPU-s) = {4 * decisions:6.0f} env steps/s, one frame rendered per decision")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"state_steps_per_s": state, "state_steps_per_cpu_s": state_cpu,
                       "pixels": rows, "action_repeat_4": {"size": size,
                                                           "decisions_per_s": decisions,
                                                           "decisions_per_cpu_s": decisions_cpu},
                       "cpu_count": os.cpu_count()}, f, indent=2)


if __name__ == "__main__":
    main()
