"""What every training recipe's command line does: parse (a fresh run with the env's preset, or
``--resume RUN``), run, and turn the package's own errors into one ``error:`` line."""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from mbac_dssm.agents.checkpoint import NonFiniteCheckpointError, last_good_checkpoint
from mbac_dssm.agents.transfer import TransferMismatchError
from mbac_dssm.agents.world_model_training import NonFiniteLossError
from mbac_dssm.cli import ConfigError, check_fields, error_boundary, parse_config
from mbac_dssm.data import DataError

RUN_ERRORS = (TransferMismatchError, NonFiniteLossError, NonFiniteCheckpointError, DataError)
"""the package's own errors, printed as one ``error:`` line; anything else keeps its traceback"""


@dataclasses.dataclass
class ResumeRun:
    """``--resume RUN``: continue a run with the config saved in its folder."""

    resume: str
    """run folder to continue from its last checkpoint (every other value comes from its saved
    config, except the budget flags below)"""
    minutes: float | None = None
    """a new wall-time limit in minutes, counted from the run's start (default: the saved one)"""
    progress: bool = True
    """show tqdm progress bars"""

    def validate(self) -> None:
        """Refuse bad extensions and a folder without a checkpoint before anything is built."""
        check_fields(self, non_negative=("minutes",))
        if not (Path(self.resume) / "checkpoint.pt").is_file():
            raise ConfigError(f"--resume {self.resume}: no checkpoint.pt there to continue")


def run_command(main: Callable, config_cls: type, resume_cls: type, defaults_for: Callable,
                argv: Sequence[str] | None, description: str | None):
    """Parse ``argv`` into ``resume_cls`` (when it names ``--resume``) or ``config_cls`` (with the
    preset's defaults), run ``main`` on it and return its result. A non-finite loss names the
    last good checkpoint to resume from."""
    argv = list(sys.argv[1:] if argv is None else argv)
    run: dict[str, str] = {}

    def note(error: BaseException) -> str:
        return last_good_checkpoint(run["folder"]) if (
            isinstance(error, NonFiniteLossError) and run) else ""

    with error_boundary(*RUN_ERRORS, note=note):
        if any(a == "--resume" or a.startswith("--resume=") for a in argv):
            cfg = parse_config(resume_cls, argv, description=description)
            run["folder"] = cfg.resume
        else:
            cfg = parse_config(config_cls, argv, defaults_for=defaults_for,
                               description=description)
            run["folder"] = cfg.out
        return main(cfg)


def plain_command(main: Callable, config_cls: type, argv: Sequence[str] | None,
                  description: str | None) -> dict:
    """A recipe without presets or resume (the comparisons): parse, run, print the summary."""
    summary = main(parse_config(config_cls, argv, description=description))
    print(json.dumps(summary, indent=2))
    return summary
