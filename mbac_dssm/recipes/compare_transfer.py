"""Compare scratch / pt / bu sequence-model training on one target task (thesis §5.1).

    python recipes/compare_transfer.py --base runs/pend-dz3/checkpoint.pt --env cartpole-state \\
        --seeds 3 --updates 3000 --out runs/compare-cartpole

Every method trains on the same dataset with the same budget and seeds
(``recipes/train_sequence_model.py``; d_y and d_z come from the base checkpoint). The folder gets
one run folder per method and seed, and:

* ``curves.png``: validation MSE-30, NLL and KL-z against updates, mean ± spread over seeds
  (Figures 5.1 and 5.4);
* ``compare.json`` and ``compare.md``: per method the updates until the initial phase ends and
  the updates until the validation MSE-30 first reaches scratch's final one (median over
  seeds), per seed and averaged; final MSE-30, NLL, KL-z and probe R²;
* the latent manifolds of every run (``<method>-s<seed>/latent_manifold.png``, Figures 5.2, 5.3).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from typing import Literal

import numpy as np

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.presets import sequence_model_defaults, with_preset
from mbac_dssm.evaluation.plots import plot_seed_bands
from mbac_dssm.evaluation.report import write_comparison
from mbac_dssm.objectives import METHODS
from mbac_dssm.recipes import train_sequence_model as seq
from mbac_dssm.recipes.command import plain_command


@dataclasses.dataclass
class Config:
    base: str = ""
    """base-task checkpoint (a sequence-model or MBAC run on pendulum-state, with ψ* and F)"""
    env: str = "cartpole-state"
    """target task"""
    seeds: int = 3
    """seeds per method (0 .. seeds-1)"""
    updates: int = 3000
    """updates per run"""
    out: str | None = None
    """comparison folder (default: runs/compare-<env>)"""
    data: str | None = None
    """target dataset folder (default: the recipe's, collected if missing)"""
    methods: tuple[str, ...] = METHODS
    """methods to compare"""
    val_every: int | None = None
    """updates between validations (default: updates / 15)"""
    preset: str = "auto"
    """sequence-model preset: cpu, full or auto (full on a GPU)"""
    threads: int | None = None
    """CPU threads"""
    conv_precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """frame convolutions of pixel models: float32 or bfloat16 (see train_sequence_model.py)"""
    progress: bool = True
    """tqdm bars"""


def run_all(cfg: Config) -> dict[str, list[dict]]:
    base = load_checkpoint(cfg.base)
    wm_cfg = base["world_model_config"]
    out = Path(cfg.out or f"runs/compare-{cfg.env}")
    val_every = cfg.val_every or max(25, cfg.updates // 15)
    results: dict[str, list[dict]] = {m: [] for m in cfg.methods}
    for seed in range(cfg.seeds):
        for method in cfg.methods:
            run_dir = out / f"{method}-s{seed}"
            if (run_dir / "summary.json").is_file():  # resumable comparison: keep finished runs
                summary = json.loads((run_dir / "summary.json").read_text())
            elif (run_dir / "checkpoint.pt").is_file():  # a killed run continues
                summary = seq.main(seq.Resume(str(run_dir), progress=cfg.progress))
            else:
                summary = seq.main(with_preset(
                    seq.Config, sequence_model_defaults, env=cfg.env, data=cfg.data,
                    out=str(run_dir), updates=cfg.updates, seed=seed, method=method,
                    init_from=None if method == "scratch" else cfg.base,
                    d_y=wm_cfg["d_y"], d_z=wm_cfg["d_z"], k_init=wm_cfg["k_init"],
                    val_every=val_every, preset=cfg.preset, threads=cfg.threads,
                    conv_precision=cfg.conv_precision, progress=cfg.progress))
            history = json.loads((run_dir / "history.json").read_text())
            results[method].append({"summary": summary, "val": [r for r in history
                                                                  if "val_mse30" in r]})
    return results


def first_reach(val_rows: list[dict], target: float) -> int | None:
    """The first validated update whose MSE-30 is at most ``target`` (None: never)."""
    for row in val_rows:
        if row["val_mse30"] <= target:
            return int(row["update"])
    return None


def summarise(results: dict[str, list[dict]]) -> dict:
    # the median: an untrained transition can make one scratch seed's MSE-30 diverge (10^6 on
    # pixels), which would make a mean reference meaningless
    scratch_final = (float(np.median([r["val"][-1]["val_mse30"] for r in results["scratch"]]))
                     if "scratch" in results else None)
    table = {}
    for method, runs in results.items():
        ends = [r["summary"]["initial_phase_ended_at"] for r in runs]
        reach = [first_reach(r["val"], scratch_final) for r in runs] if scratch_final else []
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
    return {"scratch_final_val_mse30": scratch_final, "methods": table}


def _mean(xs):
    return float(np.mean(xs)) if xs else None


def plot(results: dict[str, list[dict]], out: Path, title: str) -> Path:
    panels = {}
    for key, label in (("val_mse30", "MSE-30"), ("val_nll", "NLL"), ("val_kl_z", "KL-z")):
        panels[label] = {}
        for method, runs in results.items():
            n = min(len(r["val"]) for r in runs)
            xs = [row["update"] for row in runs[0]["val"][:n]]
            panels[label][method] = (xs, [[row[key] for row in r["val"][:n]] for r in runs])
    return plot_seed_bands(panels, out, x_label="updates", title=title,
                           log_panels=("MSE-30", "KL-z"))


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
    lines += ["", "-1: the initial phase never ended; None: never reached."]
    return "\n".join(lines) + "\n"


def main(cfg: Config) -> dict:
    if not cfg.base:
        raise SystemExit("error: --base CKPT is required (a pendulum-state checkpoint)")
    out = Path(cfg.out or f"runs/compare-{cfg.env}")
    cfg = dataclasses.replace(cfg, out=str(out))
    results = run_all(cfg)
    summary = summarise(results)
    write_comparison(out, summary, markdown(summary, cfg))
    plot(results, out / "curves.png", f"{cfg.env}: sequence-model training")
    return summary


def cli(argv=None) -> dict:
    return plain_command(main, Config, argv, __doc__)


if __name__ == "__main__":
    cli()
