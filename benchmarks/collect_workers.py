"""Collection and final evaluation with 1 env worker against N (``--collect-workers``).

For each env, an untrained MBAC agent (the cpu preset's sizes) is built once with one worker and
once with N, in this process. Timed: env steps per second of collection (TorchRL's Collector, the
exploring policy with the DVBF filter, ``--cycles`` collect cycles after one untimed cycle that
also starts the worker processes) and the wall time of the recipe's final evaluation
(``--episodes`` deterministic episodes at the training length and at the standard length, then as
many uniform-random ones), after an untimed random episode that starts the evaluation workers.
Ratios are against one worker::

    MUJOCO_GL=egl .venv/bin/python benchmarks/collect_workers.py --threads 1
    MUJOCO_GL=egl .venv/bin/python benchmarks/collect_workers.py --workers 4 --envs pendulum-pixels
"""
from __future__ import annotations

import argparse
import tempfile
import time

import mbac_dssm  # noqa: F401,I001 -- picks MuJoCo's GL backend first
import torch

from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
from mbac_dssm.agents.presets import mbac_defaults, with_preset


def measure(env: str, workers: int, cycles: int, episodes: int, out: str) -> dict:
    """Collection env steps/s and final-evaluation seconds of one agent with ``workers``."""
    torch.manual_seed(0)
    cfg = with_preset(MBACConfig, mbac_defaults, env=env, preset="cpu", device="cpu",
                      collect_workers=workers, init_steps=100, buffer_size=1000,
                      progress=False, out=f"{out}/{env}-{workers}")
    agent = MBACAgent(cfg)
    collector = agent.collector()
    batches = iter(collector)
    next(batches)  # untimed: the first reset (and the workers' first steps)
    start = time.perf_counter()
    for _ in range(cycles):
        next(batches)
    collect_s = time.perf_counter() - start
    collector.shutdown(close_env=False)
    agent.evaluate_random(1)  # untimed: starts the evaluation workers
    start = time.perf_counter()
    agent.evaluate(episodes)
    agent.evaluate_random(episodes)
    eval_s = time.perf_counter() - start
    agent.close()
    env_steps = cycles * cfg.traj_len * workers * cfg.action_repeat
    return {"env": env, "workers": workers, "collect_steps_per_s": env_steps / collect_s,
            "eval_s": eval_s, "traj_len": cfg.traj_len, "eval_len": agent.eval_len}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="N, compared with 1 worker")
    parser.add_argument("--envs", nargs="+", default=["pendulum-state", "pendulum-pixels"])
    parser.add_argument("--cycles", type=int, default=5, help="timed collect cycles")
    parser.add_argument("--episodes", type=int, default=10,
                        help="episodes of the final evaluation (the recipe's --final-episodes)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    args = parser.parse_args()
    if args.workers < 2:
        parser.error("--workers must be at least 2 (it is compared with 1)")
    torch.set_num_threads(args.threads)
    print(f"threads = {args.threads}, workers = 1 vs {args.workers}, {args.cycles} collect "
          f"cycles, {args.episodes}-episode final evaluation")
    rows = []
    with tempfile.TemporaryDirectory() as out:
        for env in args.envs:
            for workers in (1, args.workers):
                rows.append(measure(env, workers, args.cycles, args.episodes, out))
    print("| env | workers | collection (env steps/s) | speed-up | final evaluation (s) "
          "| speed-up |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        one = next(b for b in rows if b["env"] == r["env"] and b["workers"] == 1)
        print(f"| {r['env']} | {r['workers']} | {r['collect_steps_per_s']:.0f} | "
              f"{r['collect_steps_per_s'] / one['collect_steps_per_s']:.2f}x | "
              f"{r['eval_s']:.1f} | {one['eval_s'] / r['eval_s']:.2f}x |")


if __name__ == "__main__":
    main()
