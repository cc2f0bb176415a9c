"""Compare scratch / pt / bu sequence-model training on one target task (thesis §5.1).

    python recipes/compare_transfer.py --base runs/pend-dz3/checkpoint.pt --env cartpole-state \\
        --seeds 3 --updates 3000 --out runs/compare-cartpole

Every method trains on the same dataset with the same budget and seeds
(``recipes/train_sequence_model.py``, each run in its own process; d_y and d_z come from the base
checkpoint). The dataset is collected first, once, if it is missing. The runs are one sweep
(:mod:`mbac_dssm.recipes.sweep`): ``--backend local`` runs ``--jobs`` at a time on this machine,
``--backend ray --address auto`` makes each a Ray task declaring ``--cpus-per-run`` and
``--gpus-per-run`` (``--out``, ``--base`` and ``--data`` then on a path every node shares).
Finished runs are reused and killed ones resumed when the command is repeated. The folder gets
one run folder per method and seed (with its log ``run.log``), and:

* ``curves.png``: validation MSE-30, NLL and KL-z against updates, mean ± spread over seeds
  (Figures 5.1 and 5.4);
* ``curves_iqm.png``: validation MSE-30 against updates, IQM over seeds with its 95 % bootstrap
  interval;
* ``compare.json`` and ``compare.md``: per method the updates until the initial phase ends and
  the updates until the validation MSE-30 first reaches scratch's final one (median over
  seeds), per seed and averaged; final MSE-30, NLL, KL-z and probe R²; and the interval
  estimates of :mod:`mbac_dssm.evaluation.stats` (``intervals``): the IQM of the final
  validation MSE-30 with its 95 % stratified-bootstrap interval, the probability that pt / bu
  have a lower one than scratch at matched updates, the IQM curves, and the updates until the
  MSE-30 first reaches scratch's final one (median and IQM over the runs that reached it);
  and for the updates until REWO's initial phase ends (``initial_phase``) their IQM with its
  interval and the probability that pt / bu leave it sooner than scratch;
* the latent manifolds of every run (``<method>-s<seed>/latent_manifold.png``, Figures 5.2, 5.3).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Literal

import numpy as np

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.presets import resolve_machine, sequence_model_defaults, with_preset
from mbac_dssm.evaluation.plots import plot_iqm_bands, plot_seed_bands
from mbac_dssm.evaluation.report import write_comparison
from mbac_dssm.evaluation.stats import (IntervalConfig, interval_markdown, interval_report,
                                        iqm_interval, probability_of_improvement,
                                        steps_to_reach)
from mbac_dssm.objectives import METHODS
from mbac_dssm.recipes import train_sequence_model as seq
from mbac_dssm.recipes.command import plain_command
from mbac_dssm.recipes.sweep import Run, SweepConfig, check_backend, run_sweep

RECIPE = [sys.executable, "-m", "mbac_dssm.recipes.train_sequence_model"]
"""how every run is launched (its own process)"""


@dataclasses.dataclass
class Config(SweepConfig, IntervalConfig):
    base: str = ""
    """base-task checkpoint (a sequence-model or MBAC run on pendulum-state, with ψ* and F)"""
    env: str = "cartpole-state"
    """target task"""
    seeds: int = 3
    """seeds per method (0 .. seeds-1)"""
    updates: int = 3000
    """updates per run"""
    out: str | None = None
    """comparison folder (default: runs/compare-<env>; a shared path with --backend ray)"""
    data: str | None = None
    """target dataset folder (default: the recipe's, collected here first if missing)"""
    methods: tuple[str, ...] = METHODS
    """methods to compare"""
    val_every: int | None = None
    """updates between validations (default: updates / 15)"""
    preset: str = "auto"
    """sequence-model preset: cpu, full or auto (full on a GPU)"""
    threads: int | None = None
    """CPU threads per run (default: --cpus-per-run with --backend ray, else the machine's cores
    / --jobs)"""
    conv_precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """frame convolutions of pixel models: float32 or bfloat16 (see train_sequence_model.py)"""
    progress: bool = True
    """the tqdm bar of the runs (each run's own output goes to its run.log)"""


def target_dataset(cfg: Config) -> tuple[str, str]:
    """The dataset folder every run trains on, collected here (once, before the runs start in
    parallel) if it is missing, and the resolved preset every run uses."""
    run = resolve_machine(with_preset(seq.Config, sequence_model_defaults, env=cfg.env,
                                      data=cfg.data, preset=cfg.preset, seed=0,
                                      progress=cfg.progress))
    data = run.data or f"data/{run.env}-{run.preset}"  # the recipe's default (seq.prepare)
    seq.open_or_collect(dataclasses.replace(run, data=data))
    return data, run.preset


def run_command(cfg: Config, method: str, seed: int, run_dir: Path, wm_cfg: dict, data: str,
                preset: str) -> list[str]:
    """The sequence-model recipe's command line for one run: resumed if it was killed, fresh
    otherwise."""
    if (run_dir / "checkpoint.pt").is_file():
        return [*RECIPE, "--resume", str(run_dir), "--no-progress"]
    cmd = [*RECIPE, "--env", cfg.env, "--data", data, "--out", str(run_dir),
           "--updates", str(cfg.updates), "--seed", str(seed), "--method", method,
           "--d-y", str(wm_cfg["d_y"]), "--d-z", str(wm_cfg["d_z"]),
           "--k-init", str(wm_cfg["k_init"]),
           "--val-every", str(cfg.val_every or max(25, cfg.updates // 15)), "--preset", preset,
           "--threads", str(cfg.threads_per_run(cfg.threads)),
           "--conv-precision", cfg.conv_precision, "--no-progress"]
    if method != "scratch":
        cmd += ["--init-from", cfg.base]
    return cmd


def run_all(cfg: Config) -> dict[str, list[dict]]:
    """Every (method, seed) run, launched unless finished; their summaries and validations."""
    wm_cfg = load_checkpoint(cfg.base)["world_model_config"]
    out = Path(cfg.out or f"runs/compare-{cfg.env}")
    data, preset = target_dataset(cfg)
    runs = [Run(f"{m}-s{s}", tuple(run_command(cfg, m, s, out / f"{m}-s{s}", wm_cfg, data,
                                               preset)),
                str(out / f"{m}-s{s}"), cpus=cfg.cpus_per_run, gpus=cfg.gpus_per_run)
            for s in range(cfg.seeds) for m in cfg.methods]
    out.mkdir(parents=True, exist_ok=True)
    run_sweep(runs, cfg.backend, jobs=cfg.jobs, address=cfg.address,
              desc=f"sequence models on {cfg.env}", progress=cfg.progress)
    results: dict[str, list[dict]] = {m: [] for m in cfg.methods}
    for seed in range(cfg.seeds):
        for method in cfg.methods:
            run_dir = out / f"{method}-s{seed}"
            history = json.loads((run_dir / "history.json").read_text())
            results[method].append({"summary": json.loads((run_dir / "summary.json").read_text()),
                                    "val": [r for r in history if "val_mse30" in r]})
    return results


def summarise(results: dict[str, list[dict]], cfg: Config) -> dict:
    # the median: an untrained transition can make one scratch seed's MSE-30 diverge (10^6 on
    # pixels), which would make a mean reference meaningless
    scratch_final = (float(np.median([r["val"][-1]["val_mse30"] for r in results["scratch"]]))
                     if "scratch" in results else None)
    curves, table = mse30_curves(results), {}
    for method, runs in results.items():
        ends = [r["summary"]["initial_phase_ended_at"] for r in runs]
        reach = ([steps_to_reach(c, scratch_final, higher_is_better=False)
                  for c in curves[method]] if scratch_final else [])
        table[method] = {
            "initial_phase_ended_at": ends,
            "initial_phase_ended_at_mean": _mean([e for e in ends if e >= 0]),
            "updates_to_scratch_final_mse30": reach,
            "updates_to_scratch_final_mse30_mean": _mean([x for x in reach if x is not None]),
            "final_val_mse30_mean": _mean([r["val"][-1]["val_mse30"] for r in runs]),
            "mse30_mean": _mean([r["summary"]["mse30"] for r in runs]),
            "mse30_naive_mean": _mean([r["summary"]["mse30_naive"] for r in runs]),
            "nll_mean": _mean([r["summary"]["nll"] for r in runs]),
            "kl_z_mean": _mean([r["summary"]["kl_z"] for r in runs]),
            "probe_r2_mean": {k: _mean([r["summary"]["probe_r2"][k] for r in runs])
                              for k in runs[0]["summary"]["probe_r2"]},
            "updates": runs[0]["summary"]["updates"],
        }
    finals = {m: [r["val"][-1]["val_mse30"] for r in runs] for m, runs in results.items()}
    intervals = interval_report(finals, curves, target=scratch_final,
                                higher_is_better=False, reps=cfg.bootstrap_reps,
                                seed=cfg.bootstrap_seed)
    return {"scratch_final_val_mse30": scratch_final, "methods": table, "intervals": intervals,
            "initial_phase": initial_phase_intervals(
                {m: row["initial_phase_ended_at"] for m, row in table.items()}, cfg.updates,
                reps=cfg.bootstrap_reps, seed=cfg.bootstrap_seed)}


def initial_phase_intervals(ends: dict[str, list[int]], updates: int, *, reps: int = 2000,
                            seed: int = 0) -> dict:
    """The updates until REWO's initial phase ends, per method (``ends``: every run's, -1 where
    it never ended, which counts as the run's ``updates``, the least it took): their IQM with
    its 95 % interval (``updates_to_leave``), the probability that a method's run leaves it
    sooner than a scratch run (``sooner_than_scratch``, with its interval), and how many runs
    never left it (``never_left``)."""
    counted = {m: [e if e >= 0 else updates for e in xs] for m, xs in ends.items()}
    boot = dict(reps=reps, seed=seed)
    return {"updates_to_leave": {m: iqm_interval(xs, **boot) for m, xs in counted.items()},
            "sooner_than_scratch": {
                m: probability_of_improvement(xs, counted["scratch"], higher_is_better=False,
                                              **boot)
                for m, xs in counted.items() if m != "scratch" and "scratch" in counted},
            "never_left": {m: sum(e < 0 for e in xs) for m, xs in ends.items()}}


def mse30_curves(results: dict[str, list[dict]]) -> dict[str, list[dict[int, float]]]:
    """Per method every run's ``{update: validation MSE-30}``."""
    return {m: [{row["update"]: row["val_mse30"] for row in r["val"]} for r in runs]
            for m, runs in results.items()}


def _mean(xs):
    return float(np.mean(xs)) if xs else None


def plot(results: dict[str, list[dict]], summary: dict, out: Path, title: str) -> None:
    """Validation curves over seeds: mean and min-max of MSE-30, NLL and KL-z (``curves.png``),
    the IQM of MSE-30 and its interval (``curves_iqm.png``)."""
    panels = {}
    for key, label in (("val_mse30", "MSE-30"), ("val_nll", "NLL"), ("val_kl_z", "KL-z")):
        panels[label] = {}
        for method, runs in results.items():
            n = min(len(r["val"]) for r in runs)
            xs = [row["update"] for row in runs[0]["val"][:n]]
            panels[label][method] = (xs, [[row[key] for row in r["val"][:n]] for r in runs])
    plot_seed_bands(panels, out / "curves.png", x_label="updates", title=title,
                    log_panels=("MSE-30", "KL-z"))
    intervals = summary["intervals"]
    plot_iqm_bands(intervals["curves"], out / "curves_iqm.png", x_label="updates",
                   y_label="validation MSE-30", title=title,
                   confidence=intervals["bootstrap"]["confidence"], log_y=True)


def markdown(summary: dict, cfg: Config) -> str:
    lines = [f"# {cfg.env}: scratch vs pt vs bu ({cfg.seeds} seeds, {cfg.updates} updates)", "",
             f"Base: `{cfg.base}`. Scratch's final validation MSE-30 (median over seeds): "
             f"{summary['scratch_final_val_mse30']:.4g}.", "",
             "| method | initial phase ends (per seed) | updates to scratch's final MSE-30 "
             "(per seed) | final MSE-30 (naive) | NLL | KL-z | probe R² |",
             "|---|---|---|---|---|---|---|"]
    for method, row in summary["methods"].items():
        probe = ", ".join(f"{k} {v:.2f}" for k, v in row["probe_r2_mean"].items())
        lines.append(f"| {method} | {row['initial_phase_ended_at']} | "
                     f"{row['updates_to_scratch_final_mse30']} | {row['mse30_mean']:.3g} "
                     f"({row['mse30_naive_mean']:.3g}) | {row['nll_mean']:.3g} | "
                     f"{row['kl_z_mean']:.3g} | {probe} |")
    lines += ["", "-1: the initial phase never ended; None: never reached.", "",
              "## Interval estimates", "",
              *interval_markdown(summary["intervals"], score="MSE-30", step="updates"), "",
              "## REWO's initial phase", "",
              "| method | updates to leave it: IQM (95 % CI) | P(sooner than scratch) (95 % CI) "
              "| runs that never left it |", "|---|---|---|---|"]
    phase = summary["initial_phase"]
    for method, est in phase["updates_to_leave"].items():
        poi = phase["sooner_than_scratch"].get(method)
        sooner = "-" if poi is None else (f"{poi['probability']:.2f} [{poi['ci'][0]:.2f}, "
                                          f"{poi['ci'][1]:.2f}]")
        lines.append(f"| {method} | {est['iqm']:.0f} [{est['ci'][0]:.0f}, {est['ci'][1]:.0f}] "
                     f"| {sooner} | {phase['never_left'][method]} of {est['runs']} |")
    lines += ["", "A run that never left the phase counts at its budget of updates."]
    return "\n".join(lines) + "\n"


def main(cfg: Config) -> dict:
    if not cfg.base:
        raise SystemExit("error: --base CKPT is required (a pendulum-state checkpoint)")
    check_backend(cfg.backend)
    out = Path(cfg.out or f"runs/compare-{cfg.env}")
    cfg = dataclasses.replace(cfg, out=str(out))
    results = run_all(cfg)
    summary = summarise(results, cfg)
    write_comparison(out, summary, markdown(summary, cfg))
    plot(results, summary, out, f"{cfg.env}: sequence-model training")
    return summary


def cli(argv=None) -> dict:
    return plain_command(main, Config, argv, __doc__)


if __name__ == "__main__":
    cli()
