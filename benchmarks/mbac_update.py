"""Milliseconds per MBAC update, split into its parts, for the cpu and full presets' sizes.

Each configuration runs in a fresh process (threads, allocator and oneDNN caches start equal) on
a replay of random trajectories, and times: replay sampling, the world-model step (ELBO + reward
model, backward, Adam), imagination (forward only), the actor-critic step (imagination, λ-returns,
backward, two Adam steps, target update), the whole update, and one acting decision (online
filter + actor); for pixels also the frame encoder and decoder alone (forward and backward over
the batch's frames: the convolutions' share of the world-model step). Ratios are against the
first configuration measured in the same run (by default the state cpu preset's batch with the
thesis' widths, float32 and the env-rollout imagination: the update as it was before the speed
work, commit 9160586).

    MUJOCO_GL=egl .venv/bin/python benchmarks/mbac_update.py --threads 1
    MUJOCO_GL=egl .venv/bin/python benchmarks/mbac_update.py --configs state-cpu-f32 state-full-bf16
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import mbac_dssm  # noqa: F401,I001 -- picks MuJoCo's GL backend first
import torch

from mbac_dssm.modules.networks import native_bfloat16

THESIS_WIDTHS = dict(vector_hidden=(512, 512), z_hidden=(256, 256), y_dec_hidden=(256, 256),
                     init_hidden=(256, 256), reward_hidden=(256, 256), critic_hidden=(256, 256))
"""Tables B.1-B.3 (the cpu presets before the speed work used them)"""

ADVANTAGE = dict(actor_objective="advantage", actor_loc_bound=5.0)
"""the advantage form of the actor (imagination without a graph)"""

# name: (env, preset, precision of MLPs and convs, imagination through env.rollout, overrides)
CONFIGS = {
    "state-thesis-f32-rollout": ("pendulum-state", "cpu", "float32", True, THESIS_WIDTHS),
    "state-cpu-f32": ("pendulum-state", "cpu", "float32", False, {}),
    "state-cpu-bf16": ("pendulum-state", "cpu", "bfloat16", False, {}),
    "pixels-thesis-f32-rollout": ("pendulum-pixels", "cpu", "float32", True, THESIS_WIDTHS),
    "pixels-cpu-f32": ("pendulum-pixels", "cpu", "float32", False, {}),
    "pixels-cpu-bf16": ("pendulum-pixels", "cpu", "bfloat16", False, {}),
    "state-cpu-bf16-advantage": ("pendulum-state", "cpu", "bfloat16", False, ADVANTAGE),
    "pixels-cpu-bf16-advantage": ("pendulum-pixels", "cpu", "bfloat16", False, ADVANTAGE),
    # the pixel levers left: half the conv channels, half the windows per batch (both change
    # what the model learns: measure the quality beside them)
    "pixels-cpu-bf16-advantage-conv8": ("pendulum-pixels", "cpu", "bfloat16", False,
                                        dict(ADVANTAGE, conv_channels=(8, 16, 32))),
    "pixels-cpu-bf16-advantage-b8": ("pendulum-pixels", "cpu", "bfloat16", False,
                                     dict(ADVANTAGE, batch_size=8)),
    "state-full-f32": ("pendulum-state", "full", "float32", False, {}),
    "state-full-bf16": ("pendulum-state", "full", "bfloat16", False, {}),
    "pixels-full-f32": ("pendulum-pixels", "full", "float32", False, {}),
    "pixels-full-bf16": ("pendulum-pixels", "full", "bfloat16", False, {}),
}
DEFAULT = ["state-thesis-f32-rollout", "state-cpu-f32", "state-cpu-bf16",
           "pixels-thesis-f32-rollout", "pixels-cpu-f32", "pixels-cpu-bf16"]


HEADS = {"frames_ms": "of it: conv encoder + decoder"}


def _time(fn, reps: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps * 1000.0


def measure(name: str, reps: int, threads: int) -> dict:
    """One configuration's timings in ms (in this process)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    env, preset, precision, rollout, overrides = CONFIGS[name]
    cfg = with_preset(MBACConfig, mbac_defaults, env=env, preset=preset, device="cpu",
                      mlp_precision=precision, conv_precision=precision, progress=False,
                      out=f"/tmp/mbac-update-bench/{name}-{time.time_ns()}", buffer_size=20_000,
                      **overrides)
    agent = MBACAgent(cfg)
    loss = agent.ac_trainer.loss
    if hasattr(loss, "fast_imagination"):
        loss.fast_imagination = not rollout
    while agent.counters["decisions"] < 4 * cfg.traj_len:
        agent.add_trajectory(agent.warmup_env.rollout(cfg.traj_len, policy=agent.random_policy,
                                                      break_when_any_done=False))
    batch = agent.loader.sample()
    agent.model_trainer.step(batch)
    starts = agent.imagination_starts(batch).detach()

    def imagine():
        with torch.no_grad():
            loss.imagine(starts)

    td = agent.acting_env.reset()

    def act():
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            agent.policy(td.clone())

    frames_ms = float("nan")
    wm = agent.world_model
    if hasattr(wm, "x_decoder") and batch.get(agent.obs_key).ndim >= 5:
        frames = wm.preprocess(batch.get(agent.obs_key))

        def convs():
            loc, scale = wm.y_encoder(frames)
            (wm.x_decoder(loc).square().mean() + scale.mean()).backward()

        frames_ms = _time(convs, reps)
        wm.zero_grad(set_to_none=True)
    row = {
        "config": name, "batch": f"{cfg.batch_size}x{cfg.seq_len}",
        "starts": starts.shape[0], "horizon": cfg.horizon,
        "sample_ms": _time(agent.loader.sample, reps),
        "world_model_ms": _time(lambda: agent.model_trainer.step(agent.loader.sample()), reps),
        "imagine_ms": _time(imagine, reps),
        "actor_critic_ms": _time(lambda: agent.ac_trainer.step(
            TensorDict(z=starts.get("z"), batch_size=starts.batch_size)), reps),
        "update_ms": _time(lambda: agent.update(train_agent=True), reps),
        "act_ms": _time(act, reps),
        "frames_ms": frames_ms,
    }
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=DEFAULT, choices=list(CONFIGS))
    parser.add_argument("--reps", type=int, default=10, help="timed repetitions of each part")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one, args.reps, args.threads)))
        return
    print(f"CPU: native bfloat16 = {native_bfloat16()}, "
          f"threads = {args.threads}")
    rows = []
    for name in args.configs:
        out = subprocess.run([sys.executable, __file__, "--one", name, "--reps", str(args.reps),
                              "--threads", str(args.threads)], capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"{name} failed:\n{out.stderr[-3000:]}")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    base = rows[0]["update_ms"]
    keys = ["sample_ms", "world_model_ms", "frames_ms", "imagine_ms", "actor_critic_ms",
            "update_ms", "act_ms"]
    heads = (HEADS.get(k, k[:-3].replace("_", " ")) + " (ms)" for k in keys)
    print("| config | B x T | " + " | ".join(heads)
          + f" | updates/s | speed-up vs {rows[0]['config']} |")
    print("|---" * (len(keys) + 4) + "|")
    for r in rows:
        cells = (f"{r[k]:.1f}" if r[k] == r[k] else "–" for k in keys)  # NaN: not measured
        print(f"| {r['config']} | {r['batch']} | " + " | ".join(cells)
              + f" | {1000.0 / r['update_ms']:.2f} | {base / r['update_ms']:.2f}x |")


if __name__ == "__main__":
    main()
