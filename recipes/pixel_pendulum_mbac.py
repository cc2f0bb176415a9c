"""Model-based actor-critic with a multi-level DVBF on the pixel pendulum: the main job.

Algorithm 1 of the thesis with Table B.3's loop: random warm-up data, world-model warm-up, then
one collected trajectory every N updates; each update trains the world model (REWO, and the
curriculum constraint for ``bu``), the reward model, and the actor-critic in imagined rollouts.

    python recipes/pixel_pendulum_mbac.py --preset cpu --out runs/mbac
    python recipes/pixel_pendulum_mbac.py --method bu --init-from runs/pend-state/checkpoint.pt
    python recipes/pixel_pendulum_mbac.py --resume runs/mbac          # continue a killed run

The run folder gets ``logs/`` (TorchRL logger), ``checkpoint.pt`` (everything to resume),
``replay/`` (the memory-mapped replay buffer), ``eval.json``, ``summary.json``, ``rewards.png``,
``world_model_curves.png`` and ``rollout.gif`` (real frames beside the model's reconstruction).
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import mbac_dssm  # noqa: F401,I001 -- first: sets MUJOCO_GL=egl before anything loads MuJoCo
import torch
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from mbac_dssm.agents.checkpoint import load_checkpoint, save_checkpoint
from mbac_dssm.agents.imagined_env import LatentImaginationEnv
from mbac_dssm.agents.mbac import (LatentAgent, evaluate_policy, make_replay_buffer,
                                   rollout_video, sample_windows)
from mbac_dssm.agents.online_filter import acting_env, acting_policy
from mbac_dssm.agents.presets import default_preset, mbac_preset, sequence_model_preset
from mbac_dssm.agents.transfer import (check_transferable, load_psi, transfer_payload,
                                       world_model_fisher)
from mbac_dssm.agents.world_model_training import WorldModelTrainer
from mbac_dssm.cli import fill_unset, parse_config
from mbac_dssm.data import episode_to_steps, obs_key_for
from mbac_dssm.envs import ENV_NAMES, get_task, make_env, standard_episode_steps
from mbac_dssm.envs.policies import UniformRandomPolicy
from mbac_dssm.evaluation.plots import plot_curves
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.modules.networks import resolve_conv_precision
from mbac_dssm.objectives import (METHODS, REWO, BayesianUpdateLoss, DVBFLoss,
                                  world_model_param_groups)
from mbac_dssm.objectives.actor_critic import ImaginedActorCriticLoss
from mbac_dssm.objectives.reward import RewardModelLoss


@dataclasses.dataclass
class Config:
    env: str = "pendulum-pixels"
    """task: pendulum-pixels, pendulum-pixels-heavy or pendulum-state"""
    method: str = "scratch"
    """world model: scratch (DVBF-REWO), pt (pre-trained ψ) or bu (ψ + curriculum constraint)"""
    init_from: str | None = None
    """checkpoint (sequence-model or MBAC run) whose ψ is loaded (pt, bu)"""
    agent_from: str | None = None
    """MBAC checkpoint whose actor and critic are loaded (the -Agent runs of Figure 5.9)"""
    out: str | None = None
    """run folder (default: runs/mbac-<env>-<method>-s<seed>)"""
    resume: str | None = None
    """continue the run in this folder from its last checkpoint; other flags are ignored except
    --env-steps and --minutes (to extend a finished run)"""
    seed: int = 0
    """seeds torch, the envs and the random policy"""
    preset: str | None = None
    """'full' (Table B.3, for a GPU) or 'cpu' (about 20 minutes on two cores); default follows
    the device"""
    device: str | None = None
    """torch device (default: cuda if available, else cpu)"""
    threads: int | None = None
    """CPU threads for torch"""
    env_steps: int | None = None
    """env steps (control steps; decisions x action repeat) to train for (preset)"""
    minutes: float | None = None
    """stop collecting after this many minutes, then evaluate and write the summary (preset:
    20 for cpu pixels, so that the main job ends within ~25 minutes on two cores)"""
    action_repeat: int = 4
    """control steps per decision"""
    traj_len: int | None = None
    """decisions per collected trajectory (Table B.3: 200)"""
    collect_every: int | None = None
    """updates between collected trajectories (Table B.3: 200)"""
    init_steps: int | None = None
    """decisions of uniform-random warm-up data (Table B.3: 4000)"""
    warmup_reset: str = "random"
    """start state of the warm-up trajectories: 'random' (uniform angle and velocity, the
    data collection of §4.1.2) or 'swingup' (DMC's start, at rest); the agent always acts from
    DMC's start"""
    warmup_updates: int | None = None
    """world-model-only updates before the actor-critic starts (Table B.3: 40000)"""
    buffer_size: int = 150_000
    """replay capacity in decisions (Table B.3: 150000)"""
    batch_size: int | None = None
    """windows per update (Table B.3: 128)"""
    seq_len: int | None = None
    """steps per window"""
    d_y: int | None = None
    """auxiliary observation size (§5.2: 32)"""
    d_z: int | None = None
    """latent state size (§5.2: 8)"""
    conv_channels: tuple[int, ...] | None = None
    """pixel encoder channels"""
    conv_precision: str = "auto"
    """precision of the frame convolutions: float32, bfloat16 (autocast; weights and losses stay
    float32), or auto: bfloat16 on a CPU with native AVX-512 BF16 (~1.25x more updates in the
    same minutes), float32 elsewhere"""
    lr_model: float = 5e-4
    """sequence-model (and reward-model) Adam learning rate (Table B.3)"""
    lr_actor: float = 1e-4
    """policy Adam learning rate (Table B.3)"""
    lr_critic: float = 3e-4
    """critic Adam learning rate (Table B.3)"""
    horizon: int = 15
    """imagination horizon H"""
    imagine_starts: int | None = None
    """posterior latents of the batch that start imagined rollouts (default: all B x T)"""
    gamma: float = 0.99
    """discount per decision"""
    lmbda: float = 0.95
    """λ of the λ-returns"""
    reward_balance: bool = True
    """weigh rewarded and unrewarded steps equally in the reward model's loss (sparse reward)"""
    reward_bound: bool = True
    """squash the reward model into the env's range, [0, action repeat] per decision (DMC
    rewards are in [0, 1] per control step); off: an unbounded regression"""
    entropy_coef: float = 1e-3
    """η of the actor's entropy bonus (keeps exploring while the sparse reward is unseen)"""
    target_tau: float = 0.01
    """Polyak rate of the target critic"""
    expl_noise: float = 0.3
    """std of the Gaussian noise added to the sampled action while collecting"""
    psi_lr_scale: float = 0.1
    """pt / bu: ψ's learning-rate scale during the initial phase"""
    zeta_rec: float | None = None
    """REWO threshold (the sequence-model preset of the env)"""
    lambda_rec_init: float | None = None
    """λ_rec^init"""
    initial_phase_means: bool = False
    """reconstruct through the latents' means during REWO's initial phase, draws in the main phase
    (see train_sequence_model.py and docs/results.md)"""
    zeta_bu: float | None = None
    """bu: ζ_bu"""
    lambda_bu_init: float | None = None
    """bu: λ_bu^init"""
    eval_every: int | None = None
    """env steps between evaluations"""
    eval_episodes: int = 3
    """episodes per evaluation (deterministic policy)"""
    final_episodes: int = 10
    """episodes of the final evaluation, for the agent and for the random policy (DMC's
    swing-up starts at a uniformly random angle, so a few episodes are noisy)"""
    checkpoint_every: int = 1000
    """updates between checkpoints"""
    logger: str = "csv"
    """TorchRL logger: csv, tensorboard or wandb"""
    progress: bool = True
    """show tqdm progress bars"""


def resolve(cfg: Config) -> Config:
    if cfg.env not in ENV_NAMES or get_task(cfg.env).domain != "pendulum":
        raise SystemExit(f"error: --env must be a pendulum task, got {cfg.env!r}")
    if cfg.method not in METHODS:
        raise SystemExit(f"error: unknown --method {cfg.method!r}; choose one of {list(METHODS)}")
    if cfg.method != "scratch" and not cfg.init_from:
        raise SystemExit(f"error: --method {cfg.method} needs --init-from a checkpoint")
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    preset = cfg.preset or default_preset(device)
    values = {**sequence_model_preset(cfg.env, preset), **mbac_preset(cfg.env, preset)}
    return fill_unset(cfg, values, device=device, preset=preset,
                      conv_precision=resolve_conv_precision(cfg.conv_precision, device),
                      out=cfg.out or f"runs/mbac-{cfg.env}-{cfg.method}-s{cfg.seed}")


class Run:
    """Everything one MBAC run holds, built from its config (fresh or from a checkpoint)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.out = Path(cfg.out)
        spec = get_task(cfg.env)
        self.obs_key = obs_key_for(spec.pixels)
        seq = sequence_model_preset(cfg.env, cfg.preset)
        make = lambda seed, steps, **kw: make_env(cfg.env, action_repeat=cfg.action_repeat,  # noqa
                                                  max_steps=steps, seed=seed, **kw)
        self.env = make(cfg.seed, cfg.traj_len)
        self.warmup_env = make(cfg.seed + 500, cfg.traj_len, reset_mode=cfg.warmup_reset)
        self.eval_len = standard_episode_steps(cfg.action_repeat)
        obs_shape = tuple(self.env.observation_spec[self.obs_key].shape)
        extra = {"conv_channels": cfg.conv_channels} if cfg.conv_channels else {}
        extra["conv_precision"] = cfg.conv_precision
        self.world_model = MultiLevelDVBF(WorldModelConfig(
            obs_shape=obs_shape, action_dim=1, d_y=cfg.d_y, d_z=cfg.d_z,
            obs_scale=seq["obs_scale"], **extra)).to(cfg.device)
        reward_range = (0.0, float(cfg.action_repeat)) if cfg.reward_bound else None
        self.agent = LatentAgent(cfg.d_z, self.env.action_spec,
                                 reward_range=reward_range).to(cfg.device)
        self.base = load_checkpoint(cfg.init_from) if cfg.init_from else None
        if self.base is not None:
            check_transferable(WorldModelConfig.from_dict(self.base["world_model_config"]),
                               self.world_model.config)
            load_psi(self.world_model, self.base["world_model"])
        if cfg.agent_from:
            self._load_agent(load_checkpoint(cfg.agent_from))
        # losses and optimisers
        self.rewo = REWO(cfg.zeta_rec, seq["nu_rec"], cfg.lambda_rec_init).to(cfg.device)
        self.model_loss = DVBFLoss(self.world_model, self.rewo,
                                   initial_phase_means=cfg.initial_phase_means)
        if spec.pixels:
            self.model_loss.set_keys(observation="pixels")
        self.reward_loss = RewardModelLoss(self.agent.reward_model, balance=cfg.reward_balance)
        curriculum = None
        if cfg.method == "bu":
            if "fisher" not in self.base:
                raise SystemExit(f"error: {cfg.init_from} holds no Fisher (ψ*, F)")
            curriculum = BayesianUpdateLoss(self.world_model, self.base["psi_star"],
                                            self.base["fisher"], zeta_bu=cfg.zeta_bu,
                                            nu_bu=seq["nu_bu"],
                                            lambda_init=cfg.lambda_bu_init).to(cfg.device)
        groups = world_model_param_groups(self.world_model, cfg.lr_model, method=cfg.method,
                                          psi_lr_scale=cfg.psi_lr_scale,
                                          lambda_bu_init=cfg.lambda_bu_init or 1.0)
        groups.append({"params": list(self.agent.reward_model.parameters()), "name": "reward",
                       "base_lr": cfg.lr_model, "lr": cfg.lr_model})
        self.model_trainer = WorldModelTrainer(self.model_loss, torch.optim.Adam(groups),
                                               curriculum=curriculum,
                                               extra_losses=[self.reward_loss])
        self.imagined = LatentImaginationEnv(self.world_model, self.agent.reward_model,
                                             device=cfg.device)
        self.ac_loss = ImaginedActorCriticLoss(self.agent.actor, self.agent.critic, self.imagined,
                                               horizon=cfg.horizon, gamma=cfg.gamma,
                                               lmbda=cfg.lmbda, entropy_coef=cfg.entropy_coef)
        from torchrl.objectives import SoftUpdate

        self.target_update = SoftUpdate(self.ac_loss, tau=cfg.target_tau)
        self.actor_opt = torch.optim.Adam(self.agent.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam(self.agent.critic.parameters(), lr=cfg.lr_critic)
        # acting: the filter runs inside the policy, its state inside the TensorDict
        from torchrl.modules import AdditiveGaussianModule

        noise = (AdditiveGaussianModule(self.env.action_spec, sigma_init=cfg.expl_noise,
                                        sigma_end=cfg.expl_noise, annealing_num_steps=1)
                 if cfg.expl_noise > 0 else None)
        self.acting_env = acting_env(self.env, self.world_model)
        self.explore_policy = acting_policy(self.world_model, self.agent.actor, self.obs_key,
                                            noise)
        self.policy = acting_policy(self.world_model, self.agent.actor, self.obs_key)
        self.eval_env = acting_env(make(cfg.seed + 1000, self.eval_len), self.world_model)
        self.replay = make_replay_buffer(self.out / "replay", cfg.buffer_size, cfg.seq_len)
        self.counters = {"updates": 0, "decisions": 0, "episodes": 0, "wall_s": 0.0}
        self.evals: list[dict] = []
        self.history: list[dict] = []

    def _load_agent(self, ckpt: dict) -> None:
        state = ckpt.get("agent")
        if state is None:
            raise SystemExit("error: --agent-from needs an MBAC checkpoint (it has no 'agent')")
        own = self.agent.state_dict()
        keep = {k: v for k, v in state.items() if k.startswith(("actor.", "critic."))}
        bad = [k for k, v in keep.items() if k not in own or own[k].shape != v.shape]
        if bad:
            raise SystemExit(f"error: --agent-from does not fit this agent ({bad[:3]}...): the "
                             f"latent size d_z must match")
        self.agent.load_state_dict(keep, strict=False)

    def sample(self):
        """A ``[B, T]`` batch of replayed windows (the run is its own loader)."""
        cfg = self.cfg
        return sample_windows(self.replay, cfg.batch_size, cfg.seq_len, cfg.device)

    @property
    def env_steps(self) -> int:
        return self.counters["decisions"] * self.cfg.action_repeat

    # -- Algorithm 1 ---------------------------------------------------------------------------
    def add_trajectory(self, rollout) -> None:
        """Lines 4-5: store one collected trajectory in the replay buffer."""
        steps = episode_to_steps(rollout, self.obs_key, self.counters["episodes"])
        self.replay.extend(steps)
        self.counters["episodes"] += 1
        self.counters["decisions"] += rollout.shape[0]

    def update(self, train_agent: bool) -> dict:
        """Line 6 (model learning) and lines 7-10 (policy and critic learning in imagination)."""
        cfg = self.cfg
        batch = self.sample()
        logs = self.model_trainer.step(batch)
        if train_agent:
            starts = batch.get("posterior").reshape(-1)
            if cfg.imagine_starts and cfg.imagine_starts < starts.shape[0]:
                starts = starts[torch.randperm(starts.shape[0], device=starts.device)[
                    :cfg.imagine_starts]]
            out = self.ac_loss(starts)
            self.actor_opt.zero_grad(set_to_none=True)
            self.critic_opt.zero_grad(set_to_none=True)
            (out["loss_actor"] + out["loss_value"]).backward()
            torch.nn.utils.clip_grad_norm_(self.agent.actor.parameters(), 100.0)
            torch.nn.utils.clip_grad_norm_(self.agent.critic.parameters(), 100.0)
            self.actor_opt.step()
            self.critic_opt.step()
            self.target_update.step()
            logs.update({k: float(v.detach()) for k, v in out.items()})
        self.counters["updates"] += 1
        return logs

    def evaluate(self, episodes: int | None = None) -> dict:
        cfg = self.cfg
        episodes = episodes or cfg.eval_episodes
        short = evaluate_policy(self.eval_env, self.policy, episodes=episodes,
                                max_steps=cfg.traj_len)
        standard = evaluate_policy(self.eval_env, self.policy, episodes=episodes,
                                   max_steps=self.eval_len)
        row = {"env_steps": self.env_steps, "updates": self.counters["updates"],
               "return_train_len": short["mean"], "return_standard": standard["mean"],
               "return_standard_std": standard["std"], "wall_s": self.counters["wall_s"]}
        self.evals.append(row)
        return row

    # -- checkpoints ---------------------------------------------------------------------------
    def state(self, final: dict | None = None) -> dict:
        return {"world_model": self.world_model.state_dict(),
                "world_model_config": self.world_model.config.as_dict(),
                "agent": self.agent.state_dict(), "ac_loss": self.ac_loss.state_dict(),
                "model_trainer": self.model_trainer.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "counters": dict(self.counters), "evals": self.evals, "history": self.history,
                "config": dataclasses.asdict(self.cfg), "env": self.cfg.env,
                "obs_key": self.obs_key, "torch_rng": torch.get_rng_state(), **(final or {})}

    def save(self, final: dict | None = None) -> None:
        self.replay.dumps(self.out / "replay")
        save_checkpoint(self.state(final), self.out / "checkpoint.pt")

    def restore(self, ckpt: dict) -> None:
        self.world_model.load_state_dict(ckpt["world_model"])
        self.agent.load_state_dict(ckpt["agent"])
        self.ac_loss.load_state_dict(ckpt["ac_loss"])
        self.model_trainer.load_state_dict(ckpt["model_trainer"])
        self.actor_opt.load_state_dict(ckpt["actor_opt"])
        self.critic_opt.load_state_dict(ckpt["critic_opt"])
        self.counters.update(ckpt["counters"])
        self.evals, self.history = list(ckpt["evals"]), list(ckpt["history"])
        torch.set_rng_state(ckpt["torch_rng"])
        self.replay.loads(self.out / "replay")


def saved_config(ckpt: dict, folder: str, **overrides) -> Config:
    """The config a checkpoint was written with, to continue (or inspect) the run in ``folder``."""
    saved = dict(ckpt["config"])
    saved["conv_channels"] = tuple(saved["conv_channels"]) if saved["conv_channels"] else None
    saved.setdefault("reward_bound", False)  # runs saved before the flag: unbounded model
    saved.setdefault("initial_phase_means", False)
    return Config(**{**saved, **overrides, "resume": folder, "out": folder})


def main(cfg: Config) -> dict:
    if cfg.resume:
        ckpt = load_checkpoint(Path(cfg.resume) / "checkpoint.pt")
        overrides = {k: getattr(cfg, k) for k in ("env_steps", "minutes")
                     if getattr(cfg, k) is not None}
        cfg = saved_config(ckpt, cfg.resume, progress=cfg.progress, **overrides)
    else:
        cfg = resolve(cfg)
        ckpt = None
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run = Run(cfg)
    if ckpt is not None:
        run.restore(ckpt)
    elif (run.out / "checkpoint.pt").exists():
        raise SystemExit(f"error: {run.out} already holds a run; --resume {run.out} to continue "
                         f"it, or choose another --out")
    run.out.mkdir(parents=True, exist_ok=True)

    from torchrl.collectors import Collector
    from torchrl.record.loggers import get_logger

    logger = get_logger(cfg.logger, logger_name=str(run.out), experiment_name="logs")
    random_policy = UniformRandomPolicy(run.env.action_spec, seed=cfg.seed)
    start = time.perf_counter() - run.counters["wall_s"]
    wall = lambda: time.perf_counter() - start  # noqa: E731
    bar = tqdm(total=cfg.env_steps, initial=run.env_steps, unit="env step",
               desc=f"MBAC {cfg.env} {cfg.method}", disable=not cfg.progress)

    # Warm-up data: uniformly random trajectories (Table B.3: 4000 decisions).
    while run.counters["decisions"] < cfg.init_steps:
        run.add_trajectory(run.warmup_env.rollout(cfg.traj_len, policy=random_policy,
                                                  break_when_any_done=False))
        bar.update(cfg.traj_len * cfg.action_repeat)
    # Warm-up phase of the world model (no policy learning yet).
    while run.counters["updates"] < cfg.warmup_updates:
        logs = run.update(train_agent=False)
        _log(run, logger, logs, bar, wall)
        if run.counters["updates"] % cfg.checkpoint_every == 0:
            run.counters["wall_s"] = wall()
            run.save()
    if not run.evals:
        run.counters["wall_s"] = wall()
        _report_eval(run, logger, run.evaluate())

    collector = Collector(run.acting_env, run.explore_policy, frames_per_batch=cfg.traj_len,
                          total_frames=-1, reset_at_each_iter=True,
                          exploration_type=ExplorationType.RANDOM)
    collected = iter(collector)
    next_eval = (run.env_steps // cfg.eval_every + 1) * cfg.eval_every
    while run.env_steps < cfg.env_steps:  # line 12: until the task is learnt
        for _ in range(cfg.collect_every):  # lines 6-11
            logs = run.update(train_agent=True)
            _log(run, logger, logs, bar, wall)
            if run.counters["updates"] % cfg.checkpoint_every == 0:
                run.counters["wall_s"] = wall()
                run.save()
        run.add_trajectory(next(collected))  # lines 4-5
        bar.update(cfg.traj_len * cfg.action_repeat)
        if run.env_steps >= next_eval:
            run.counters["wall_s"] = wall()
            _report_eval(run, logger, run.evaluate())
            next_eval += cfg.eval_every
        if cfg.minutes is not None and wall() > 60 * cfg.minutes:
            break
    collector.shutdown()
    bar.close()
    return finish(run, logger, wall())


def _log(run: Run, logger, logs: dict, bar, wall) -> None:
    n = run.counters["updates"]
    if n % 50 == 0 or n == 1:
        row = {"update": n, "env_steps": run.env_steps, "wall_s": wall(), **logs}
        run.history.append(row)
        for k, v in row.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                logger.log_scalar(f"train/{k}", v, step=n)
        bar.set_postfix(rec=f"{logs['rec']:.3g}", phase="init" if logs["initial_phase"]
                        else "main", ret=f"{run.evals[-1]['return_standard']:.0f}"
                        if run.evals else "-")


def _report_eval(run: Run, logger, row: dict) -> None:
    for k, v in row.items():
        logger.log_scalar(f"eval/{k}", v, step=row["env_steps"])
    tqdm.write(f"[eval] env steps {row['env_steps']}: return {row['return_standard']:.1f} "
               f"(standard {run.eval_len}-decision episode), {row['return_train_len']:.1f} "
               f"(training length)")


def finish(run: Run, logger, wall_s: float) -> dict:
    """Final evaluation against a random policy, ψ* and F for later transfer, pictures."""
    cfg = run.cfg
    run.counters["wall_s"] = wall_s
    final = run.evaluate(cfg.final_episodes)
    random = evaluate_policy(run.eval_env, UniformRandomPolicy(run.env.action_spec, seed=cfg.seed
                                                               + 7),
                             episodes=cfg.final_episodes, max_steps=run.eval_len,
                             deterministic=False)
    fisher = world_model_fisher(run.world_model, run, run.obs_key, batches=4)
    run.save(transfer_payload(run.world_model, fisher))
    summary = {
        "env": cfg.env, "method": cfg.method, "preset": cfg.preset, "seed": cfg.seed,
        "eval_return": final["return_standard"], "eval_return_std": final["return_standard_std"],
        "eval_return_train_len": final["return_train_len"], "random_return": random["mean"],
        "random_return_std": random["std"], "env_steps": run.env_steps,
        "decisions": run.counters["decisions"], "updates": run.counters["updates"],
        "wall_s": round(wall_s, 1), "initial_phase_ended_at": int(run.rewo.switched_at),
        "init_from": cfg.init_from, "agent_from": cfg.agent_from,
        "standard_episode_env_steps": run.eval_len * cfg.action_repeat,
    }
    (run.out / "summary.json").write_text(json.dumps(summary, indent=2))
    (run.out / "eval.json").write_text(json.dumps(run.evals, indent=2))
    plot_curves(run.evals, ["return_standard", "return_train_len"], run.out / "rewards.png",
                x_key="env_steps", title=f"{cfg.env} {cfg.method}: evaluation return "
                f"(random policy: {random['mean']:.1f})")
    plot_curves(run.history, ["rec", "kl_z", "lambda_rec", "reward_mse", "lambda_return",
                              "loss_value"], run.out / "world_model_curves.png",
                title=f"{cfg.env} {cfg.method}: training", log_keys=("lambda_rec",))
    rollout_video(run.eval_env, run.policy, run.world_model, run.obs_key,
                  run.out / "rollout.gif", max_steps=min(run.eval_len, 150),
                  reward_scale=cfg.action_repeat)
    return summary


if __name__ == "__main__":
    result = main(parse_config(Config, sys.argv[1:], description=__doc__))
    print(json.dumps(result, indent=2))
