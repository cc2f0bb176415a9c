"""The README's reuse snippet runs as written."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_reuse_snippet_runs():
    text = README.read_text()
    section = text[text.index("## Reusing the parts"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)  # noqa: S102 -- our own README
    assert scope["traj"]["next", "reward"].shape == (12, 15, 1)
    assert scope["out"]["loss_rec"].requires_grad


def test_every_recipes_help_renders(capsys):
    """``--help`` formats every flag's help (a stray ``%`` in a docstring breaks argparse)."""
    import importlib

    import pytest

    for name in ("compare_mbac", "compare_runs", "compare_transfer", "curriculum_mbac",
                 "pendulum_state_mbac", "train_mbac", "train_sequence_model"):
        cli = importlib.import_module(f"mbac_dssm.recipes.{name}").cli
        with pytest.raises(SystemExit) as exit_:
            cli(argv=["--help"])
        assert exit_.value.code == 0, name
        assert "usage:" in capsys.readouterr().out, name


def test_help_says_each_default_once(capsys):
    """A flag whose docstring says its default in words gets no ``(default: None)`` after it;
    one whose docstring does not gets the parser's value appended."""
    import pytest

    from mbac_dssm.recipes.train_mbac import cli

    with pytest.raises(SystemExit):
        cli(argv=["--resume", "some-run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "counted from the run's start (default: the saved one)" in text
    assert "(default: the saved one) (default: None)" not in text
    assert "show tqdm progress bars (default: True)" in text


def test_the_mbac_flags_read_in_sections_and_print_config_groups_them_the_same(capsys):
    """``--help`` shows the MBAC recipe's flags under one heading per part of the method, and
    ``--print-config`` the same sections; every field lands in exactly one."""
    import dataclasses
    import json

    import pytest

    from mbac_dssm.agents.mbac import MBACConfig
    from mbac_dssm.recipes.train_mbac import cli

    titles = ["run and budget", "world model", "REWO", "transfer and curriculum", "agent",
              "imagination", "exploration", "collection", "evaluation", "logging"]
    with pytest.raises(SystemExit):
        cli(argv=["--env", "pendulum-state", "--help"])
    text = capsys.readouterr().out
    where = [text.index(f"\n{title}:\n") for title in titles]
    assert where == sorted(where) and "\nother:\n" not in text
    with pytest.raises(SystemExit):
        cli(argv=["--env", "pendulum-state", "--print-config"])
    printed = json.loads(capsys.readouterr().out)
    assert list(printed) == titles
    fields = [name for section in printed.values() for name in section]
    assert sorted(fields) == sorted(f.name for f in dataclasses.fields(MBACConfig))
    assert printed["run and budget"]["env"] == "pendulum-state"


def test_the_old_recipe_name_is_the_same_command():
    from mbac_dssm.recipes import pixel_pendulum_mbac, train_mbac

    assert pixel_pendulum_mbac.cli is train_mbac.cli and pixel_pendulum_mbac.main is train_mbac.main
