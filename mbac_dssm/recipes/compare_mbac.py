"""Compare scratch / pt / bu world models inside MBAC on one target task, over seeds (§5.2).

    python recipes/compare_mbac.py --base runs/mbac-state/checkpoint.pt --seeds 0 1 2 --jobs 2 \\
        --run-args "--preset cpu --env-steps 48000 --minutes 40" --out runs/compare-mbac

Every (method, seed) is one ``recipes/pixel_pendulum_mbac.py`` run in its own process, ``--jobs``
of them at a time (each with ``--threads`` CPU threads), all with the same ``--run-args``, so the
methods see the same env-step budget; d_y and d_z come from the base checkpoint (scratch too).
Finished runs (a ``summary.json``) are reused and killed ones resumed from their checkpoint when
the command is repeated, so a comparison can be extended seed by seed. The folder gets one run
folder per method and seed (``<method>-s<seed>/``, with its log ``run.log``), and:

* ``returns.png``: evaluation return against env steps, mean and min-max over seeds;
* ``compare.json`` and ``compare.md``: per method the final return of every seed (deterministic
  policy, standard 1000-env-step episode, mean over the run's final episodes), its mean and
  standard deviation over seeds, the random policy's, the update at which the world model's
  initial phase ended, and per seed whether pt / bu beat scratch of the same seed.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.evaluation.plots import plot_seed_bands
from mbac_dssm.evaluation.report import write_comparison
from mbac_dssm.recipes.command import plain_command
from mbac_dssm.objectives import METHODS

RECIPE = [sys.executable, "-m", "mbac_dssm.recipes.pixel_pendulum_mbac"]
"""how every run is launched (its own process)"""


@dataclasses.dataclass
class Config:
    base: str = ""
    """base-task checkpoint whose ψ and Fisher pt / bu start from (a pendulum-state MBAC or
    sequence-model run)"""
    env: str = "pendulum-pixels"
    """target task"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds of every method"""
    methods: tuple[str, ...] = METHODS
    """methods to compare"""
    run_args: str = "--preset cpu"
    """further flags of every run, e.g. "--preset cpu --env-steps 48000 --minutes 40" (equal
    env steps need --env-steps with a --minutes limit that does not stop a run first)"""
    jobs: int = 1
    """runs at the same time, each in its own process"""
    threads: int | None = None
    """CPU threads per run (default: the machine's cores / jobs)"""
    out: str | None = None
    """comparison folder (default: runs/compare-mbac-<env>)"""


def run_command(cfg: Config, method: str, seed: int, run_dir: Path, wm_cfg: dict) -> list[str]:
    """The recipe's command line for one run: resumed if it was killed, fresh otherwise."""
    threads = cfg.threads or max(1, (os.cpu_count() or 1) // max(1, cfg.jobs))
    if (run_dir / "checkpoint.pt").is_file():
        return [*RECIPE, "--resume", str(run_dir), "--no-progress"]
    cmd = [*RECIPE, "--env", cfg.env, "--method", method, "--seed", str(seed),
           "--d-y", str(wm_cfg["d_y"]), "--d-z", str(wm_cfg["d_z"]), "--threads", str(threads),
           "--out", str(run_dir), "--no-progress", *shlex.split(cfg.run_args)]
    if method != "scratch":
        cmd += ["--init-from", cfg.base]
    return cmd


def run_all(cfg: Config, out: Path) -> dict[str, list[dict]]:
    wm_cfg = load_checkpoint(cfg.base)["world_model_config"]
    todo = [(m, s) for s in cfg.seeds for m in cfg.methods
            if not (out / f"{m}-s{s}" / "summary.json").is_file()]
    out.mkdir(parents=True, exist_ok=True)

    def launch(job: tuple[str, int]) -> tuple[str, int, int]:
        method, seed = job
        run_dir = out / f"{method}-s{seed}"
        cmd = run_command(cfg, method, seed, run_dir, wm_cfg)
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / "run.log", "a") as log:
            log.write("$ " + shlex.join(cmd) + "\n")
            log.flush()
            return method, seed, subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode

    failed = []
    with ThreadPoolExecutor(max_workers=max(1, cfg.jobs)) as pool, \
            tqdm(total=len(todo), desc=f"MBAC runs on {cfg.env}", unit="run") as bar:
        for done in as_completed([pool.submit(launch, job) for job in todo]):
            method, seed, code = done.result()
            bar.update(1)
            if code != 0:
                failed.append(f"{method}-s{seed} (exit {code}, see {out}/{method}-s{seed}/run.log)")
    if failed:
        raise SystemExit("error: runs failed: " + ", ".join(failed))
    results: dict[str, list[dict]] = {}
    for method in cfg.methods:
        results[method] = []
        for seed in cfg.seeds:
            run_dir = out / f"{method}-s{seed}"
            results[method].append({"seed": seed,
                                    "summary": json.loads((run_dir / "summary.json").read_text()),
                                    "evals": json.loads((run_dir / "eval.json").read_text())})
    return results


def summarise(results: dict[str, list[dict]]) -> dict:
    scratch = {r["seed"]: r["summary"]["eval_return"] for r in results.get("scratch", [])}
    table = {}
    for method, runs in results.items():
        finals = [r["summary"]["eval_return"] for r in runs]
        row = {
            "seeds": [r["seed"] for r in runs],
            "eval_return": finals,
            "eval_return_std_over_episodes": [r["summary"]["eval_return_std"] for r in runs],
            "eval_return_mean": float(np.mean(finals)),
            "eval_return_std_over_seeds": float(np.std(finals)),
            "random_return_mean": float(np.mean([r["summary"]["random_return"] for r in runs])),
            "env_steps": [r["summary"]["env_steps"] for r in runs],
            "updates": [r["summary"]["updates"] for r in runs],
            "initial_phase_ended_at": [r["summary"]["initial_phase_ended_at"] for r in runs],
        }
        if method != "scratch" and scratch:
            row["beats_scratch"] = [r["summary"]["eval_return"] > scratch[r["seed"]]
                                    for r in runs if r["seed"] in scratch]
        table[method] = row
    return {"methods": table}


def plot(results: dict[str, list[dict]], out: Path, title: str) -> Path:
    """Returns at the env steps every seed of a method was evaluated at (a run's later evaluation
    at the same env step, e.g. its final one over more episodes, replaces the earlier)."""
    curves = {}
    for method, runs in results.items():
        by_step = [{row["env_steps"]: row["return_standard"] for row in r["evals"]} for r in runs]
        steps = sorted(set.intersection(*(set(d) for d in by_step)))
        curves[method] = (steps, [[d[x] for x in steps] for d in by_step])
    return plot_seed_bands({"evaluation return (standard episode)": curves}, out,
                           x_label="env steps", title=title)


def markdown(summary: dict, cfg: Config) -> str:
    lines = [f"# {cfg.env}: MBAC with scratch / pt / bu world models (seeds {list(cfg.seeds)})",
             "", f"Base: `{cfg.base}`. Every run: `{cfg.run_args}`.", "",
             "| method | final return per seed | mean ± std over seeds | random policy | "
             "env steps | updates | initial phase ended at | beats scratch (same seed) |",
             "|---|---|---|---|---|---|---|---|"]
    for method, row in summary["methods"].items():
        per_seed = ", ".join(f"{r:.1f}" for r in row["eval_return"])
        wins = row.get("beats_scratch")
        lines.append(f"| {method} | {per_seed} | {row['eval_return_mean']:.1f} ± "
                     f"{row['eval_return_std_over_seeds']:.1f} | {row['random_return_mean']:.1f} | "
                     f"{row['env_steps']} | {row['updates']} | {row['initial_phase_ended_at']} | "
                     f"{'-' if wins is None else f'{sum(wins)} of {len(wins)}'} |")
    lines += ["", "Initial phase -1: it never ended. Returns: deterministic policy on the standard "
              "1000-env-step episode."]
    return "\n".join(lines) + "\n"


def main(cfg: Config) -> dict:
    if not cfg.base:
        raise SystemExit("error: --base CKPT is required (a pendulum-state checkpoint with ψ*, F)")
    unknown = set(cfg.methods) - set(METHODS)
    if unknown:
        raise SystemExit(f"error: unknown methods {sorted(unknown)}; choose from {list(METHODS)}")
    out = Path(cfg.out or f"runs/compare-mbac-{cfg.env}")
    results = run_all(cfg, out)
    summary = summarise(results)
    write_comparison(out, summary, markdown(summary, cfg))
    plot(results, out / "returns.png", f"{cfg.env}: MBAC evaluation return")
    return summary


def cli(argv=None) -> dict:
    return plain_command(main, Config, argv, __doc__)


if __name__ == "__main__":
    cli()
