"""Milliseconds per MBAC update with the actor-critic step in series and beside the world model's
(``--overlap-actor-critic``), for the state and pixel cpu presets, with the torch threads each
configuration uses.

Each configuration runs in a fresh process on a replay of random trajectories: a few updates to
warm up, then ``--updates`` timed updates (world model and actor-critic; the overlapped run's
worker drained at the end, so its last step counts), then as many world-model-only updates (the
share the actor-critic adds). Ratios are against the serial run of the same env on both cores
(torch's default threads), measured in the same sitting.

    MUJOCO_GL=egl .venv/bin/python benchmarks/overlap_actor_critic.py
    MUJOCO_GL=egl .venv/bin/python benchmarks/overlap_actor_critic.py --envs pendulum-state
    MUJOCO_GL=egl .venv/bin/python benchmarks/overlap_actor_critic.py --envs pendulum-state \
        --set '{"vector_hidden": [256, 256]}'   # any MBACConfig fields over the preset's
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import mbac_dssm  # noqa: F401,I001 -- picks MuJoCo's GL backend first
import torch

# name: (overlap, torch threads of the main process; 0: torch's default, the machine's cores)
CONFIGS = {"serial, 2 threads": (False, 0), "serial, 1 thread": (False, 1),
           "overlapped, 1 + 1 threads": (True, 1), "overlapped, 2 + 1 threads": (True, 0)}


def measure(env: str, overlap: bool, threads: int, updates: int, overrides: dict) -> dict:
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = with_preset(MBACConfig, mbac_defaults, env=env, device="cpu", progress=False,
                      out=f"/tmp/overlap-bench/{env}-{time.time_ns()}", buffer_size=20_000,
                      overlap_actor_critic=overlap, warmup_updates=0, collect_every=10**6,
                      **{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})
    agent = MBACAgent(cfg)
    while agent.counters["decisions"] < 4 * cfg.traj_len:
        agent.add_trajectory(agent.warmup_env.rollout(cfg.traj_len, policy=agent.random_policy,
                                                      break_when_any_done=False))

    def timed(n: int, train_agent: bool) -> float:
        start = time.perf_counter()
        for _ in range(n):
            agent.update(train_agent=train_agent)
        agent.drain()
        return (time.perf_counter() - start) / n * 1000.0

    timed(5, True)
    row = {"update_ms": timed(updates, True), "world_model_ms": timed(updates, False),
           "threads": torch.get_num_threads()}
    agent.close()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["pendulum-state", "pendulum-pixels"])
    parser.add_argument("--updates", type=int, default=40, help="timed updates of each kind")
    parser.add_argument("--set", default="{}", metavar="JSON",
                        help='MBACConfig fields over the preset\'s, e.g. \'{"batch_size": 32}\'')
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    overrides = json.loads(args.set)
    if args.one:
        env, overlap, threads = args.one
        print(json.dumps(measure(env, overlap == "1", int(threads), args.updates, overrides)))
        return
    print("| env | configuration | main threads | update (ms) | world-model step alone (ms) | "
          "speed-up vs serial on both cores |")
    print("|---|---|---|---|---|---|")
    for env in args.envs:
        base = None
        for name, (overlap, threads) in CONFIGS.items():
            out = subprocess.run([sys.executable, __file__, "--updates", str(args.updates),
                                  "--set", args.set, "--one", env, str(int(overlap)),
                                  str(threads)],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"{env} {name} failed:\n{out.stderr[-3000:]}")
            row = json.loads(out.stdout.strip().splitlines()[-1])
            base = base or row["update_ms"]
            print(f"| {env} | {name} | {row['threads']} | {row['update_ms']:.1f} | "
                  f"{row['world_model_ms']:.1f} | {base / row['update_ms']:.2f}x |")


if __name__ == "__main__":
    main()
