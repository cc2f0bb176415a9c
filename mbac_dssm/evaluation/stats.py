"""``stats``: interval estimates over seeds that a reviewer can trust (Agarwal et al., 2021).

Three or five seeds give a mean ± std that says little; following "Deep Reinforcement Learning at
the Edge of the Statistical Precipice" (the ``rliable`` library), a comparison reports, with every
seed one run of the one task:

* the **interquartile mean** (IQM: the mean of the middle 50 % of the runs' scores, robust to one
  diverged seed) with a stratified-bootstrap confidence interval;
* the **probability of improvement** P(X > Y) of a method over the baseline (the Mann-Whitney U
  statistic over pairs of runs, ties counting a half) at *matched* steps, the last step every run
  of both methods was evaluated at, with its bootstrap interval;
* **sample-efficiency curves**: the IQM and its interval at every step every run was evaluated at;
* **steps to reach a score** R: per run the first evaluated step at R or better (None: never),
  and their median and IQM over the runs that reached it; with a ``window`` of K, the first step
  where the mean of it and the K − 1 evaluations before it is (a sustained reach: one noisy
  evaluation of a few episodes does not place it).

A run's curve is ``{step: score}`` (env steps or updates). Scores are better high unless
``higher_is_better=False`` (an MSE), which only turns the probability of improvement and the
reach test around. The bootstrap is seeded and its number of resamples a parameter.

Example::

    >>> finals = {"scratch": [10.0, 30.0, 20.0], "bu": [40.0, 50.0, 45.0]}
    >>> curves = {m: [{0: 0.0, 100: x} for x in xs] for m, xs in finals.items()}
    >>> report = interval_report(finals, curves, target=35.0, reps=200)
    >>> report["final"]["bu"]["iqm"], report["improvement"]["bu"]["probability"]
    (45.0, 1.0)
    >>> report["reach"]["bu"]["reached"], report["reach"]["scratch"]["reached"]
    (3, 0)
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Mapping, Sequence

import numpy as np
import scipy.stats

Curve = Mapping[int, float]
"""one run's evaluations: ``{step: score}``"""


@dataclasses.dataclass
class IntervalConfig:
    """The flags of a recipe whose report has interval estimates (its config subclasses this)."""

    bootstrap_reps: int = 2000
    """stratified-bootstrap resamples of every confidence interval"""
    bootstrap_seed: int = 0
    """seed of the bootstrap (the same seed and runs give the same intervals)"""


def _rliable():
    """``rliable``'s ``library`` and ``metrics`` (a clear error if it is missing)."""
    try:
        from rliable import library, metrics
    except ImportError as error:  # pragma: no cover - part of the plots and tests extras
        raise ImportError("interval estimates need rliable: pip install 'mbac_dssm[plots]'"
                          ) from error
    return library, metrics


@contextlib.contextmanager
def _seeded(seed: int):
    """NumPy's global generator seeded for the block, then restored: rliable 1.2's stratified
    bootstrap draws its resamples there (not from the ``random_state`` it is given)."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _runs(scores: Sequence[float]) -> np.ndarray:
    """Scores as rliable's ``(runs, tasks)`` matrix with one task."""
    return np.asarray(scores, dtype=float).reshape(-1, 1)


def iqm(scores: Sequence[float]) -> float:
    """The interquartile mean: the 25 %-trimmed mean of the pooled scores."""
    return float(_rliable()[1].aggregate_iqm(_runs(scores)))


def iqm_interval(scores: Sequence[float], *, reps: int = 2000, seed: int = 0,
                 confidence: float = 0.95) -> dict:
    """``iqm`` of ``scores`` (one per run) and its stratified-bootstrap ``ci`` [low, high]."""
    library, metrics = _rliable()
    with _seeded(seed):
        point, ci = library.get_interval_estimates(
            {"x": _runs(scores)}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
            confidence_interval_size=confidence)
    return {"iqm": float(point["x"][0]), "ci": [float(ci["x"][0, 0]), float(ci["x"][1, 0])],
            "runs": len(scores)}


def probability_of_improvement(x: Sequence[float], y: Sequence[float], *,
                               higher_is_better: bool = True, reps: int = 2000, seed: int = 0,
                               confidence: float = 0.95) -> dict:
    """P(X > Y) of runs ``x`` over runs ``y`` (P(X < Y) when lower is better) and its ``ci``,
    each method's runs resampled independently."""
    library, metrics = _rliable()
    sign = 1.0 if higher_is_better else -1.0
    with _seeded(seed):
        point, ci = library.get_interval_estimates(
            {"xy": [sign * _runs(x), sign * _runs(y)]},
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=reps,
            confidence_interval_size=confidence)
    return {"probability": float(point["xy"][0]),
            "ci": [float(ci["xy"][0, 0]), float(ci["xy"][1, 0])]}


def matched_steps(curves: Sequence[Curve]) -> list[int]:
    """The steps every curve was evaluated at, in order."""
    return sorted(set.intersection(*(set(c) for c in curves))) if curves else []


def iqm_curve(curves: Sequence[Curve], *, reps: int = 2000, seed: int = 0,
              confidence: float = 0.95) -> dict:
    """The IQM over runs and its interval at every matched step: ``steps``, ``iqm``, ``ci_low``,
    ``ci_high`` and the number of ``runs`` (rliable's sample-efficiency curve)."""
    library, _ = _rliable()
    steps = matched_steps(curves)
    if not steps:
        return {"steps": [], "iqm": [], "ci_low": [], "ci_high": [], "runs": len(curves)}
    scores = np.array([[[c[s] for s in steps]] for c in curves], dtype=float)  # runs, 1, steps

    def per_step_iqm(s: np.ndarray) -> np.ndarray:  # aggregate_iqm at every step at once
        return scipy.stats.trim_mean(s.reshape(-1, s.shape[-1]), 0.25, axis=0)

    with _seeded(seed):
        point, ci = library.get_interval_estimates({"x": scores}, per_step_iqm, reps=reps,
                                                   confidence_interval_size=confidence)
    return {"steps": steps, "iqm": point["x"].tolist(), "ci_low": ci["x"][0].tolist(),
            "ci_high": ci["x"][1].tolist(), "runs": len(curves)}


def steps_to_reach(curve: Curve, target: float, *, higher_is_better: bool = True,
                   window: int = 1) -> int | None:
    """The first evaluated step whose score is at ``target`` or better (None: never); with a
    ``window`` of K > 1 the score is the mean of the step's evaluation and the K − 1 before it,
    so the first K − 1 steps cannot reach."""
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    steps = sorted(curve)
    scores = np.asarray([curve[s] for s in steps], dtype=float)
    for i in range(window - 1, len(steps)):
        score = scores[i - window + 1:i + 1].mean()
        if (score >= target) if higher_is_better else (score <= target):
            return int(steps[i])
    return None


def reach_summary(curves: Sequence[Curve], target: float, *, higher_is_better: bool = True,
                  window: int = 1) -> dict:
    """``steps_to_reach`` of every run (``per_run``), how many ``reached`` of how many ``runs``,
    and the ``median`` and ``iqm`` over the runs that reached (None when none did)."""
    per_run = [steps_to_reach(c, target, higher_is_better=higher_is_better, window=window)
               for c in curves]
    hit = [s for s in per_run if s is not None]
    return {"target": target, "window": window, "per_run": per_run, "reached": len(hit),
            "runs": len(per_run),
            "median": float(np.median(hit)) if hit else None,
            "iqm": iqm(hit) if hit else None}


def interval_report(finals: Mapping[str, Sequence[float]],
                    curves: Mapping[str, Sequence[Curve]], *, target: float | None,
                    baseline: str = "scratch", higher_is_better: bool = True, reps: int = 2000,
                    seed: int = 0, confidence: float = 0.95, reach_window: int = 1) -> dict:
    """Every estimate of the module for a comparison.

    Args:
        finals: per method the final score of every run.
        curves: per method every run's ``{step: score}`` evaluations.
        target: the score R of ``reach`` (None: no reach summary).
        reach_window: ``reach`` on the mean of this many consecutive evaluations.
        baseline: the method the others' probability of improvement is against.
        higher_is_better: False for errors (the improvement is then P(X < Y)).
        reps, seed, confidence: the bootstrap's resamples, seed and coverage.

    Returns:
        ``final`` (per method ``iqm``, ``ci``, ``runs``), ``improvement`` (per method but the
        baseline: ``probability``, ``ci``, ``at`` the matched step, or None without one),
        ``curves`` (per method :func:`iqm_curve`), ``reach`` (per method :func:`reach_summary`)
        and ``bootstrap`` (how the intervals were made).
    """
    boot = dict(reps=reps, seed=seed, confidence=confidence)
    report = {
        "final": {m: iqm_interval(xs, **boot) for m, xs in finals.items()},
        "improvement": {},
        "curves": {m: iqm_curve(cs, **boot) for m, cs in curves.items()},
        "reach": ({m: reach_summary(cs, target, higher_is_better=higher_is_better,
                                    window=reach_window)
                   for m, cs in curves.items()} if target is not None else {}),
        "baseline": baseline, "higher_is_better": higher_is_better,
        "bootstrap": {**boot, "method": "percentile, stratified over runs (seeds), one task"},
    }
    for method, runs in curves.items():
        if method == baseline or baseline not in curves:
            continue
        steps = matched_steps([*runs, *curves[baseline]])
        if not steps:
            report["improvement"][method] = None
            continue
        at = steps[-1]
        report["improvement"][method] = {"at": at, **probability_of_improvement(
            [c[at] for c in runs], [c[at] for c in curves[baseline]],
            higher_is_better=higher_is_better, **boot)}
    return report


def interval_markdown(report: dict, *, score: str, step: str) -> list[str]:
    """The report as markdown lines: one table row per method."""
    pct = f"{100 * report['bootstrap']['confidence']:.0f} %"
    base, better = report["baseline"], ">" if report["higher_is_better"] else "<"
    target = next((r["target"] for r in report["reach"].values()), None)
    window = next((r["window"] for r in report["reach"].values()), 1)
    over = f" (mean of {window} evaluations)" if window > 1 else ""
    lines = [f"| method | IQM of the final {score} ({pct} CI) | P({score} {better} {base}'s) "
             f"at matched {step} ({pct} CI) | {step} to reach {score} "
             f"{'≥' if report['higher_is_better'] else '≤'} {_num(target)}{over}: median (IQM), "
             f"runs that reached |", "|---|---|---|---|"]
    for method, final in report["final"].items():
        poi = report["improvement"].get(method)
        reach = report["reach"].get(method)
        lines.append(
            f"| {method} | {_num(final['iqm'])} [{_num(final['ci'][0])}, {_num(final['ci'][1])}]"
            f" | {'-' if poi is None else _poi(poi)} | "
            f"{'-' if reach is None else _reach(reach)} |")
    b = report["bootstrap"]
    lines += ["", f"IQM: the mean of the middle 50 % of the runs (seeds); intervals: {b['reps']} "
              f"stratified-bootstrap resamples over runs (seed {b['seed']}, rliable); P(X "
              f"{better} Y): the share of run pairs where X is better, ties a half, at the last "
              f"evaluation ({step}) that every run of both methods had."]
    return lines


def _poi(poi: dict) -> str:
    return f"{poi['probability']:.2f} [{poi['ci'][0]:.2f}, {poi['ci'][1]:.2f}] at {poi['at']}"


def _reach(reach: dict) -> str:
    if not reach["reached"]:
        return f"never (0 of {reach['runs']})"
    return (f"{reach['median']:.0f} ({reach['iqm']:.0f}), {reach['reached']} of "
            f"{reach['runs']}")


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"
