"""Model-based actor-critic with a multi-level DVBF on any task (``--env``): Algorithm 1.

Random warm-up data, a world-model warm-up, then one collected trajectory every N updates; each
update trains the world model (REWO, and the curriculum constraint for ``bu``), the reward model,
and the actor-critic in imagined rollouts (Table B.3's loop)::

    python recipes/train_mbac.py --preset cpu --out runs/mbac
    python recipes/train_mbac.py --method bu --init-from runs/mbac-state/checkpoint.pt
    python recipes/train_mbac.py --resume runs/mbac          # continue a killed run
    python recipes/train_mbac.py --env pendulum-state --print-config

The run folder gets ``logs/`` (TorchRL logger, :mod:`mbac_dssm.recipes.logs`; the rollout video
is logged there too), ``checkpoint.pt`` and ``config.json``
(everything to resume), ``replay-<decisions>/`` (the replay snapshot the checkpoint names;
``.replay-live/`` is scratch), ``eval.json``,
``summary.json``, ``rewards.png``, ``world_model_curves.png`` and ``rollout.gif`` (real frames
beside the model's reconstruction).
"""
from __future__ import annotations

import dataclasses
import json

import mbac_dssm  # noqa: F401,I001 -- first: picks MuJoCo's GL backend before anything loads it
import torch

from mbac_dssm.agents.checkpoint import claim_run_folder
from mbac_dssm.agents.mbac import Clock, MBACAgent, MBACConfig, summary_of
from mbac_dssm.agents.presets import mbac_defaults
from mbac_dssm.evaluation.plots import plot_curves
from mbac_dssm.evaluation.rollouts import rollout_frames, write_gif
from mbac_dssm.recipes.command import ResumeRun, run_command
from mbac_dssm.recipes.logs import log_video, logger_state, make_logger
from mbac_dssm.recipes.progress import Progress


Config = MBACConfig
"""the recipe's flags: every field of :class:`~mbac_dssm.agents.mbac.MBACConfig`"""


@dataclasses.dataclass
class Resume(ResumeRun):
    """``--resume RUN``: continue a run with the config saved in its folder."""

    env_steps: int | None = None
    """extend the run to this many env steps (default: the saved value)"""


def start(cfg: MBACConfig | Resume) -> MBACAgent:
    """A fresh run, or the one in ``--resume`` continued from its checkpoint; every value is
    checked first, nothing is built for a config that cannot run."""
    cfg.validate()
    if isinstance(cfg, Resume):
        extend = {k: getattr(cfg, k) for k in ("env_steps", "minutes")
                  if getattr(cfg, k) is not None}
        return MBACAgent.resume(cfg.resume, progress=cfg.progress, **extend)
    claim_run_folder(cfg.out)
    torch.manual_seed(cfg.seed)
    return MBACAgent(cfg)


def main(cfg: MBACConfig | Resume) -> dict:
    """Run (or resume) one MBAC run to its end; its summary. The updates use ``--threads``, or
    the threads torch has when it starts (one fewer with ``--overlap-actor-critic``, whose
    worker takes a core of its own); the count torch had is restored when the run ends, so
    that a stage run after it in the same process (the curriculum's pixel stage after its
    state base) starts from the machine's, not from this run's."""
    agent = start(cfg)
    threads = torch.get_num_threads()
    if agent.cfg.threads:
        torch.set_num_threads(agent.cfg.threads)
    elif agent.cfg.overlap_actor_critic:
        torch.set_num_threads(max(1, threads - 1))
    try:
        return _run(agent)
    finally:
        torch.set_num_threads(threads)


def _run(agent: MBACAgent) -> dict:
    cfg = agent.cfg
    logger = make_logger(cfg, agent.out, agent.logger_state)  # a resumed one: as checkpointed
    clock = Clock(agent.counters["wall_s"])
    progress = Progress(agent, logger, clock)

    # Warm-up data: uniformly random trajectories (Table B.3: 4000 decisions), kept at once.
    agent.collect_warmup(on_trajectory=lambda: progress.collected(main_loop=False))
    progress.checkpoint()
    progress.time_parts()  # what an update costs here: the ETA before the main loop runs
    # Warm-up phase of the world model (no policy learning yet).
    agent.warm_up(on_update=progress.updated, on_restart=progress.restarted)
    if not agent.evals:
        progress.evaluated()

    collector = agent.collector()
    trajectories = iter(collector)
    progress.main_loop()
    while not (stopped_by := agent.stop_reason() or progress.out_of_time()):  # line 12
        while agent.cycle_updates < agent.updates_per_cycle:  # lines 6-11: model, policy, critic
            progress.updated(agent.update(train_agent=True))
        agent.add_trajectories(next(trajectories))  # lines 4-5: act (one env per worker), store
        progress.collected()
    collector.shutdown(close_env=False)  # the agent's envs: the final evaluation uses them
    progress.close(stopped_by)
    summary = finish(agent, logger, clock, stopped_by)
    agent.close()  # the worker processes of --collect-workers end here
    logger.shutdown()
    return summary


def finish(agent: MBACAgent, logger, clock: Clock, stopped_by: str) -> dict:
    """Final evaluation against a random policy, ψ* and F for later transfer, pictures."""
    cfg = agent.cfg
    agent.counters["wall_s"] = clock()
    final = agent.evaluate(cfg.final_episodes)
    random = agent.evaluate_random(cfg.final_episodes)
    agent.save({**agent.transfer_payload(), "logger": logger_state(logger)})
    summary = summary_of(agent, final, random, stopped_by)
    (agent.out / "summary.json").write_text(json.dumps(summary, indent=2))
    (agent.out / "eval.json").write_text(json.dumps(agent.evals, indent=2))
    plot_curves(agent.evals, ["return_standard", "return_train_len"], agent.out / "rewards.png",
                x_key="env_steps", title=f"{cfg.env} {cfg.method}: evaluation return "
                f"(random policy: {random['mean']:.1f})")
    plot_curves(agent.history, ["rec", "kl_z", "lambda_rec", "reward_mse", "lambda_return",
                                "loss_value"], agent.out / "world_model_curves.png",
                title=f"{cfg.env} {cfg.method}: training", log_keys=("lambda_rec",))
    frames = rollout_frames(agent.eval_env, agent.policy, agent.world_model, agent.obs_key,
                            max_steps=min(agent.eval_len, 150), reward_scale=cfg.action_repeat)
    write_gif(frames, agent.out / "rollout.gif")
    log_video(logger, "eval/rollout", frames, step=agent.env_steps)
    return summary


def cli(config_cls: type = Config, argv=None, description: str = __doc__) -> dict:
    """The recipe's command line: parse (with the env's preset), check, run, print the summary;
    the package's errors end it with one ``error:`` line and exit code 2."""
    result = run_command(main, config_cls, Resume, mbac_defaults, argv, description)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    cli()
