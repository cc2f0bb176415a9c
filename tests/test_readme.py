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
