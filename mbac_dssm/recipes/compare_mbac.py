"""Compare scratch / pt / bu world models inside MBAC on one target task, over seeds (§5.2).

    python recipes/compare_mbac.py --base runs/mbac-state/checkpoint.pt --seeds 0 1 2 --jobs 2 \\
        --run-args "--preset cpu --env-steps 48000 --minutes 40" --out runs/compare-mbac

Every (method, seed) is one ``recipes/train_mbac.py`` run in its own process, all with
the same ``--run-args``, so the methods see the same env-step budget; d_y and d_z come from the
base checkpoint (scratch too). The runs are one sweep (:mod:`mbac_dssm.recipes.sweep`):
``--backend local`` runs ``--jobs`` of them at a time on this machine (each with ``--threads``
CPU threads), ``--backend ray --address auto`` makes each a Ray task that declares
``--cpus-per-run`` and ``--gpus-per-run``, so that Ray packs them onto a cluster (``--out`` and
``--base`` then on a path every node shares). Finished runs (a ``summary.json``) are reused and
killed ones resumed from their checkpoint when the command is repeated, so a comparison can be
extended seed by seed. The folder gets one run folder per method and seed (``<method>-s<seed>/``,
with its log ``run.log``), and:

* ``returns.png``: evaluation return against env steps, mean and min-max over seeds;
* ``returns_iqm.png``: the same curves as the IQM over seeds with its 95 % bootstrap interval;
* ``compare.json`` and ``compare.md``: per method the final return of every seed (deterministic
  policy, standard 1000-env-step episode, mean over the run's final episodes), its mean and
  standard deviation over seeds, the random policy's, the update at which the world model's
  initial phase ended, and per seed whether pt / bu beat scratch of the same seed; and the
  interval estimates of :mod:`mbac_dssm.evaluation.stats` (``intervals``): the IQM of the final
  returns with its 95 % stratified-bootstrap interval, the probability that pt / bu beat scratch
  at matched env steps, the IQM curves, and the env steps until the return first reaches
  ``--reach-return``.
"""
from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.evaluation.plots import plot_iqm_bands, plot_seed_bands
from mbac_dssm.evaluation.report import write_comparison
from mbac_dssm.evaluation.stats import IntervalConfig, interval_markdown, interval_report
from mbac_dssm.objectives import METHODS
from mbac_dssm.recipes.command import plain_command
from mbac_dssm.recipes.sweep import Run, SweepConfig, check_backend, run_sweep

RECIPE = [sys.executable, "-m", "mbac_dssm.recipes.train_mbac"]
"""how every run is launched (its own process)"""


@dataclasses.dataclass
class Config(SweepConfig, IntervalConfig):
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
    threads: int | None = None
    """CPU threads per run (default: --cpus-per-run with --backend ray, else the machine's cores
    / --jobs)"""
    out: str | None = None
    """comparison folder (default: runs/compare-mbac-<env>; a shared path with --backend ray)"""
    reach_return: float = 700.0
    """the return R of "env steps to reach R" (the first evaluation at R or more)"""


def run_command(cfg: Config, method: str, seed: int, run_dir: Path, wm_cfg: dict) -> list[str]:
    """The recipe's command line for one run: resumed if it was killed, fresh otherwise."""
    if (run_dir / "checkpoint.pt").is_file():
        return [*RECIPE, "--resume", str(run_dir), "--no-progress"]
    cmd = [*RECIPE, "--env", cfg.env, "--method", method, "--seed", str(seed),
           "--d-y", str(wm_cfg["d_y"]), "--d-z", str(wm_cfg["d_z"]),
           "--threads", str(cfg.threads_per_run(cfg.threads)), "--out", str(run_dir),
           "--no-progress", *shlex.split(cfg.run_args)]
    if method != "scratch":
        cmd += ["--init-from", cfg.base]
    return cmd


def run_all(cfg: Config, out: Path) -> dict[str, list[dict]]:
    """Every (method, seed) run, launched unless finished; their summaries and evaluations."""
    wm_cfg = load_checkpoint(cfg.base)["world_model_config"]
    runs = [Run(f"{m}-s{s}", tuple(run_command(cfg, m, s, out / f"{m}-s{s}", wm_cfg)),
                str(out / f"{m}-s{s}"), cpus=cfg.cpus_per_run, gpus=cfg.gpus_per_run)
            for s in cfg.seeds for m in cfg.methods]
    out.mkdir(parents=True, exist_ok=True)
    run_sweep(runs, cfg.backend, jobs=cfg.jobs, address=cfg.address,
              desc=f"MBAC runs on {cfg.env}")
    results: dict[str, list[dict]] = {}
    for method in cfg.methods:
        results[method] = []
        for seed in cfg.seeds:
            run_dir = out / f"{method}-s{seed}"
            results[method].append({"seed": seed,
                                    "summary": json.loads((run_dir / "summary.json").read_text()),
                                    "evals": json.loads((run_dir / "eval.json").read_text())})
    return results


def summarise(results: dict[str, list[dict]], cfg: Config) -> dict:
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
            "model_mse30": final_model_mse(runs),
        }
        if method != "scratch" and scratch:
            row["beats_scratch"] = [r["summary"]["eval_return"] > scratch[r["seed"]]
                                    for r in runs if r["seed"] in scratch]
        table[method] = row
    finals = {m: [r["summary"]["eval_return"] for r in runs] for m, runs in results.items()}
    intervals = interval_report(finals, return_curves(results), target=cfg.reach_return,
                                reps=cfg.bootstrap_reps, seed=cfg.bootstrap_seed)
    return {"methods": table, "intervals": intervals}


def return_curves(results: dict[str, list[dict]]) -> dict[str, list[dict[int, float]]]:
    """Per method every run's ``{env steps: return}`` (a later evaluation at the same env step,
    e.g. the final one over more episodes, replaces the earlier)."""
    return {m: [{row["env_steps"]: row["return_standard"] for row in r["evals"]} for r in runs]
            for m, runs in results.items()}


MODEL_PANEL = "world model MSE-30 (held-out episodes)"


def final_model_mse(runs: list[dict]) -> list[float | None]:
    """Every run's final world-model MSE-30 (its summary's ``model_mse30``; None for a run from
    before the measurement)."""
    return [r["summary"].get("model_mse30") for r in runs]


def mse_cell(values: list[float | None]) -> str:
    """A table cell of MSE-30 values (``-`` for a run without one)."""
    return ", ".join("-" if v is None else f"{v:.3g}" for v in values)


def model_mse_curves(results: dict[str, list[dict]]
                     ) -> dict[str, tuple[list[int], list[list[float]]]]:
    """Per method the env steps at which every run's evaluation measured its world model
    (``model_mse30``, Figure 5.8) and each run's values there; a method whose runs share no
    such step (runs from before the measurement) is left out."""
    curves = {}
    for method, runs in results.items():
        by_step = [{row["env_steps"]: row["model_mse30"] for row in r["evals"]
                    if "model_mse30" in row} for r in runs]
        steps = sorted(set.intersection(*(set(d) for d in by_step))) if by_step else []
        if steps:
            curves[method] = (steps, [[d[x] for x in steps] for d in by_step])
    return curves


def plot(results: dict[str, list[dict]], summary: dict, out: Path, title: str) -> None:
    """Returns at the env steps every seed of a method was evaluated at: mean and min-max
    (``returns.png``, beside the world model's MSE-30 where the runs measured it), IQM and its
    interval (``returns_iqm.png``)."""
    intervals, curves = summary["intervals"], {}
    for method, by_step in return_curves(results).items():
        steps = intervals["curves"][method]["steps"]
        curves[method] = (steps, [[d[x] for x in steps] for d in by_step])
    panels = {"evaluation return (standard episode)": curves}
    if model := model_mse_curves(results):
        panels[MODEL_PANEL] = model
    plot_seed_bands(panels, out / "returns.png", x_label="env steps", title=title,
                    log_panels=(MODEL_PANEL,))
    plot_iqm_bands(intervals["curves"], out / "returns_iqm.png", x_label="env steps",
                   y_label="evaluation return (standard episode)", title=title,
                   confidence=intervals["bootstrap"]["confidence"])


def markdown(summary: dict, cfg: Config) -> str:
    lines = [f"# {cfg.env}: MBAC with scratch / pt / bu world models (seeds {list(cfg.seeds)})",
             "", f"Base: `{cfg.base}`. Every run: `{cfg.run_args}`.", "",
             "| method | final return per seed | mean ± std over seeds | random policy | "
             "env steps | updates | initial phase ended at | beats scratch (same seed) | "
             "final model MSE-30 per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for method, row in summary["methods"].items():
        per_seed = ", ".join(f"{r:.1f}" for r in row["eval_return"])
        wins = row.get("beats_scratch")
        lines.append(f"| {method} | {per_seed} | {row['eval_return_mean']:.1f} ± "
                     f"{row['eval_return_std_over_seeds']:.1f} | {row['random_return_mean']:.1f} | "
                     f"{row['env_steps']} | {row['updates']} | {row['initial_phase_ended_at']} | "
                     f"{'-' if wins is None else f'{sum(wins)} of {len(wins)}'} | "
                     f"{mse_cell(row['model_mse30'])} |")
    lines += ["", "Initial phase -1: it never ended. Returns: deterministic policy on the standard "
              "1000-env-step episode.", "", "## Interval estimates", "",
              *interval_markdown(summary["intervals"], score="return", step="env steps")]
    return "\n".join(lines) + "\n"


def main(cfg: Config) -> dict:
    if not cfg.base:
        raise SystemExit("error: --base CKPT is required (a pendulum-state checkpoint with ψ*, F)")
    unknown = set(cfg.methods) - set(METHODS)
    if unknown:
        raise SystemExit(f"error: unknown methods {sorted(unknown)}; choose from {list(METHODS)}")
    check_backend(cfg.backend)
    out = Path(cfg.out or f"runs/compare-mbac-{cfg.env}")
    results = run_all(cfg, out)
    summary = summarise(results, cfg)
    write_comparison(out, summary, markdown(summary, cfg))
    plot(results, summary, out, f"{cfg.env}: MBAC evaluation return")
    return summary


def cli(argv=None) -> dict:
    return plain_command(main, Config, argv, __doc__)


if __name__ == "__main__":
    cli()
