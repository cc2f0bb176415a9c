"""Model-based actor-critic on the raw-state pendulum (angles, no velocity): the base task.

The same loop as ``pixel_pendulum_mbac.py`` (Algorithm 1) with ``--env pendulum-state`` as the
default. Its checkpoint carries the trained agent (for ``--agent-from``, the -Agent runs of
Figure 5.9) and ψ* with the Fisher (for ``--init-from`` with ``--method pt|bu``):

    python recipes/pendulum_state_mbac.py --out runs/mbac-state
    python recipes/pixel_pendulum_mbac.py --method bu --init-from runs/mbac-state/checkpoint.pt
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pixel_pendulum_mbac as mbac  # noqa: E402

from mbac_dssm.cli import parse_config  # noqa: E402


@dataclasses.dataclass
class Config(mbac.Config):
    env: str = "pendulum-state"
    """task (default: the raw-state pendulum, the base task of every transfer)"""


if __name__ == "__main__":
    result = mbac.main(parse_config(Config, sys.argv[1:], description=__doc__))
    print(json.dumps(result, indent=2))
