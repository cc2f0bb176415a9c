"""The diagnostics of a trained run: ``python -m mbac_dssm.diagnostics`` lists and runs them, and a
diagnostic reads a real (tiny) run end to end."""
import importlib

import pytest

from mbac_dssm.diagnostics import NAMES
from mbac_dssm.diagnostics.__main__ import main


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished 100-env-step pendulum-state MBAC run from scratch (d_y 4, d_z 3)."""
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.recipes import train_mbac as mbac

    out = tmp_path_factory.mktemp("diagnostics") / "run"
    mbac.main(with_preset(mbac.Config, mbac_defaults, env="pendulum-state", preset="cpu",
                          out=str(out), env_steps=100, init_steps=40, warmup_updates=2,
                          traj_len=20, collect_every=2, eval_every=10_000, eval_episodes=1,
                          final_episodes=1, batch_size=4, seq_len=8, d_y=4, d_z=3,
                          fisher_batches=1, overlap_actor_critic=False, threads=1,
                          progress=False))
    return out


def test_without_a_name_the_list_gives_every_diagnostic_with_the_first_line_of_its_docstring(
        capsys):
    assert main([]) == 0
    listing = capsys.readouterr().out
    for name in NAMES:
        first = importlib.import_module(f"mbac_dssm.diagnostics.{name}").__doc__.splitlines()[0]
        assert f"{name}" in listing and first in listing


def test_an_unknown_name_is_refused_with_the_list(capsys):
    assert main(["no_such_diagnostic"]) == 2
    assert "error: no diagnostic 'no_such_diagnostic'" in capsys.readouterr().err


@pytest.mark.parametrize("name", NAMES)
def test_every_diagnostics_help_renders_under_its_own_command(name, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    assert exit_.value.code == 0
    assert f"usage: python -m mbac_dssm.diagnostics {name}" in capsys.readouterr().out


def test_a_run_measured_against_itself_as_base_is_aligned_and_one_without_a_base_is_refused(
        tiny_run, capsys):
    """transfer_alignment on a real run: its own checkpoint as the base filters the same states
    (the true cos θ, sin θ are the run's observations), so z is z_base as is."""
    main(["transfer_alignment", str(tiny_run), "--base", str(tiny_run / "checkpoint.pt"),
          "--episodes", "2", "--steps", "20"])
    out = capsys.readouterr().out
    assert "(2 random-action episodes of 20 decisions from random states)" in out
    assert "z = z_base as is (identity R²): 1.000" in out
    assert "best affine map z → z_base, R²: 1.000" in out
    from_z, from_base = out.split("mean |error|: ")[1].split(" from z_base")[0].split(" from z, ")
    assert from_z.rstrip("°") == from_base.rstrip("°")
    with pytest.raises(SystemExit, match="names no base"):  # a scratch run: no --init-from
        main(["transfer_alignment", str(tiny_run)])


def test_the_episodes_played_are_the_evaluations_whose_returns_it_reports():
    """The diagnostics read :func:`play_episodes`, the loop :func:`evaluate_policy` sums: the
    same starts and the same returns from the same seed."""
    from mbac_dssm.envs import make_env
    from mbac_dssm.evaluation.reference import SwingUpController
    from mbac_dssm.evaluation.rollouts import evaluate_policy, play_episodes

    envs = [make_env("pendulum-state", seed=3, max_steps=60) for _ in range(2)]
    played = play_episodes(envs[0], SwingUpController(), episodes=3, max_steps=60)
    report = evaluate_policy(envs[1], SwingUpController(), episodes=3, max_steps=60)
    for env in envs:
        env.close()
    returns = [float(td["next", "reward"].sum()) for td in played]
    assert [td.batch_size[0] for td in played] == [60, 60, 60]
    assert returns == report["returns"] and sum(returns) > 0
    assert len({float(td["physics_state"][0, 0]) for td in played}) == 3  # three starts
