"""Model-based actor-critic on the raw-state pendulum (angles, no velocity): the base task.

The same loop as :mod:`mbac_dssm.recipes.train_mbac` (Algorithm 1) with
``--env pendulum-state`` as the default. Its checkpoint carries the trained agent (for
``--agent-from``, the -Agent runs of Figure 5.9) and ψ* with the Fisher (for ``--init-from``
with ``--method pt|bu``)::

    python recipes/pendulum_state_mbac.py --out runs/mbac-state
    python recipes/train_mbac.py --method bu --init-from runs/mbac-state/checkpoint.pt
"""
from __future__ import annotations

import dataclasses

from mbac_dssm.agents.mbac import MBACConfig
from mbac_dssm.agents.world_model_training import EnvName
from mbac_dssm.recipes import train_mbac


@dataclasses.dataclass
class Config(MBACConfig):
    env: EnvName = "pendulum-state"
    """task (default: the raw-state pendulum, the base task of every transfer)"""


def cli(argv=None) -> dict:
    return train_mbac.cli(Config, argv, description=__doc__)


if __name__ == "__main__":
    cli()
