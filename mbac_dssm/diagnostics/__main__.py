"""``python -m mbac_dssm.diagnostics NAME [ARGS]``: run one diagnostic of a trained run
(``NAME --help``: its command line); without a name, or with ``--help``, the list."""
from __future__ import annotations

import importlib
import sys

from mbac_dssm.diagnostics import NAMES

USAGE = "usage: python -m mbac_dssm.diagnostics NAME [ARGS]   (NAME --help: what it takes)"


def listing() -> str:
    """The usage line and each diagnostic's name with the first line of its docstring."""
    rows = [f"  {name:<20} {_module(name).__doc__.splitlines()[0]}" for name in NAMES]
    return "\n".join([USAGE, "", "diagnostics:", *rows])


def _module(name: str):
    return importlib.import_module(f"mbac_dssm.diagnostics.{name}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(listing())
        return 0
    if argv[0] not in NAMES:
        print(f"{listing()}\n\nerror: no diagnostic {argv[0]!r}", file=sys.stderr)
        return 2
    _module(argv[0]).main(argv[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
