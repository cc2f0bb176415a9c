"""What the diagnostics share: a run read from a copy of its folder, its evaluation's episodes,
and their command lines."""
from __future__ import annotations

import argparse
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import torch
from tensordict import TensorDictBase

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.evaluation.rollouts import play_episodes


def diagnostic_parser(module: str, doc: str) -> argparse.ArgumentParser:
    """The command line of the diagnostic in ``module`` (its ``__name__``), ``doc`` its help."""
    name = module.rsplit(".", 1)[-1]
    return argparse.ArgumentParser(prog=f"python -m mbac_dssm.diagnostics {name}",
                                   description=doc,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


@contextmanager
def resumed_copy(run: str | Path, **overrides) -> Iterator[MBACAgent]:
    """The MBAC run in folder ``run`` as of its checkpoint (:meth:`MBACAgent.resume`, with
    ``overrides``), resumed from a copy: resuming tidies a folder and empties its live replay,
    so the run is not changed and may still be training. Closed on leaving."""
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(run, f"{tmp}/run", ignore=shutil.ignore_patterns(".replay-live"))
        agent = MBACAgent.resume(f"{tmp}/run", **overrides)
        try:
            yield agent
        finally:
            agent.close()


def evaluation_episodes(agent: MBACAgent, policy, episodes: int, seed: int
                        ) -> list[TensorDictBase]:
    """``episodes`` standard episodes of ``policy`` (e.g. the run's ``agent.policy``: the filter
    and the actor) on the run's evaluation env from DMC's start, deterministic, torch seeded
    with ``seed``: the evaluation's episodes (:func:`~mbac_dssm.evaluation.rollouts.
    play_episodes`), one TensorDict ``[T]`` each."""
    torch.manual_seed(seed)
    return play_episodes(agent.eval_env, policy, episodes=episodes, max_steps=agent.eval_len)
