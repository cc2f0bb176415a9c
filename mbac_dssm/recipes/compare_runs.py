"""Compare finished MBAC run folders in labelled arms: return curves, finals, and the env steps
each arm needs to reach a return.

    python recipes/compare_runs.py \\
        --arms fresh=runs/heavy-fresh-s0,runs/heavy-fresh-s1 \\
               agent=runs/heavy-agent-s0,runs/heavy-agent-s1 \\
        --reach-return 500 --out runs/compare-heavy

For runs launched by hand with different flags per arm (the heavy pixel pendulum with and without
the pixel agent's actor and critic, Figure 5.9 of the thesis), what
:mod:`~mbac_dssm.recipes.compare_mbac` writes for its methods: ``returns.png`` (mean and min-max
over an arm's runs), ``returns_iqm.png``, ``compare.json`` and ``compare.md`` with every run's
final return, the interval estimates of :mod:`mbac_dssm.evaluation.stats` against the
``--baseline`` arm (default: the first), and per arm the env steps until the evaluation return
first reaches ``--reach-return`` (every run, their median) beside its ratio to the baseline's
(a bound, "< x", where no baseline run reached it: the median over its shortest run's env steps);
``--reach-window K`` asks for the mean of K consecutive evaluations at R instead (a sustained
reach: evaluations of a few episodes are noisy, one lucky one does not place it).
Reads each folder's ``summary.json`` and ``eval.json`` (written when a run ends, also when
``--minutes`` stops it); the folders are not changed.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from mbac_dssm.cli import ConfigError, error_boundary
from mbac_dssm.evaluation.report import write_comparison
from mbac_dssm.evaluation.stats import IntervalConfig, interval_markdown, interval_report
from mbac_dssm.recipes.command import plain_command
from mbac_dssm.recipes.compare_mbac import final_model_mse, mse_cell, plot, return_curves


@dataclasses.dataclass
class Config(IntervalConfig):
    arms: tuple[str, ...] = ()
    """one LABEL=RUN[,RUN...] per arm: its label and its finished run folders (one per seed)"""
    baseline: str = ""
    """the arm the others are compared with (default: the first)"""
    reach_return: float = 500.0
    """the return R of "env steps to reach R" (the first evaluation at R or more)"""
    reach_window: int = 1
    """reach R on the mean of this many consecutive evaluations (the step: the window's last)"""
    out: str = "runs/compare-runs"
    """folder for the figures and the report"""

    def parsed_arms(self) -> dict[str, list[Path]]:
        """``{label: [run folder, ...]}`` in the order given; a clear error for a bad entry."""
        if self.reach_window < 1:
            raise ConfigError(f"--reach-window must be at least 1, got {self.reach_window}")
        arms: dict[str, list[Path]] = {}
        for arm in self.arms:
            label, sep, folders = arm.partition("=")
            runs = [Path(f) for f in folders.split(",") if f]
            if not sep or not label or not runs:
                raise ConfigError(f"--arms {arm!r}: write LABEL=RUN[,RUN...]")
            if label in arms:
                raise ConfigError(f"--arms: the label {label!r} is given twice")
            for run in runs:
                missing = [f for f in ("summary.json", "eval.json") if not (run / f).is_file()]
                if missing:
                    raise ConfigError(f"--arms {label}: {run} has no {' or '.join(missing)} "
                                      "(not a finished run folder)")
            arms[label] = runs
        if not arms:
            raise ConfigError("--arms: give at least one LABEL=RUN[,RUN...]")
        if self.baseline and self.baseline not in arms:
            raise ConfigError(f"--baseline {self.baseline!r} is not one of {list(arms)}")
        return arms


def load(arms: dict[str, list[Path]]) -> dict[str, list[dict]]:
    """Per arm every run's ``seed``, ``summary`` and ``evals`` (compare_mbac's results)."""
    results = {}
    for label, runs in arms.items():
        results[label] = []
        for run in runs:
            summary = json.loads((run / "summary.json").read_text())
            results[label].append({"seed": summary.get("seed"), "run": str(run),
                                   "summary": summary,
                                   "evals": json.loads((run / "eval.json").read_text())})
    return results


def summarise(results: dict[str, list[dict]], cfg: Config) -> dict:
    """The runs' finals, the interval report against the baseline and the reach ratios."""
    baseline = cfg.baseline or next(iter(results))
    finals = {a: [r["summary"]["eval_return"] for r in runs] for a, runs in results.items()}
    intervals = interval_report(finals, return_curves(results), target=cfg.reach_return,
                                baseline=baseline, reps=cfg.bootstrap_reps,
                                seed=cfg.bootstrap_seed, reach_window=cfg.reach_window)
    base_median = intervals["reach"][baseline]["median"]
    base_steps = min(r["summary"]["env_steps"] for r in results[baseline])
    arms = {}
    for arm, runs in results.items():
        median = intervals["reach"][arm]["median"]
        arms[arm] = {
            "runs": [r["run"] for r in runs], "seeds": [r["seed"] for r in runs],
            "eval_return": finals[arm], "eval_return_mean": float(np.mean(finals[arm])),
            "env_steps": [r["summary"]["env_steps"] for r in runs],
            "updates": [r["summary"]["updates"] for r in runs],
            "model_mse30": final_model_mse(runs),
            "reach_env_steps": intervals["reach"][arm]["per_run"],
            "reach_ratio_to_baseline": (median / base_median
                                        if median is not None and base_median else None),
            # the baseline never reached R: the ratio is below median / its shortest run's steps
            "reach_ratio_below": (median / base_steps
                                  if median is not None and base_median is None else None),
        }
    return {"baseline": baseline, "reach_return": cfg.reach_return,
            "reach_window": cfg.reach_window, "arms": arms,
            "intervals": intervals}


def markdown(summary: dict) -> str:
    r, base, window = summary["reach_return"], summary["baseline"], summary["reach_window"]
    first = ("the first evaluation at the return or above" if window == 1 else
             f"the first evaluation where the mean of it and the {window - 1} before it is at "
             "the return or above")
    lines = ["# MBAC runs compared by arm", "",
             f"| arm | runs (seed) | final return per run | env steps, updates | env steps to "
             f"reach {r:g} per run | median / {base}'s | final model MSE-30 per run |",
             "|---|---|---|---|---|---|---|"]
    for arm, row in summary["arms"].items():
        runs = ", ".join(f"`{run}` ({seed})" for run, seed in zip(row["runs"], row["seeds"]))
        ratio, below = row["reach_ratio_to_baseline"], row["reach_ratio_below"]
        ratio = f"{ratio:.2f}" if ratio is not None else f"< {below:.2f}" if below else "-"
        lines.append(
            f"| {arm} | {runs} | {', '.join(f'{x:.1f}' for x in row['eval_return'])} | "
            f"{', '.join(f'{s} ({u})' for s, u in zip(row['env_steps'], row['updates']))} | "
            f"{', '.join('never' if s is None else str(s) for s in row['reach_env_steps'])} | "
            f"{ratio} | {mse_cell(row['model_mse30'])} |")
    lines += ["", "Returns: the deterministic policy on the standard 1000-env-step episode; "
              f"reach: {first} (never: not within the run; "
              f"where no {base} run reached it the ratio is a bound: the median over the "
              f"env steps of {base}'s shortest run).", "", "## Interval estimates", "",
              *interval_markdown(summary["intervals"], score="return", step="env steps")]
    return "\n".join(lines) + "\n"


def main(cfg: Config) -> dict:
    results = load(cfg.parsed_arms())
    summary = summarise(results, cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_comparison(out, summary, markdown(summary))
    plot(results, summary, out, "MBAC evaluation return by arm")
    return summary


def cli(argv=None) -> dict:
    with error_boundary():
        return plain_command(main, Config, argv, __doc__)


if __name__ == "__main__":
    cli()
