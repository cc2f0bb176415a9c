"""Model-based actor-critic with a multi-level DVBF on the pixel pendulum: Algorithm 1.

Random warm-up data, a world-model warm-up, then one collected trajectory every N updates; each
update trains the world model (REWO, and the curriculum constraint for ``bu``), the reward model,
and the actor-critic in imagined rollouts (Table B.3's loop)::

    python recipes/pixel_pendulum_mbac.py --preset cpu --out runs/mbac
    python recipes/pixel_pendulum_mbac.py --method bu --init-from runs/mbac-state/checkpoint.pt
    python recipes/pixel_pendulum_mbac.py --resume runs/mbac          # continue a killed run
    python recipes/pixel_pendulum_mbac.py --env pendulum-state --print-config

The run folder gets ``logs/`` (TorchRL logger, :mod:`mbac_dssm.recipes.logs`; the rollout video
is logged there too), ``checkpoint.pt`` and ``config.json``
(everything to resume), ``replay-<decisions>/`` (the replay snapshot the checkpoint names;
``.replay-live/`` is scratch), ``eval.json``,
``summary.json``, ``rewards.png``, ``world_model_curves.png`` and ``rollout.gif`` (real frames
beside the model's reconstruction).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import math

import mbac_dssm  # noqa: F401,I001 -- first: picks MuJoCo's GL backend before anything loads it
import torch
from tqdm.auto import tqdm

from mbac_dssm.agents.checkpoint import claim_run_folder
from mbac_dssm.agents.mbac import Clock, MBACAgent, MBACConfig, summary_of
from mbac_dssm.agents.presets import mbac_defaults
from mbac_dssm.evaluation.plots import plot_curves
from mbac_dssm.evaluation.rollouts import rollout_frames, write_gif
from mbac_dssm.recipes.command import ResumeRun, run_command
from mbac_dssm.recipes.logs import log_video, logger_state, make_logger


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
    agent = start(cfg)
    cfg = agent.cfg
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    logger = make_logger(cfg, agent.out, agent.logger_state)  # a resumed one: as checkpointed
    clock = Clock(agent.counters["wall_s"])
    progress = Progress(agent, logger, clock)

    # Warm-up data: uniformly random trajectories (Table B.3: 4000 decisions), kept at once.
    agent.collect_warmup(on_trajectory=progress.collected)
    progress.checkpoint()
    # Warm-up phase of the world model (no policy learning yet).
    while agent.updates < cfg.warmup_updates:
        progress.updated(agent.update(train_agent=False))
    if not agent.evals:
        progress.evaluated()

    collector = agent.collector()
    trajectories = iter(collector)
    progress.pace_from_here()
    while agent.env_steps < cfg.env_steps and not progress.out_of_time():  # line 12
        while agent.cycle_updates < agent.updates_per_cycle:  # lines 6-11: model, policy, critic
            progress.updated(agent.update(train_agent=True))
        agent.add_trajectories(next(trajectories))  # lines 4-5: act (one env per worker), store
        progress.collected()
    collector.shutdown(close_env=False)  # the agent's envs: the final evaluation uses them
    progress.close()
    summary = finish(agent, logger, clock)
    agent.close()  # the worker processes of --collect-workers end here
    logger.shutdown()
    return summary


class PacedBar(tqdm):
    """A bar whose rate, and so its ETA, is ``pace`` (env steps per second of the run's clock),
    not tqdm's smoothed rate of its own refreshes: with a binding ``--minutes`` cap the ETA is
    the cap's minutes left. ``0`` (until the main loop's first trajectory) shows both as '?':
    the warm-up's pace says nothing of the main loop's."""

    pace = 0.0

    @property
    def format_dict(self):
        return {**super().format_dict, "rate": self.pace}


class Progress:
    """The run's bar (real budget: env steps, and minutes when capped), logged rows every
    ``log_every`` updates, evaluations every ``eval_every`` env steps, checkpoints (with the
    logger's state) every ``checkpoint_every`` updates.

    With ``--minutes`` the bar's total is the env steps the run will reach: ``--env-steps``, or
    fewer where the minutes left, at the pace of the last ``pace_window`` trajectories, end the
    run first; so its percentage and ETA are the run's, not those of an ``--env-steps`` the cap
    never lets it reach. Its rate (and ETA) is that pace too, capped or not; before the main
    loop they are '?', and the world model's warm-up updates count up in the postfix."""

    pace_window = 20

    def __init__(self, agent: MBACAgent, logger, clock: Clock):
        self.agent, self.logger, self.clock = agent, logger, clock
        cfg = agent.cfg
        self.bar = PacedBar(total=cfg.env_steps, initial=agent.env_steps, unit="env step",
                            desc=f"MBAC {cfg.env} {cfg.method}", disable=not cfg.progress)
        self.paces: collections.deque[tuple[float, int]] = collections.deque(
            maxlen=self.pace_window + 1)  # (clock, env steps) from pace_from_here() on
        self.next_eval = (agent.env_steps // cfg.eval_every + 1) * cfg.eval_every
        self.postfix: dict[str, str] = {}
        self.saved_at = (agent.updates, agent.env_steps) if agent.counters["episodes"] else None

    def pace_from_here(self) -> None:
        """Measure the pace from now on (the main loop's: warm-up data comes without updates,
        the world model's warm-up without data)."""
        self.paces.clear()
        self.paces.append((self.clock(), self.agent.env_steps))

    def out_of_time(self) -> bool:
        minutes = self.agent.cfg.minutes
        return bool(minutes) and self.clock() > 60 * minutes

    def updated(self, logs: dict) -> None:
        agent, cfg = self.agent, self.agent.cfg
        n = agent.updates
        if n % cfg.log_every == 0 or n == 1:
            row = {"update": n, "env_steps": agent.env_steps, "wall_s": self.clock(), **logs}
            agent.history.append(row)
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.logger.log_scalar(f"train/{k}", v, step=n)
            self.postfix.update(rec=f"{logs['rec']:.3g}",
                                phase="init" if logs["initial_phase"] else "main")
            if n <= cfg.warmup_updates:
                self.postfix["warm-up"] = f"{n}/{cfg.warmup_updates}"
            else:
                self.postfix.pop("warm-up", None)
            self._show()
        if n % cfg.checkpoint_every == 0:
            self.checkpoint()

    def checkpoint(self) -> None:
        """Save the run unless the last checkpoint already holds this state."""
        agent = self.agent
        if self.saved_at != (agent.updates, agent.env_steps):
            agent.counters["wall_s"] = self.clock()
            agent.save({"logger": logger_state(self.logger)})
            self.saved_at = (agent.updates, agent.env_steps)

    def collected(self) -> None:
        agent = self.agent
        if self.paces:
            self.paces.append((self.clock(), agent.env_steps))
            self._fit_total()
        self.bar.update(agent.env_steps - self.bar.n)
        if agent.env_steps >= self.next_eval and agent.updates > 0:
            self.evaluated()

    def _fit_total(self) -> None:
        """The bar's rate, the recent pace, and its total: the env steps reached when
        ``--env-steps`` or ``--minutes`` ends the run, whichever comes first at that pace."""
        cfg = self.agent.cfg
        (t0, n0), (t1, n1) = self.paces[0], self.paces[-1]
        if t1 <= t0 or n1 <= n0:
            return
        self.bar.pace = (n1 - n0) / (t1 - t0)
        if cfg.minutes:
            left = max(0.0, 60 * cfg.minutes - t1)
            self.bar.total = min(cfg.env_steps, n1 + int(self.bar.pace * left))

    def evaluated(self) -> None:
        agent = self.agent
        agent.counters["wall_s"] = self.clock()
        row = agent.evaluate()
        every = agent.cfg.eval_every
        self.next_eval = (agent.env_steps // every + 1) * every
        for k, v in row.items():
            self.logger.log_scalar(f"eval/{k}", v, step=row["env_steps"])
        self.postfix["ret"] = f"{row['return_standard']:.0f}"
        self._show()
        tqdm.write(f"[eval] env steps {row['env_steps']}: return {row['return_standard']:.1f} "
                   f"(standard {agent.eval_len}-decision episode), "
                   f"{row['return_train_len']:.1f} (training length)")

    def _show(self) -> None:
        minutes = self.agent.cfg.minutes
        if minutes:
            self.postfix["time"] = f"{self.clock() / 60:.1f}/{minutes:g} min"
        self.bar.set_postfix(self.postfix)  # redraws: the bar moves between trajectories too

    def close(self) -> None:
        if self.out_of_time():  # the minutes are spent: the env steps reached were the budget's
            self.bar.total = self.bar.n
            self.bar.refresh()
        self.bar.close()


def finish(agent: MBACAgent, logger, clock: Clock) -> dict:
    """Final evaluation against a random policy, ψ* and F for later transfer, pictures."""
    cfg = agent.cfg
    agent.counters["wall_s"] = clock()
    final = agent.evaluate(cfg.final_episodes)
    random = agent.evaluate_random(cfg.final_episodes)
    agent.save({**agent.transfer_payload(), "logger": logger_state(logger)})
    summary = summary_of(agent, final, random)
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
