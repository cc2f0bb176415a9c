"""The sweep that launches a comparison's runs (local processes or Ray tasks) and the interval
estimates of the comparison reports, against their closed forms."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.stats

from mbac_dssm.evaluation.stats import (interval_markdown, interval_report, iqm, iqm_curve,
                                        iqm_interval, matched_steps,
                                        probability_of_improvement, reach_summary,
                                        steps_to_reach)
from mbac_dssm.recipes.sweep import Run, run_sweep

REPS = 200
"""bootstrap resamples in these tests (the recipes' default is 2000)"""


# ---------------------------------------------------------------- interval estimates

def test_iqm_is_the_quarter_trimmed_mean_of_the_pooled_scores():
    x = np.random.default_rng(0).normal(size=13) ** 3  # heavy tails: trimming matters
    assert iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25))
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # the mean of 3, 4, 5, 6
    assert iqm([1.0, 2.0, 1e6, 3.0]) == pytest.approx(2.5)  # a diverged seed does not count


def test_iqm_interval_contains_the_estimate_and_repeats_with_its_seed_only():
    scores = np.random.default_rng(1).normal(100.0, 30.0, size=10)
    state = np.random.get_state()
    a = iqm_interval(scores, reps=REPS, seed=3)
    assert a == iqm_interval(scores, reps=REPS, seed=3)  # reproducible
    assert a["ci"] != iqm_interval(scores, reps=REPS, seed=4)["ci"]  # the seed is the source
    assert np.array_equal(np.random.get_state()[1], state[1])  # the caller's RNG untouched
    assert a["ci"][0] <= a["iqm"] <= a["ci"][1]
    assert a["iqm"] == pytest.approx(scipy.stats.trim_mean(scores, 0.25)) and a["runs"] == 10
    one = iqm_interval([7.0], reps=REPS)  # one seed: nothing to resample
    assert one["iqm"] == 7.0 and one["ci"] == [7.0, 7.0]


def test_probability_of_improvement_is_the_share_of_run_pairs_won():
    dominating = probability_of_improvement([5.0, 6.0, 7.0], [1.0, 2.0, 3.0], reps=REPS)
    assert dominating == {"probability": 1.0, "ci": [1.0, 1.0]}
    same = probability_of_improvement([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], reps=REPS)
    assert same["probability"] == 0.5 and same["ci"][0] <= 0.5 <= same["ci"][1]
    # pairs (3, 1) (4, 1) (4, 3.5) won, (3, 3.5) lost: 3 of 4; a tie counts a half
    assert probability_of_improvement([3.0, 4.0], [1.0, 3.5], reps=REPS)["probability"] == 0.75
    assert probability_of_improvement([2.0], [2.0, 1.0], reps=REPS)["probability"] == 0.75
    lower = probability_of_improvement([0.1, 0.2], [0.5, 0.6], higher_is_better=False, reps=REPS)
    assert lower["probability"] == 1.0  # a smaller error is the improvement


def test_iqm_curve_is_the_iqm_at_every_step_every_run_was_evaluated_at():
    curves = [{0: 1.0, 10: 5.0, 20: 9.0}, {0: 2.0, 10: 7.0}, {0: 3.0, 10: 6.0, 30: 1.0},
              {0: 0.0, 10: 100.0}]
    assert matched_steps(curves) == [0, 10]
    c = iqm_curve(curves, reps=REPS)
    assert c["steps"] == [0, 10] and c["runs"] == 4
    assert c["iqm"] == pytest.approx([1.5, 6.5])  # middle two of (0, 1, 2, 3) and (5, 6, 7, 100)
    for lo, mid, hi in zip(c["ci_low"], c["iqm"], c["ci_high"]):
        assert lo <= mid <= hi


def test_steps_to_reach_is_the_first_evaluation_at_the_target_or_better():
    run = {300: 500.0, 100: 120.0, 200: 710.0, 400: 800.0}
    assert steps_to_reach(run, 700.0) == 200  # in step order, not dict order
    assert steps_to_reach(run, 900.0) is None
    assert steps_to_reach({1: 0.5, 2: 0.09, 3: 0.2}, 0.1, higher_is_better=False) == 2
    # a window of 2: the mean of consecutive evaluations in step order, the window's last step
    noisy = {300: 800.0, 100: 0.0, 200: 600.0, 400: 650.0}
    assert steps_to_reach(noisy, 700.0, window=2) == 300  # (600 + 800) / 2
    assert steps_to_reach(noisy, 750.0, window=2) is None  # 700, 725 at best
    assert steps_to_reach(noisy, 0.0, window=4) == 400  # the first 3 steps cannot reach
    with pytest.raises(ValueError, match="window"):
        steps_to_reach(noisy, 0.0, window=0)
    summary = reach_summary([run, {100: 700.0}, {100: 10.0}, {100: 0.0, 500: 750.0}], 700.0)
    assert summary["per_run"] == [200, 100, None, 500]
    assert (summary["reached"], summary["runs"], summary["median"]) == (3, 4, 200.0)
    assert summary["iqm"] == pytest.approx(scipy.stats.trim_mean([200, 100, 500], 0.25))


def test_improvement_is_measured_at_the_last_step_both_methods_reached():
    finals = {"scratch": [10.0, 20.0], "bu": [5.0, 6.0]}
    curves = {"scratch": [{100: 1.0, 200: 10.0}, {100: 2.0, 200: 20.0}],
              "bu": [{100: 50.0, 200: 5.0, 300: 6.0}, {100: 60.0, 200: 6.0}]}
    report = interval_report(finals, curves, target=40.0, reps=REPS)
    assert report["improvement"]["bu"]["at"] == 200
    assert report["improvement"]["bu"]["probability"] == 0.0  # bu loses every pair at 200
    assert "scratch" not in report["improvement"]
    assert report["final"]["bu"]["iqm"] == pytest.approx(5.5)
    assert report["reach"]["bu"]["per_run"] == [100, 100]
    assert report["reach"]["scratch"]["reached"] == 0 and report["reach"]["scratch"]["iqm"] is None
    assert report == interval_report(finals, curves, target=40.0, reps=REPS)  # seeded
    json.dumps(report)  # plain numbers only: it goes into compare.json
    sustained = interval_report(finals, curves, target=40.0, reps=REPS, reach_window=2)
    assert sustained["reach"]["bu"]["per_run"] == [None, None]  # 27.5 and 33 at best
    assert "≥ 40 (mean of 2 evaluations)" in "\n".join(
        interval_markdown(sustained, score="return", step="env steps"))


# ---------------------------------------------------------------- the sweep, with cheap commands

def _python(code: str) -> tuple[str, ...]:
    return (sys.executable, "-c", code)


def test_local_sweep_logs_each_run_skips_finished_ones_and_names_the_failed(tmp_path):
    done = tmp_path / "done"
    done.mkdir()
    (done / "summary.json").write_text("{}")
    runs = [Run("ok", _python("print('hello')"), str(tmp_path / "ok")),
            Run("done", _python("raise SystemExit(5)"), str(done)),
            Run("bad", _python("import sys; print('boom'); sys.exit(3)"), str(tmp_path / "bad"))]
    with pytest.raises(SystemExit, match=r"runs failed: bad \(exit 3, see .*bad/run.log\)$"):
        run_sweep(runs, "local", jobs=2, progress=False)
    assert (tmp_path / "ok" / "run.log").read_text().splitlines()[1] == "hello"
    assert (tmp_path / "bad" / "run.log").read_text().startswith("$ ")  # the command line first
    assert not (done / "run.log").exists()  # a finished run is reused, not launched
    assert run_sweep(runs[:2], "local", progress=False) == runs[:1]


def test_ray_backend_without_ray_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(SystemExit, match=r"pip install '\.\[ray\]'"):
        run_sweep([Run("a", _python("pass"), str(tmp_path / "a"))], "ray")


def test_the_local_backend_never_imports_ray(tmp_path):
    code = ("import sys; from mbac_dssm.recipes.sweep import Run, run_sweep; "
            f"run_sweep([Run('a', (sys.executable, '-c', 'pass'), {str(tmp_path / 'a')!r})], "
            "'local', progress=False); assert 'ray' not in sys.modules, 'ray imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.fixture(scope="module")
def ray_instance():
    """A 2-CPU local Ray instance shared by the Ray tests (the sweep uses it, then leaves it)."""
    import ray  # a test dependency: CI must have it, so no importorskip

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_sweep_packs_runs_by_their_declared_cpus_and_names_the_failed(ray_instance,
                                                                          tmp_path):
    stamp = ("import sys, time; open(sys.argv[1], 'w').write(str(time.time())); time.sleep(0.6); "
             "open(sys.argv[2], 'w').write(str(time.time()))")

    def timed(name, cpus):
        folder = tmp_path / name
        return Run(name, (*_python(stamp), str(folder / "start"), str(folder / "end")),
                   str(folder), cpus=cpus)

    wide = [timed("wide0", 2), timed("wide1", 2)]  # each takes both CPUs: one after the other
    assert run_sweep(wide, "ray", progress=False) == wide
    (a0, a1), (b0, b1) = [[float((tmp_path / n / s).read_text()) for s in ("start", "end")]
                          for n in ("wide0", "wide1")]
    assert a1 <= b0 or b1 <= a0
    gpus = "import os; print(repr(os.environ.get('CUDA_VISIBLE_DEVICES')))"
    failing = [Run("bad", _python("raise SystemExit(4)"), str(tmp_path / "bad")),
               Run("ok", _python(gpus), str(tmp_path / "ok"), gpus=0)]
    with pytest.raises(SystemExit, match=r"runs failed: bad \(exit 4, see .*bad/run.log\)$"):
        run_sweep(failing, "ray", progress=False)
    # the other run ended too; declaring no GPU, it saw none
    assert (tmp_path / "ok" / "run.log").read_text().splitlines()[1] == "''"
    assert ray_instance.is_initialized()  # a caller's instance is left running


# ---------------------------------------------------------------- a real comparison, both ways

def _tiny_state_base(folder):
    """A 4-update pendulum-state sequence model (d_y 4, d_z 3) with ψ* and F in ``folder``."""
    from mbac_dssm.agents.presets import sequence_model_defaults, with_preset
    from mbac_dssm.data import collect_dataset
    from mbac_dssm.recipes import train_sequence_model as seq

    collect_dataset("pendulum-state", episodes=6, steps=40, out=folder / "data", progress=False)
    seq.main(with_preset(seq.Config, sequence_model_defaults, env="pendulum-state",
                         data=str(folder / "data"), out=str(folder / "base"), updates=4, d_y=4,
                         d_z=3, batch_size=4, seq_len=8, val_every=100, fisher_batches=1,
                         progress=False, threads=1))
    return folder / "base" / "checkpoint.pt"


@pytest.mark.slow
def test_ray_and_local_backends_give_the_same_report_for_the_same_runs(ray_instance, tmp_path):
    """2 methods x 2 seeds of tiny MBAC runs, once as Ray tasks and once as local processes, in
    two folders: runs are deterministic given their seed, so the reports must be equal."""
    from mbac_dssm.recipes import compare_mbac as compare

    tiny = ("--init-steps 40 --warmup-updates 2 --traj-len 20 --collect-every 2 --eval-every 80 "
            "--eval-episodes 1 --final-episodes 2 --batch-size 4 --seq-len 8 --env-steps 240")
    cfg = compare.Config(base=str(_tiny_state_base(tmp_path)), env="pendulum-state",
                         seeds=(0, 1), methods=("scratch", "bu"), run_args=tiny, threads=1,
                         bootstrap_reps=REPS, reach_return=1.0, backend="ray", cpus_per_run=1,
                         out=str(tmp_path / "ray"))
    via_ray = compare.main(cfg)
    via_local = compare.main(dataclasses.replace(cfg, backend="local", jobs=2,
                                                 out=str(tmp_path / "local")))
    for name in ("compare.json", "compare.md"):
        assert (tmp_path / "ray" / name).read_text() == (tmp_path / "local" / name).read_text()
    assert via_ray == via_local
    intervals = via_ray["intervals"]
    assert set(intervals["improvement"]) == {"bu"} and intervals["improvement"]["bu"]["at"] == 240
    for method in ("scratch", "bu"):
        runs = [json.loads((tmp_path / "ray" / f"{method}-s{s}" / "summary.json").read_text())
                for s in (0, 1)]
        assert [r["seed"] for r in runs] == [0, 1] and all(r["env_steps"] == 240 for r in runs)
        final = intervals["final"][method]
        assert final["iqm"] == pytest.approx(np.mean([r["eval_return"] for r in runs]))  # n=2
        assert final["ci"][0] <= final["iqm"] <= final["ci"][1]
        assert intervals["curves"][method]["steps"] == [160, 240]
        assert (tmp_path / "ray" / f"{method}-s0" / "run.log").read_text().startswith("$ ")
    assert "## Interval estimates" in (tmp_path / "ray" / "compare.md").read_text()
    for name in ("returns.png", "returns_iqm.png"):
        assert (tmp_path / "ray" / name).stat().st_size > 5000
