"""Model-based actor-critic (Algorithm 1, Table B.3): the config and the agent that runs it.

:class:`MBACAgent` holds one run: the envs (collection, random warm-up, evaluation), the world
model with its trainer (REWO, the curriculum for ``bu``, the reward model), the actor-critic with
its trainer, the replay buffer on disk, and the acting policies (the DVBF filter runs inside the
policy). Its methods are the lines of Algorithm 1; a recipe strings them together::

    agent = MBACAgent(MBACConfig(env="pendulum-state", preset="cpu", out="runs/x"))
    agent.collect_warmup()                          # random warm-up data
    agent.warm_up()                                 # world-model updates (--warmup-restarts)
    for trajectories in agent.collector():          # lines 4-5: act in the real env
        while agent.cycle_updates < agent.updates_per_cycle:  # lines 6-11: learn
            agent.update(train_agent=True)
        agent.add_trajectories(trajectories)        # one per worker (--collect-workers)

Every value it uses is a field of :class:`MBACConfig`; ``checkpoint.pt`` and ``config.json``
carry the config, and :meth:`MBACAgent.resume` rebuilds a run from its folder alone.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import json
import shutil
import time
from pathlib import Path
from typing import ClassVar, Literal

import torch
from tensordict import TensorDictBase
from torchrl.envs import DeviceCastTransform, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from mbac_dssm.agents.actor_critic_training import ActorCriticTrainer
from mbac_dssm.agents.actor_critic_worker import ActorCriticWorker, imagination_parameters
from mbac_dssm.agents.base_frames import fit_to_base_frames
from mbac_dssm.agents.checkpoint import (CheckpointError, check_finite, global_rng_state,
                                         load_checkpoint, numpy_rng_state, require_keys,
                                         save_checkpoint, set_global_rng_state,
                                         set_numpy_rng_state)
from mbac_dssm.agents.imagined_env import LatentImaginationEnv
from mbac_dssm.agents.online_filter import acting_env, acting_policy
from mbac_dssm.agents.presets import resolve_machine
from mbac_dssm.agents.transfer import alignment_episodes
from mbac_dssm.agents.world_model_training import (LOGGING_FLAGS, NonFiniteLossError,
                                                   WorldModelTrainingConfig,
                                                   build_world_model_training,
                                                   transfer_payload_of)
from mbac_dssm.cli import ConfigError, Groups, config_from_dict, merge_groups
from mbac_dssm.data import (DataError, dump_replay, episode_to_steps, load_replay,
                            make_replay_buffer, obs_key_for, replay_loader)
from mbac_dssm.envs import (WORKER_SEED_STRIDE, get_task, make_env, make_parallel_env,
                            standard_episode_steps)
from mbac_dssm.envs.policies import UniformRandomPolicy
from mbac_dssm.evaluation.metrics import open_loop_mse
from mbac_dssm.evaluation.rollouts import evaluate_policy
from mbac_dssm.modules.agent import LatentAgent
from mbac_dssm.modules.networks import set_mlp_precision
from mbac_dssm.objectives.actor_critic import ImaginedActorCriticLoss
from mbac_dssm.objectives.reward import RewardModelLoss

MODEL_EPISODES_SEED = 2000
"""offset of the run's seed that draws :meth:`MBACAgent.model_mse`'s held-out episodes (the
collection, warm-up and evaluation envs take 0, 500 and 1000)"""


@dataclasses.dataclass
class MBACConfig(WorldModelTrainingConfig):
    """Algorithm 1's values (Table B.3) on top of the world model's. Defaults: the pixel
    pendulum's cpu preset; the command line takes the chosen ``--env`` / ``--preset``'s."""

    conv_precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """frame convolutions: float32, bfloat16 (autocast; weights and losses stay float32), or
    auto: bfloat16 on a CPU with native AVX-512 BF16 (more updates in the same minutes),
    float32 elsewhere"""
    mlp_precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """the MLPs' matmuls (world model, reward, actor, critic): float32, bfloat16 (autocast;
    weights, Gaussians and losses stay float32), or auto: bfloat16 where the CPU has native
    AVX-512 BF16 (or on a GPU), float32 elsewhere"""
    agent_from: str | None = None
    """MBAC checkpoint whose actor and critic are loaded (the -Agent runs of Figure 5.9)"""
    agent_from_reward: bool = False
    """with --agent-from, also load its reward model r(z, u) (meaningful when ψ comes from the
    same run, so that z means the same: the curriculum's pixel stage)"""
    reward_from: str | None = None
    """MBAC checkpoint whose reward model r(z, u) alone is loaded (the actor and critic start
    fresh): the base's reward on the same latent coordinates, e.g. with --freeze transition"""
    freeze_agent: bool = False
    """keep the loaded agent (--agent-from: actor and critic, and the reward model with
    --agent-from-reward) as loaded: no actor-critic step, no reward-model fit; the run trains its
    world model only, and the loaded actor acts through its filter. Where z keeps the base's
    coordinates (--freeze transition, KL_z in the initial phase) the base's actor already acts
    right: in the main job's pixel stage it balanced ~1,000 updates sooner than the trained one
    (docs/results.md, "Why every pixel stage first falls to 0")"""
    agent_waits_for_model: bool = False
    """the actor and critic (loaded with --agent-from, or fresh) act as they are, with no
    actor-critic step, until REWO's λ_rec first relaxes to 1 in the main phase (the world
    model's objective is the ELBO again); from then on they train as usual. The reward model
    trains throughout. A fresh agent then does not learn in the imagination of a model that
    does not yet reconstruct (docs/method.md)"""
    out: str | None = None
    """run folder (default: runs/mbac-<env>-<method>-s<seed>)"""
    env_steps: int = 60_000
    """env steps (control steps = decisions x action repeat) to train for: the run's budget"""
    stop_return: float = 0.0
    """end the run before its budget once it has learnt the task: when a periodic evaluation's
    mean return on the standard episode reaches this, a --final-episodes evaluation checks it,
    and the run stops if that one reaches it too (0: never); the final evaluation follows as
    usual, on fresh episodes"""
    minutes: float = 0.0
    """a safety cap on wall-clock minutes (0: none): collection stops once they are spent.
    Where it binds, the run's result depends on the machine's speed, and the bar, the log and
    summary.json (minutes_cap_bound) say so"""
    action_repeat: int = 4
    """control steps per decision"""
    traj_len: int = 100
    """decisions per collected trajectory (Table B.3: 200)"""
    collect_every: int = 100
    """updates between collected trajectories (Table B.3: 200)"""
    collect_workers: int = 1
    """envs that collect in parallel, each in its own process (a TorchRL ParallelEnv; worker i
    seeded seed + 10000 i): a collect cycle gathers one trajectory per worker after
    collect_every updates per worker, so updates per collected decision stay collect_every /
    traj_len; evaluation plays that many episodes at once too (1: one env, as before)"""
    init_steps: int = 10_000
    """decisions of uniform-random warm-up data (Table B.3: 4000; §5.2: 50 x 200)"""
    warmup_reset: Literal["random", "swingup", "upright"] = "random"
    """start state of the warm-up trajectories: random (a state drawn over what the task's
    swing-up passes through, e.g. uniform angle and velocity: the data collection of §4.1.2) or
    swingup (DMC's start), or upright (the cart-pole's balance start); the agent always acts from
    DMC's start"""
    collect_reset: Literal["swingup", "random", "upright"] = "swingup"
    """start state of the agent's training trajectories: swingup (DMC's start, as published
    agents train) or random (as the warm-up data: the agent also starts near the top and with
    speed); evaluation always starts from DMC's start"""
    warmup_updates: int = 1500
    """world-model-only updates before the actor-critic starts (Table B.3: 40000)"""
    warmup_restarts: int = 0
    """with --init-from an MBAC base: up to this many fresh starts of the world model's
    task-specific parts (the y-encoder and the decoders, drawn anew; ψ as loaded) where the
    warm-up ends with the base's transition more surprised by the new latent than by the base's
    own (KL_z over the warm-up's last 200 updates above the base's last logged KL_z): a latent
    in the coordinates of a symmetry that only the motor breaks, such as the pendulum's mirror
    image, where the base's agent acts the wrong way round (docs/results.md). The least
    surprising start is kept; summary.json lists each start's KL_z (warmup_kl_z)"""
    buffer_size: int = 150_000
    """replay capacity in decisions (Table B.3: 150000)"""
    replay_rewarded_share: float = 0.0
    """share of each replayed batch's windows drawn to hold a rewarded step (the rest uniform,
    as the thesis): on a sparse reward the reward model sees the reward in every batch, where
    uniform windows of the pendulum's early replay often hold none and the reward model learns
    that there is none (docs/method.md); the ψ Fisher a run saves still reads uniform windows;
    0: uniform windows (the thesis)"""
    lr_model: float = 5e-4
    """sequence-model (and reward-model) Adam learning rate (Table B.3)"""
    lr_actor: float = 1e-4
    """policy Adam learning rate (Table B.3)"""
    lr_critic: float = 3e-4
    """critic Adam learning rate (Table B.3)"""
    ac_grad_clip: float = 100.0
    """max gradient norm of the actor and of the critic (0: none)"""
    reward_hidden: tuple[int, ...] = (256, 256)
    """reward model r(z,u) widths (Table B.3)"""
    actor_hidden: tuple[int, ...] = (128, 128)
    """actor π(u|z) widths (Table B.3)"""
    critic_hidden: tuple[int, ...] = (256, 256)
    """critic V(z) widths (Table B.3)"""
    horizon: int = 15
    """imagination horizon H"""
    imagine_starts: int = 256
    """posterior latents of the batch that start imagined rollouts (0: all B x T)"""
    imagine_transition: Literal["sample", "mean"] = "sample"
    """the imagined latent steps: sample (a draw from q_trans(z' | z, u), the thesis) or mean
    (its mean; the actor still samples): the transition's spread, learnt over all the data, can
    exceed the basin an unstable equilibrium leaves, e.g. the heavy pendulum's ~6° at the top,
    so that no imagined hold lasts and the critic never values one"""
    imagine_reward_share: float = 0.0
    """share of the imagination starts drawn in proportion to the observed reward of the
    replayed step (with replacement; the rest uniform, as before): on a sparse reward the
    actor-critic then also practises where the reward is, e.g. the hold near the top, which
    uniform starts reach in a few per cent of the draws; 0: uniform starts (the thesis)"""
    imagine_support: float = 0.0
    """> 0: imagined latents are clamped into the box of the imagination starts widened by
    this share of its span per dimension (a transition that diverges off its data cannot carry
    the values and gradients away: the cart-pole's at the end of its warm-up reached 10¹² in 30
    steps and stopped the run with a non-finite critic gradient); 0: unbounded"""
    gamma: float = 0.99
    """discount per decision"""
    lmbda: float = 0.95
    """λ of the λ-returns"""
    reward_balance: bool = True
    """weigh rewarded and unrewarded steps equally in the reward model's loss (sparse reward)"""
    reward_balance_share: float = 0.5
    """with --reward-balance, the rewarded steps' share of the reward model's loss, in (0, 1):
    it scales the floor the model keeps on unrewarded steps by about share / (1 - share)
    (docs/method.md); 0.5: equal halves"""
    reward_bound: bool = True
    """squash the reward model into the env's range, [0, action repeat] per decision (DMC
    rewards are in [0, 1] per control step); off: an unbounded regression"""
    reward_shapes_latent: float = 0.0
    """share of the reward model's gradient that reaches the posterior latents (and through
    them the encoders and ψ): 0, the latent space is the ELBO's alone (the thesis); 1, the
    reward's error shapes z as in PlaNet and Dreamer, so a small part of the frame that decides
    the reward (the cart-pole's pole) is not left out of z"""
    overlap_actor_critic: bool = False
    """run each update's actor-critic step in a second process while the main one runs the next
    world-model step: the same algorithm (each step reads the batch and the weights its own
    update left), on two cores at once; its random draws come from a generator of its own"""
    actor_loc_bound: float = 0.0
    """keep the actor's location before the tanh in (−b, b), b · tanh(loc / b) (0: unbounded,
    the thesis; DreamerV1: 5)"""
    actor_objective: Literal["dynamics", "advantage"] = "dynamics"
    """the actor's gradient: dynamics (the thesis: back-propagate the λ-returns through the
    learnt transition) or advantage (§2.4.4's score-function form log π · (R^λ − V), no
    gradient through the transition; imagination rolls without a graph)"""
    return_norm: bool = False
    """scale the actor's λ-returns by max(1, their 5-95 percentile range), as DreamerV3 (off:
    the thesis' objective)"""
    value_bound: bool = False
    """clamp the target critic's bootstrap into the values that can exist, [0, action repeat /
    (1 − γ)] with the bounded reward model (off: the thesis' unclamped TD(λ) targets)"""
    entropy_coef: float = 1e-3
    """η of the actor's entropy bonus (keeps exploring while the sparse reward is unseen)"""
    target_tau: float = 0.01
    """Polyak rate of the target critic"""
    expl_noise: float = 0.3
    """std of the Gaussian noise added to the sampled action while collecting"""
    eval_every: int = 8000
    """env steps between evaluations"""
    eval_episodes: int = 3
    """episodes per evaluation (deterministic policy)"""
    final_episodes: int = 10
    """episodes of the final evaluation, for the agent and for the random policy (DMC's
    swing-up starts at a uniformly random angle, so a few episodes are noisy)"""
    model_eval_episodes: int = 8
    """held-out random-action episodes (the task's sequence-model reset, the same for a seed) on
    which every evaluation also measures the world model's open-loop MSE-30 and the naive
    predictor's (the thesis' Figure 5.8; ``eval/model_mse30``); 0: none"""
    checkpoint_every: int = 1000
    """updates between checkpoints"""
    log_every: int = 50
    """updates between logged training rows"""
    fisher_batches: int = 4
    """replayed batches for the final Fisher of ψ (what a later transfer from this run uses)"""
    base_frame_updates: int = 0
    """pt / bu on pixels from a state MBAC base (--init-from): before the warm-up, this many
    updates fit the frame encoder and decoder to the base's y on frames rendered from the
    base's replayed states, and the y-decoder is the base's (:mod:`mbac_dssm.agents.base_frames`;
    the simulator draws them, no pixel env step is taken); 0: fresh parts (the thesis)"""

    FLAG_GROUPS: ClassVar[Groups] = merge_groups(WorldModelTrainingConfig.FLAG_GROUPS, (
        ("run and budget", "", ("out", "env_steps", "stop_return", "minutes",
                                "overlap_actor_critic")),
        ("transfer and curriculum", "", ("agent_from", "agent_from_reward", "reward_from",
                                         "freeze_agent", "agent_waits_for_model",
                                         "base_frame_updates", "fisher_batches")),
        ("agent", "reward model r(z, u), actor π(u | z), critic V(z), and how they learn "
         "(§2.4.4, Table B.3)",
         ("reward_hidden", "actor_hidden", "critic_hidden", "reward_balance",
          "reward_balance_share", "reward_bound",
          "reward_shapes_latent", "lr_actor", "lr_critic", "ac_grad_clip", "actor_objective",
          "actor_loc_bound", "return_norm", "value_bound", "entropy_coef", "target_tau", "gamma",
          "lmbda")),
        ("imagination", "the latent rollouts the actor-critic learns in",
         ("horizon", "imagine_starts", "imagine_transition", "imagine_reward_share",
          "imagine_support")),
        ("exploration", "what the collected data explore",
         ("expl_noise", "init_steps", "warmup_reset", "collect_reset")),
        ("collection", "Algorithm 1's loop: decisions, updates per decision, replay",
         ("action_repeat", "traj_len", "collect_every", "collect_workers", "warmup_updates",
          "warmup_restarts", "buffer_size", "replay_rewarded_share")),
        ("evaluation", "how the agent is measured (deterministic policy, DMC's start)",
         ("eval_every", "eval_episodes", "final_episodes", "model_eval_episodes")),
        (*LOGGING_FLAGS[:2], (*LOGGING_FLAGS[2], "log_every", "checkpoint_every")),
    ))
    """the flags' sections in ``--help`` and ``--print-config``"""

    ADDED_FIELDS: ClassVar[tuple[str, ...]] = (*WorldModelTrainingConfig.ADDED_FIELDS,
                                               "log_every", "collect_workers",
                                               "collect_reset", "actor_objective",
                                               "actor_loc_bound", "reward_from",
                                               "imagine_reward_share", "imagine_transition",
                                               "stop_return", "overlap_actor_critic",
                                               "freeze_agent", "agent_waits_for_model",
                                               "warmup_restarts", "imagine_support",
                                               "reward_shapes_latent", "base_frame_updates",
                                               "model_eval_episodes", "reward_balance_share",
                                               "replay_rewarded_share")
    REMOVED_FIELDS: ClassVar[dict[str, object]] = {**WorldModelTrainingConfig.REMOVED_FIELDS,
                                                    "imagine_noise": 1.0, "expl_epsilon": 0.0,
                                                    "freeze_reward": False,
                                                    "actor_critic_updates": 1}
    """levers removed since (their measurements are in docs/results.md), with the value the
    code now always runs: a saved config holding it resumes, any other is refused"""

    def __post_init__(self):
        if self.out is None:
            self.out = f"runs/mbac-{self.env}-{self.method}-s{self.seed}"
        if not self.run_name:
            self.run_name = Path(self.out).name

    def ranges(self) -> dict[str, tuple[str, ...]]:
        r = super().ranges()
        return dict(non_negative=(*r["non_negative"], "minutes", "stop_return", "ac_grad_clip",
                                  "entropy_coef", "expl_noise", "warmup_updates",
                                  "warmup_restarts", "imagine_support",
                                  "imagine_starts", "actor_loc_bound", "base_frame_updates",
                                  "model_eval_episodes"),
                    positive=(*r["positive"], "lr_actor", "lr_critic"),
                    unit=(*r["unit"], "lmbda", "imagine_reward_share", "reward_shapes_latent",
                          "replay_rewarded_share"),
                    open_unit=(*r["open_unit"], "gamma", "target_tau"))

    def validate(self) -> None:
        """The world model's checks (:meth:`WorldModelTrainingConfig.validate`) with the loop's
        ranges, then sizes that fit together (windows inside a trajectory, the warm-up inside
        the replay).

        Raises:
            ConfigError: naming the flag, e.g. ``--collect-every must be at least 1, got 0``.
        """
        super().validate()
        modes = get_task(self.env).reset_modes
        for flag, mode in (("--warmup-reset", self.warmup_reset),
                           ("--collect-reset", self.collect_reset)):
            if mode not in modes:
                raise ConfigError(f"{flag} {mode}: {self.env} starts in {' or '.join(modes)}")
        if not 0.0 < self.reward_balance_share < 1.0:  # 0 or 1: one kind of step weighs nothing
            raise ConfigError(f"--reward-balance-share must lie in (0, 1), got "
                              f"{self.reward_balance_share}")
        if self.seq_len > self.traj_len:
            raise ConfigError(f"--seq-len {self.seq_len} is longer than a trajectory (--traj-len "
                              f"{self.traj_len}): no window would fit inside one")
        warmup = -(-self.init_steps // self.traj_len) * self.traj_len
        if self.buffer_size < warmup:
            raise ConfigError(f"--buffer-size {self.buffer_size} is smaller than the warm-up "
                              f"data (--init-steps {self.init_steps} in trajectories of "
                              f"{self.traj_len}: {warmup} decisions)")
        for flag, path in (("--agent-from", self.agent_from), ("--reward-from", self.reward_from)):
            if path and not Path(path).is_file():
                raise ConfigError(f"{flag} {path}: no such checkpoint")
        if self.agent_from_reward and not self.agent_from:
            raise ConfigError("--agent-from-reward loads the reward model of --agent-from: give "
                              "--agent-from too (or --reward-from for the reward model alone)")
        if self.reward_from and self.agent_from_reward:
            raise ConfigError("--reward-from and --agent-from-reward both name the reward model "
                              "to load: give one")
        if self.freeze_agent and not self.agent_from:
            raise ConfigError("--freeze-agent keeps a loaded agent as it is: give --agent-from "
                              "(a fresh actor and critic must train)")
        if self.warmup_restarts and (not self.init_from or self.init_task_parts):
            raise ConfigError("--warmup-restarts draws the task's own world-model parts anew "
                              "against a base's KL_z: give --init-from (an MBAC base), and not "
                              "--init-task-parts (which loads those parts from the base)")
        if self.warmup_restarts and not self.initial_phase_kl_z:
            raise ConfigError("--warmup-restarts compares the warm-up's KL_z with the base's, and "
                              "a warm-up without --initial-phase-kl-z does not minimise it (every "
                              "start would be drawn anew): give --initial-phase-kl-z, or "
                              "--warmup-restarts 0")
        if self.base_frame_updates and not (get_task(self.env).pixels and self.init_from):
            raise ConfigError("--base-frame-updates renders a state base's replayed states for a "
                              "pixel task: give a pixel --env and --init-from the state base's "
                              "MBAC checkpoint")
        if self.base_frame_updates and (self.init_task_parts or self.warmup_restarts):
            raise ConfigError("--base-frame-updates fits the task's own parts to the base's y; "
                              "--init-task-parts would load them from the base, "
                              "--warmup-restarts draw them anew: give --warmup-restarts 0 and "
                              "not --init-task-parts")
        if self.agent_waits_for_model and self.freeze_agent:
            raise ConfigError("--agent-waits-for-model holds the agent until the world model "
                              "settles, --freeze-agent for the whole run: give one")


def base_kl_z(checkpoint: str | Path | None, rows: int = 4) -> float | None:
    """Mean KL_z of an MBAC checkpoint's last ``rows`` logged rows (None: no checkpoint, or
    one without a training log, e.g. a sequence model's)."""
    if not checkpoint:
        return None
    logged = [r["kl_z"] for r in load_checkpoint(checkpoint).get("history", []) if "kl_z" in r]
    return float(sum(logged[-rows:]) / len(logged[-rows:])) if logged else None


def imagination_starts(batch: TensorDictBase, n: int, reward_share: float = 0.0,
                       reward_key=("next", "reward")) -> TensorDictBase:
    """``n`` posterior latents of a trained-on ``[B, T]`` batch that start imagined rollouts.

    Uniform without replacement (``n`` 0 or ≥ B·T: all of them, in order), except that a share
    ``reward_share`` of the ``n`` is drawn with replacement in proportion to each step's observed
    reward (``batch[reward_key]``); a batch without reward falls back to uniform starts.

    Args:
        batch: carries ``"posterior"`` (``[B, T]``, the world model's latents) and the reward.
        n: starts to draw (0: all B·T).
        reward_share: in [0, 1]; 0 keeps the uniform draw (and its random numbers) unchanged.
    """
    starts = batch.get("posterior").reshape(-1)
    total = starts.shape[0]
    n = n if n and n < total else total
    weights = batch.get(reward_key).reshape(-1).clamp_min(0) if reward_share else None
    if weights is None or not float(weights.sum()) > 0:
        if n < total:
            starts = starts[torch.randperm(total, device=starts.device)[:n]]
        return starts
    k = round(reward_share * n)
    rewarded = torch.multinomial(weights.float(), k, replacement=True)
    uniform = torch.randperm(total, device=starts.device)[:n - k]
    return starts[torch.cat([rewarded, uniform])]


def build_latent_agent(cfg: MBACConfig, action_spec) -> LatentAgent:
    """The reward model, actor and critic of ``cfg`` (on its device, at its MLP precision); the
    reward model bounded to the env's range, ``[0, action repeat]`` per decision (DMC rewards
    lie in [0, 1] per control step), with ``reward_bound``."""
    reward_range = (0.0, float(cfg.action_repeat)) if cfg.reward_bound else None
    agent = LatentAgent(cfg.d_z, action_spec, reward_hidden=cfg.reward_hidden,
                        actor_hidden=cfg.actor_hidden, critic_hidden=cfg.critic_hidden,
                        reward_range=reward_range, actor_loc_bound=cfg.actor_loc_bound)
    agent = agent.to(cfg.device)
    set_mlp_precision(agent, cfg.mlp_precision)
    return agent


def build_actor_critic(cfg: MBACConfig, world_model, agent: LatentAgent
                       ) -> tuple[LatentImaginationEnv, ActorCriticTrainer]:
    """The imagined env (the world model's transition, ``agent``'s reward model) and the
    actor-critic trainer over ``agent``'s actor and critic (Algorithm 1, lines 7-10). The
    bootstrap values are clamped into ``[0, r_max / (1 − γ)]`` with ``value_bound``."""
    imagined = LatentImaginationEnv(world_model, agent.reward_model, device=cfg.device)
    imagined.transition_mean = cfg.imagine_transition == "mean"
    value_range = (0.0, cfg.action_repeat / (1.0 - cfg.gamma)) if cfg.value_bound else None
    loss = ImaginedActorCriticLoss(agent.actor, agent.critic, imagined, horizon=cfg.horizon,
                                   gamma=cfg.gamma, lmbda=cfg.lmbda,
                                   entropy_coef=cfg.entropy_coef, return_norm=cfg.return_norm,
                                   value_range=value_range, actor_objective=cfg.actor_objective,
                                   support_margin=cfg.imagine_support)
    trainer = ActorCriticTrainer(loss, lr_actor=cfg.lr_actor, lr_critic=cfg.lr_critic,
                                 grad_clip=cfg.ac_grad_clip, target_tau=cfg.target_tau)
    return imagined, trainer


class MBACAgent:
    """One MBAC run built from its config (a fresh run, or :meth:`resume` from its folder).

    Attributes a user may drive directly: ``world_model`` (the DVBF), ``agent`` (reward model,
    actor, critic), ``model_trainer``, ``ac_trainer``, ``imagined`` (the imagined TorchRL env),
    ``replay`` (TorchRL replay buffer on disk) and ``loader`` (its ``[B, T]`` windows),
    ``policy`` / ``explore_policy`` (filter + actor, deterministic / with noise) and
    ``acting_env`` (the real env carrying the filter's state; with ``collect_workers`` N, a
    ParallelEnv of N), ``eval_envs`` (the evaluation envs that play an evaluation's episodes at
    once: ``eval_episodes`` in this process, or the N workers) and ``eval_env`` (one, for the
    rollout video).
    """

    def __init__(self, cfg: MBACConfig):
        self.cfg = cfg = resolve_machine(cfg)
        self.out = Path(cfg.out)
        spec = get_task(cfg.env)
        self.obs_key = obs_key_for(spec.pixels)
        self.env = self._make_env(cfg.seed, cfg.traj_len, reset_mode=cfg.collect_reset)
        self.warmup_env = self._make_env(cfg.seed + 500, cfg.traj_len,
                                         reset_mode=cfg.warmup_reset)
        self.eval_len = standard_episode_steps(cfg.action_repeat)
        self.action_spec = action_spec = self.env.action_spec
        self.agent = build_latent_agent(cfg, action_spec)
        if cfg.agent_from:
            self._load_agent_parts(load_checkpoint(cfg.agent_from), "--agent-from",
                                   ("actor.", "critic.", "reward_model.")
                                   if cfg.agent_from_reward else ("actor.", "critic."))
        self.base_kl_z = base_kl_z(cfg.init_from) if cfg.warmup_restarts else None
        """the base's last logged KL_z (None: no MBAC base): the surprise --warmup-restarts
        holds a new latent to"""
        if cfg.reward_from:
            self._load_agent_parts(load_checkpoint(cfg.reward_from), "--reward-from",
                                   ("reward_model.",))
        self.reward_loss = RewardModelLoss(self.agent.reward_model, balance=cfg.reward_balance,
                                           rewarded_share=cfg.reward_balance_share,
                                           latent_grad=cfg.reward_shapes_latent)
        self.agent.reward_model.requires_grad_(not cfg.freeze_agent)
        reward_groups = [] if cfg.freeze_agent else [
            {"params": list(self.agent.reward_model.parameters()), "name": "reward",
             "base_lr": cfg.lr_model, "lr": cfg.lr_model}]
        obs_shape = tuple(self.env.observation_spec[self.obs_key].shape)
        wm = build_world_model_training(cfg, obs_shape, action_spec.shape[-1], self.obs_key,
                                        extra_losses=[self.reward_loss],
                                        extra_param_groups=reward_groups)
        self.world_model, self.model_trainer = wm.world_model, wm.trainer
        self.rewo = wm.loss.rewo
        self.imagined, self.ac_trainer = build_actor_critic(cfg, self.world_model, self.agent)
        self.worker: ActorCriticWorker | None = None
        """with ``overlap_actor_critic``: the process that runs the actor-critic steps (started
        at the first one)"""
        self._worker_rng: torch.Tensor | None = None  # its generator, as the checkpoint left it
        # acting: the filter runs inside the policy, its state inside the TensorDict
        from torchrl.modules import AdditiveGaussianModule

        noise = [AdditiveGaussianModule(action_spec, sigma_init=cfg.expl_noise,
                                        sigma_end=cfg.expl_noise, annealing_num_steps=1)
                 ] if cfg.expl_noise > 0 else []
        # with collect_workers > 1: worker processes (ParallelEnvs) for collection and evaluation
        self._workers: dict[str, ParallelEnv] = {}
        self.acting_env = acting_env(self._on_model_device(self._collect_env()), self.world_model)
        self.explore_policy = acting_policy(self.world_model, self.agent.actor, self.obs_key,
                                            *noise)
        self.policy = acting_policy(self.world_model, self.agent.actor, self.obs_key)
        self._collect_restarts_seen = 0  # the exploring filter's restarts an eval row has told
        self.eval_env = acting_env(self._on_model_device(
            self._make_env(cfg.seed + 1000, self.eval_len)), self.world_model)
        self._eval_batch_env = self._eval_batch() if cfg.collect_workers == 1 else None
        self.eval_envs = acting_env(self._on_model_device(
            self._eval_batch_env if self._eval_batch_env is not None else
            self._make_workers("eval", cfg.seed + 1000, self.eval_len)), self.world_model)
        self.random_policy = UniformRandomPolicy(action_spec, seed=cfg.seed)
        self.replay = make_replay_buffer(self._scratch(), cfg.buffer_size, cfg.seq_len)
        self.loader = replay_loader(self.replay, cfg.batch_size, cfg.seq_len, cfg.device,
                                    cfg.replay_rewarded_share)
        self.counters = {"updates": 0, "decisions": 0, "episodes": 0, "wall_s": 0.0,
                         "collected_at": 0, "agent_trains_from": -1}
        self.evals: list[dict] = []
        self.history: list[dict] = []
        self._model_episodes: TensorDictBase | None = None  # model_mse's, made at its first call
        self._model_mse: tuple[int, dict] | None = None  # its last value and the updates it saw
        self.logger_state: dict | None = None
        """the recipe's logger as the checkpoint this run resumed from left it (None: a fresh
        run); the recipe saves it with :meth:`save`'s ``extra``"""

    def _make_env(self, seed: int, steps: int, **kwargs):
        return make_env(self.cfg.env, action_repeat=self.cfg.action_repeat, max_steps=steps,
                        seed=seed, **kwargs)

    def _collect_env(self):
        """What the collector steps: ``self.env``, or ``collect_workers`` envs in their own
        processes."""
        if self.cfg.collect_workers == 1:
            return self.env
        return self._make_workers("collect", self.cfg.seed, self.cfg.traj_len,
                                  reset_mode=self.cfg.collect_reset)

    def _eval_batch(self) -> SerialEnv:
        """``eval_episodes`` evaluation envs in this process, one TorchRL SerialEnv (env i
        seeded ``seed + 1000 + i * WORKER_SEED_STRIDE``): an evaluation plays them at once, so
        the filter and the actor run once per step for all of its episodes, not once per
        episode; the simulators are cheap beside them. ``eval_env`` (env 0's seed) stays for
        the rollout video and the diagnostics."""
        makers = [functools.partial(self._make_env, self.cfg.seed + 1000 + i * WORKER_SEED_STRIDE,
                                    self.eval_len) for i in range(self.cfg.eval_episodes)]
        return SerialEnv(len(makers), makers)

    def _make_workers(self, name: str, seed: int, steps: int, **variant) -> ParallelEnv:
        """``collect_workers`` envs as one TorchRL ParallelEnv, worker i seeded
        ``seed + i * WORKER_SEED_STRIDE`` (:func:`~mbac_dssm.envs.make_parallel_env`).

        :func:`acting_env` wraps the batch, not each worker, so the filter's state (the primer's
        keys and ``is_init``) stays in this process with the policy, which filters and acts for
        all N observations in one call; a worker only simulates and renders. (TorchRL's
        ``MultiSyncCollector`` would instead run a copy of the world model and actor in every
        worker, each on one observation, with weights to send after every update.)
        """
        env = make_parallel_env(self.cfg.env, self.cfg.collect_workers, seed=seed,
                                action_repeat=self.cfg.action_repeat, max_steps=steps,
                                **variant)
        self._workers[name] = env
        return env

    def _start_workers(self, name: str) -> None:
        """Start the worker processes of ``name`` (``collect``, ``eval``) unless they run: here
        rather than at their first reset, where TorchRL would set this process's torch threads
        to (threads - workers); the updates keep ``--threads``."""
        env = self._workers.get(name)
        if env is not None and env.is_closed:
            env.configure_parallel(num_threads=torch.get_num_threads())
            env.start()

    def close(self) -> None:
        """Close every env and stop the worker processes (the agent acts no more after this);
        torch's thread count stays (TorchRL raises it when a ParallelEnv closes)."""
        threads = torch.get_num_threads()
        for env in (self.acting_env, self.eval_envs, self.eval_env, self.warmup_env, self.env):
            env.close(raise_if_closed=False)
        if self.worker is not None:
            self._take_back_actor_critic()
            self.worker.close()
            self.worker = None
        torch.set_num_threads(threads)

    def _on_model_device(self, env):
        """``env`` (simulated on the CPU) with its outputs on the model's device and the actions
        cast back, so that the filter and the actor run where their weights are."""
        device = torch.device(self.cfg.device)
        if device == env.device:
            return env
        return TransformedEnv(env, DeviceCastTransform(device, env.device))

    def _load_agent_parts(self, ckpt: dict, flag: str, parts: tuple[str, ...]) -> None:
        """Load the ``parts`` (state-dict prefixes) of an MBAC checkpoint's agent."""
        state = ckpt.get("agent")
        if state is None:
            raise ConfigError(f"{flag} is not an MBAC checkpoint (it has no 'agent')")
        own = self.agent.state_dict()
        keep = {k: v for k, v in state.items() if k.startswith(parts)}
        bad = [k for k, v in keep.items() if k not in own or own[k].shape != v.shape]
        if bad:
            raise ConfigError(f"{flag} does not fit this agent ({bad[:3]}...): the latent "
                             f"size d_z and the actor / critic / reward widths must match")
        self.agent.load_state_dict(keep, strict=False)

    # -- counters ------------------------------------------------------------------------------
    @property
    def updates(self) -> int:
        return self.counters["updates"]

    @property
    def env_steps(self) -> int:
        """Control steps collected so far (decisions x action repeat)."""
        return self.counters["decisions"] * self.cfg.action_repeat

    # -- Algorithm 1 ---------------------------------------------------------------------------
    def fit_base_frames(self) -> dict | None:
        """With ``base_frame_updates``: the frame encoder and decoder fitted to the base's y on
        frames rendered from its replay (:func:`~mbac_dssm.agents.base_frames.
        fit_to_base_frames`, batches of ``batch_size × seq_len`` frames, as many as an update's
        windows hold), once per run (its summary kept in the counters); None without."""
        cfg = self.cfg
        if not cfg.base_frame_updates or "base_frames" in self.counters:
            return self.counters.get("base_frames")
        with torch.random.fork_rng(), tqdm(desc="frames of the base's replay: render, fit",
                                           unit="step", disable=not cfg.progress) as bar:
            self.counters["base_frames"] = summary = fit_to_base_frames(
                self.world_model, cfg.env, cfg.init_from, updates=cfg.base_frame_updates,
                batch_size=cfg.batch_size * cfg.seq_len, lr=cfg.lr_model, seed=cfg.seed,
                progress=bar.update)
            bar.set_postfix(rec=f"{summary['rec']:.1f}", kl_y=f"{summary['kl_y']:.2f}")
        return summary

    def warm_up(self, on_update=None, on_restart=None) -> None:
        """The world model's warm-up: ``warmup_updates`` updates without the actor-critic
        (``on_update(logs)`` after each), and with ``warmup_restarts`` the fresh starts of the
        task's own parts where the warm-up left a latent that surprises the base's transition
        (:attr:`MBACConfig.warmup_restarts`; ``on_restart(kl_z)`` before each, with the KL_z
        of the start that failed). Every start begins from the same state (saved
        beside the checkpoint, so that a killed run resumes into the same choice) but for the
        task parts' draw; the least surprising start's state is kept."""
        cfg = self.cfg
        self.fit_base_frames()
        restarts = cfg.warmup_restarts if self.base_kl_z is not None else 0
        starts = self.counters.setdefault("warmup_kl_z", [])
        if self.counters.get("warmup_chosen"):  # a resumed run past its choice
            return
        start_file = self.out / "warmup-start.pt"
        if restarts and self.updates == 0 and not starts:
            save_checkpoint(self.state_dict(), start_file)
        while True:
            while self.updates < cfg.warmup_updates:
                logs = self.update(train_agent=False)
                if on_update is not None:
                    on_update(logs)
            if not restarts:
                return
            starts.append(self._warmup_kl_z())
            best = min(range(len(starts)), key=starts.__getitem__)
            if starts[-1] <= self.base_kl_z or len(starts) > restarts:
                if best != len(starts) - 1:
                    self.load_state_dict(load_checkpoint(self.out / f"warmup-start-{best}.pt"))
                    self.counters["warmup_kl_z"] = starts
                self.counters["warmup_chosen"] = True
                for path in (start_file, *self.out.glob("warmup-start-*.pt")):
                    path.unlink(missing_ok=True)
                return
            save_checkpoint(self.state_dict(), self.out / f"warmup-start-{len(starts) - 1}.pt")
            if on_restart is not None:
                on_restart(starts[-1])
            self.load_state_dict(load_checkpoint(start_file))
            self.counters["warmup_kl_z"] = starts
            torch.manual_seed(cfg.seed + 7919 * len(starts))  # this start's own draw
            self.world_model.reset_task_parts()

    def _warmup_kl_z(self, last: int = 200) -> float:
        """Mean KL_z of the logged rows over the warm-up's last ``last`` updates."""
        rows = [r["kl_z"] for r in self.history
                if self.cfg.warmup_updates - last < r["update"] <= self.cfg.warmup_updates
                and "kl_z" in r]
        return float(sum(rows) / len(rows)) if rows else float("inf")

    def collect_warmup(self, on_trajectory=None) -> None:
        """Uniformly random trajectories until the replay holds ``init_steps`` decisions."""
        cfg = self.cfg
        while self.counters["decisions"] < cfg.init_steps:
            self.add_trajectory(self.warmup_env.rollout(cfg.traj_len, policy=self.random_policy,
                                                        break_when_any_done=False))
            if on_trajectory is not None:
                on_trajectory()

    def collector(self):
        """TorchRL's :class:`~torchrl.collectors.Collector`: one ``traj_len`` trajectory of the
        exploring policy per iteration (lines 4-5), from DMC's start state; with
        ``collect_workers`` N, a ``[N, traj_len]`` batch, one trajectory per worker. Shut it
        down with ``close_env=False``: the envs stay the agent's (:meth:`close`)."""
        from torchrl.collectors import Collector

        self._start_workers("collect")
        rng = self.rng_state()  # building it draws nothing: a resumed run continues the same
        collector = Collector(self.acting_env, self.explore_policy,
                              frames_per_batch=self.cfg.traj_len * self.cfg.collect_workers,
                              total_frames=-1,
                              reset_at_each_iter=True, exploration_type=ExplorationType.RANDOM,
                              env_device=self.acting_env.device, policy_device=self.cfg.device,
                              storing_device="cpu")
        self.set_rng_state(rng)
        return collector

    def add_trajectory(self, rollout: TensorDictBase) -> None:
        """Store one collected trajectory in the replay buffer."""
        steps = episode_to_steps(rollout.cpu(), self.obs_key, self.counters["episodes"])
        self.replay.extend(steps)
        self.counters["episodes"] += 1
        self.counters["decisions"] += rollout.shape[0]
        self.counters["collected_at"] = self.updates

    def add_trajectories(self, rollouts: TensorDictBase) -> None:
        """Store a collect cycle's trajectories: one ``[traj_len]`` rollout, or the
        ``[N, traj_len]`` batch of N workers (worker by worker, each its own episode)."""
        for rollout in (rollouts.unbind(0) if rollouts.ndim > 1 else (rollouts,)):
            self.add_trajectory(rollout)

    @property
    def updates_per_cycle(self) -> int:
        """Updates of a collect cycle: ``collect_every`` per trajectory it collects (one per
        worker), so that updates per collected decision stay ``collect_every / traj_len``."""
        return self.cfg.collect_every * self.cfg.collect_workers

    @property
    def cycle_updates(self) -> int:
        """Updates of the current collect cycle: since the last collected trajectory or the end
        of the world-model warm-up (a resumed run finishes its cycle, adding none)."""
        return max(0, self.updates - max(self.counters["collected_at"], self.cfg.warmup_updates))

    def imagination_starts(self, batch: TensorDictBase) -> TensorDictBase:
        """The posterior latents of a trained-on batch (flattened), ``imagine_starts`` of them
        (:func:`imagination_starts`)."""
        return imagination_starts(batch, self.cfg.imagine_starts, self.cfg.imagine_reward_share)

    def update(self, train_agent: bool = True) -> dict[str, float]:
        """Line 6 (model learning) and, with ``train_agent``, lines 7-10 (policy and critic
        learning in imagination from the batch's posterior latents). With
        ``overlap_actor_critic`` the actor-critic step runs in the worker while the next update
        begins (its logs come with that update's), and the last update of a collect cycle waits
        for it: the actor acts next."""
        batch = self.loader.sample()
        logs = self.model_trainer.step(batch)
        train_agent = train_agent and not self.cfg.freeze_agent and self._agent_may_train()
        if train_agent and self.cfg.overlap_actor_critic:
            starts = self.imagination_starts(batch).get("z")
            if self.worker is None:
                self.worker = ActorCriticWorker(self.cfg, self.world_model, self.agent,
                                                self.ac_trainer, self.action_spec,
                                                self._worker_rng, len(starts))
            logs.update(self.worker.step(starts, imagination_parameters(self.world_model,
                                                                        self.agent)))
        elif train_agent:
            logs.update(self.ac_trainer.step(self.imagination_starts(batch)))
        self.counters["updates"] += 1
        if self.worker is not None and self.cycle_updates >= self.updates_per_cycle:
            logs.update(self.drain())
        return logs

    def _agent_may_train(self) -> bool:
        """False while ``agent_waits_for_model`` holds the agent: until REWO's λ_rec
        first relaxes to 1 in the main phase (the update is kept in ``agent_trains_from``)."""
        if not self.cfg.agent_waits_for_model:
            return True
        if (self.counters["agent_trains_from"] < 0 and not self.rewo.initial_phase
                and self.rewo.lambda_rec <= 1.0):
            self.counters["agent_trains_from"] = self.updates
        return self.counters["agent_trains_from"] >= 0

    def _take_back_actor_critic(self) -> None:
        """The worker's actor, critic, trainer and generator into this process (after its
        pending step)."""
        if self.worker is not None:
            self.drain()
            state = self.worker.state()
            self.agent.load_state_dict(state["agent"], strict=False)
            self.ac_trainer.load_state_dict(state["ac_trainer"])
            self._worker_rng = state["rng"]

    def drain(self) -> dict[str, float]:
        """Wait for the worker's pending actor-critic step (``overlap_actor_critic``) and take
        its actor's weights; that step's logs."""
        if self.worker is None:
            return {}
        logs = self.worker.wait()
        self.worker.actor_into(self.agent.actor)
        return logs

    def time_update_parts(self) -> dict[str, float]:
        """Seconds of one world-model step in REWO's main phase (``world_model``) and of one
        actor-critic step (``actor_critic``) on this machine, each the second of two steps of a
        copy of its trainer (learning rates 0) on a replayed batch: the run's weights,
        optimisers, REWO state and random generators stay as they were. A progress bar's ETA
        needs them before the main loop has timed any; empty where a copy's step fails (the
        run's own step then tells why)."""
        device = torch.device(self.cfg.device)
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            model, ac = copy.deepcopy(self.model_trainer), copy.deepcopy(self.ac_trainer)
            model.loss.rewo._initial_phase.fill_(False)
            for opt in (model.optimizer, ac.actor_opt, ac.critic_opt):
                for group in opt.param_groups:
                    group["lr"] = 0.0
            seconds = {}
            try:
                for _ in range(2):
                    batch = self.loader.sample()
                    start = time.perf_counter()
                    model.step(batch)
                    middle = time.perf_counter()
                    ac.step(self.imagination_starts(batch))
                    seconds = {"world_model": middle - start,
                               "actor_critic": time.perf_counter() - middle}
            except (NonFiniteLossError, RuntimeError):
                return {}
        return seconds

    def evaluate_periodic(self) -> list[dict]:
        """The periodic evaluation (``eval_episodes``) and, where it reaches ``stop_return``, a
        ``final_episodes`` one on fresh episodes that checks it: their rows."""
        cfg = self.cfg
        rows = [self.evaluate()]
        if (cfg.stop_return and rows[0]["return_standard"] >= cfg.stop_return
                and rows[0]["episodes"] < cfg.final_episodes):
            rows.append(self.evaluate(cfg.final_episodes))
        return rows

    def learnt(self) -> bool:
        """Whether the run has learnt its task: the last evaluation, of at least
        ``final_episodes`` episodes, reached ``stop_return`` (never when that is 0)."""
        cfg, last = self.cfg, self.evals[-1] if self.evals else None
        return bool(cfg.stop_return and last and last["episodes"] >= cfg.final_episodes
                    and last["return_standard"] >= cfg.stop_return)

    def stop_reason(self) -> str | None:
        """Why the main loop ends here: ``env_steps`` (the budget is collected), ``stop_return``
        (:meth:`learnt`), or None (it goes on). The recipe adds ``minutes`` for its cap."""
        if self.env_steps >= self.cfg.env_steps:
            return "env_steps"
        return "stop_return" if self.learnt() else None

    def evaluate(self, episodes: int | None = None) -> dict:
        """Deterministic episodes from DMC's start: the training length and the standard
        1000-control-step episode (all of ``eval_envs`` at once, as many rounds as the episodes
        need). The row, appended to ``evals``, names its ``episodes``: the final evaluation
        (``final_episodes``) of a run stopped by its cap and later resumed sits among the
        periodic ones (``eval_episodes``)."""
        cfg = self.cfg
        episodes = episodes or cfg.eval_episodes
        self._start_workers("eval")
        restarts = self.policy[0].restarts  # the online filter's (a diverging fused mean)
        collect_restarts = self.explore_policy[0].restarts - self._collect_restarts_seen
        self._collect_restarts_seen += collect_restarts
        short = evaluate_policy(self.eval_envs, self.policy, episodes=episodes,
                                max_steps=cfg.traj_len)
        standard = evaluate_policy(self.eval_envs, self.policy, episodes=episodes,
                                   max_steps=self.eval_len)
        row = {"env_steps": self.env_steps, "updates": self.updates, "episodes": episodes,
               "return_train_len": short["mean"], "return_standard": standard["mean"],
               "return_standard_std": standard["std"],
               "filter_restarts": self.policy[0].restarts - restarts,
               "collect_filter_restarts": collect_restarts,
               "wall_s": self.counters["wall_s"]}
        if cfg.model_eval_episodes:
            mse = self.model_mse()
            row.update(model_mse30=mse["mse30"], model_mse30_naive=mse["mse30_naive"])
        self.evals.append(row)
        return row

    def model_mse(self) -> dict:
        """The world model's open-loop MSE-30 and the naive predictor's
        (:func:`~mbac_dssm.evaluation.metrics.open_loop_mse`) on ``model_eval_episodes``
        held-out random-action episodes from the task's sequence-model start
        (``data_reset_mode``): the same episodes at every evaluation, made once from the run's
        seed (a resumed run makes them again) without touching the run's RNG, so a run measures
        the model on data no update has seen, as the thesis' Figure 5.8 does. A second call
        without an update between (the stop check's or the final evaluation) reuses the value."""
        cfg = self.cfg
        if self._model_mse is not None and self._model_mse[0] == self.updates:
            return self._model_mse[1]
        if self._model_episodes is None:
            steps = max(cfg.traj_len, self.world_model.config.k_init + 30)
            self._model_episodes = alignment_episodes(
                cfg.env, cfg.action_repeat, episodes=cfg.model_eval_episodes, steps=steps,
                seed=cfg.seed + MODEL_EPISODES_SEED, reset_mode=get_task(cfg.env).data_reset_mode)
        mse = open_loop_mse(self.world_model, self._model_episodes, self.obs_key,
                            device=cfg.device)
        self._model_mse = (self.updates, mse)
        return mse

    def evaluate_random(self, episodes: int) -> dict:
        """The uniform-random policy on the same evaluation env (the floor to beat)."""
        policy = UniformRandomPolicy(self.env.action_spec, seed=self.cfg.seed + 7)
        self._start_workers("eval")
        return evaluate_policy(self.eval_envs, policy, episodes=episodes,
                               max_steps=self.eval_len, deterministic=False)

    def transfer_payload(self) -> dict:
        """ψ* and the Fisher on replayed windows: what a later ``pt`` / ``bu`` run reads."""
        uniform = replay_loader(self.replay, self.cfg.batch_size, self.cfg.seq_len,
                                self.cfg.device)
        return transfer_payload_of(self.world_model, uniform, self.obs_key,
                                   self.cfg.fisher_batches)

    # -- checkpoints ---------------------------------------------------------------------------
    def _scratch(self) -> Path:
        """The live replay's memmaps: scratch space, emptied at start (a checkpoint keeps a
        snapshot of them)."""
        scratch = self.out / ".replay-live"
        shutil.rmtree(scratch, ignore_errors=True)
        return scratch

    def _sims(self) -> dict:
        """The simulators of the collection, warm-up and evaluation envs (their RNGs)."""
        def sim(env):
            while not hasattr(env, "sim"):
                env = env.base_env
            return env.sim
        sims = {"env": sim(self.env), "warmup_env": sim(self.warmup_env),
                "eval_env": sim(self.eval_env)}
        batch = self._eval_batch_env
        if batch is not None:
            if batch.is_closed:  # started here, not at its first reset: its RNGs can be set
                batch.start()
            sims.update({f"eval_batch{i}": sim(env) for i, env in enumerate(batch._envs)})
        return sims

    def _start_rngs(self) -> dict:
        """The envs' start-state RNGs: the simulators' here and, with ``collect_workers`` > 1,
        each running worker process's (``collect_worker<i>``, ``eval_worker<i>``; workers not
        started yet have drawn nothing)."""
        rngs = {k: s.task.random for k, s in self._sims().items()}
        for name, env in self._workers.items():
            if not env.is_closed:
                rngs.update({f"{name}_worker{i}": _WorkerRNG(env, i)
                             for i in range(env.num_workers)})
        return rngs

    def rng_state(self) -> dict:
        """Every random generator a run draws from: torch's, NumPy's and Python's, the envs'
        start-state RNGs and the random warm-up policy's generator."""
        return {**global_rng_state(),
                "envs": {k: numpy_rng_state(rng) for k, rng in self._start_rngs().items()},
                "random_policy": self.random_policy.generator.get_state()}

    def set_rng_state(self, state: dict) -> None:
        set_global_rng_state(state)
        for name in self._workers:
            if f"{name}_worker0" in state["envs"]:
                self._start_workers(name)
        for k, rng in self._start_rngs().items():
            if k in state["envs"] or not k.startswith("eval_batch"):  # older runs: one eval env
                set_numpy_rng_state(rng, state["envs"][k])
        self.random_policy.generator.set_state(state["random_policy"])

    def state_dict(self) -> dict:
        """Everything but the replay's contents (a snapshot beside it, see :meth:`save`); with
        the worker of ``overlap_actor_critic`` drained first, its actor, critic, trainer and
        generator taken back."""
        self._take_back_actor_critic()
        return {"world_model": self.world_model.state_dict(),
                "world_model_config": self.world_model.config.as_dict(),
                "agent": self.agent.state_dict(), "ac_trainer": self.ac_trainer.state_dict(),
                "model_trainer": self.model_trainer.state_dict(),
                "counters": dict(self.counters), "evals": self.evals, "history": self.history,
                "config": dataclasses.asdict(self.cfg), "env": self.cfg.env,
                "obs_key": self.obs_key, "replay_len": len(self.replay),
                "rng": self.rng_state(), "actor_critic_worker_rng": self._worker_rng}

    def load_state_dict(self, state: dict) -> None:
        self.world_model.load_state_dict(state["world_model"])
        self.agent.load_state_dict(state["agent"])
        self.ac_trainer.load_state_dict(state["ac_trainer"])
        self.model_trainer.load_state_dict(state["model_trainer"])
        self.counters.update(state["counters"])
        self.evals, self.history = list(state["evals"]), list(state["history"])
        self.logger_state = dict(state.get("logger", {}))
        self.set_rng_state(state["rng"])
        self._worker_rng = state.get("actor_critic_worker_rng")

    def save(self, extra: dict | None = None) -> Path:
        """Commit the replay and the checkpoint together: a replay snapshot in a new folder,
        then the checkpoint naming it and its content marker (one atomic rename: the switch),
        then the older snapshots and stale temporary files go. A kill at any point leaves the
        previous checkpoint with its own replay.

        Raises:
            NonFiniteCheckpointError: a NaN or infinite weight (nothing is written).
        """
        payload = {**self.state_dict(), **(extra or {})}
        check_finite(payload, self.out / "checkpoint.pt", when=f"update {self.updates}")
        name = f"replay-{self.counters['decisions']}"
        payload["replay"] = {"folder": name, **dump_replay(self.replay, self.out / name)}
        save_checkpoint(payload, self.out / "checkpoint.pt")
        (self.out / "config.json").write_text(json.dumps(dataclasses.asdict(self.cfg), indent=2))
        self._clean(keep=name)
        return self.out / "checkpoint.pt"

    def _clean(self, keep: str) -> None:
        """Remove replay snapshots other than ``keep`` and temporary files of killed saves."""
        for path in [*self.out.glob("replay-*"), *self.out.glob(".replay-*.tmp-*"),
                     *self.out.glob(".checkpoint.pt.tmp-*"), self.out / "replay"]:
            if path.name != keep and path.exists():
                shutil.rmtree(path) if path.is_dir() else path.unlink()

    @classmethod
    def resume(cls, folder: str | Path, **overrides) -> "MBACAgent":
        """The run in ``folder`` as of its last checkpoint, built from its saved config (with
        ``overrides``, e.g. ``env_steps`` and ``minutes`` to extend it), its replay cut back to
        the checkpoint's snapshot and every RNG where it was.

        Raises:
            CheckpointError: no readable MBAC checkpoint in ``folder``, or no replay snapshot
                that belongs to it.
        """
        folder = Path(folder)
        path = folder / "checkpoint.pt"
        ckpt = require_keys(load_checkpoint(path), path, "config", "counters", "rng", "replay")
        saved = {**ckpt["config"], **overrides, "out": str(folder)}
        try:
            cfg = config_from_dict(MBACConfig, saved)
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{path}: {error}") from None
        cfg.validate()
        agent = cls(cfg)
        agent.load_state_dict(ckpt)
        replay = ckpt["replay"]
        try:
            load_replay(agent.replay, folder / replay["folder"],
                        {k: v for k, v in replay.items() if k != "folder"})
        except DataError as error:
            raise CheckpointError(f"cannot resume {folder}: {error}") from None
        agent._clean(keep=replay["folder"])
        return agent


class _WorkerRNG:
    """The start-state RNG of worker ``index`` of a ParallelEnv, read and set in the worker's
    process through TorchRL's dispatch of calls to it (``env[index].sim.task.random``), with
    the ``get_state`` / ``set_state`` of the NumPy ``RandomState`` it is."""

    def __init__(self, env: ParallelEnv, index: int):
        self.env, self.index = env, index

    def get_state(self) -> tuple:
        return self.env[self.index].sim.task.random.get_state()[0]

    def set_state(self, state: tuple) -> None:
        self.env[self.index].sim.task.random.set_state(state)


class Clock:
    """Wall time of a run across resumes (``counters["wall_s"]`` carries what came before)."""

    def __init__(self, already: float = 0.0):
        self.start = time.perf_counter() - already

    def __call__(self) -> float:
        return time.perf_counter() - self.start


def summary_of(agent: MBACAgent, final: dict, random: dict, stopped_by: str) -> dict:
    """The run's ``summary.json``: the final return beside the random policy's, and what ended
    the run (``stopped_by``: ``env_steps``, ``stop_return`` or ``minutes``; with the last the
    result depends on the machine's speed: ``minutes_cap_bound``) and the torch threads its
    updates used (``--overlap-actor-critic``'s worker has one more core of its own)."""
    cfg = agent.cfg
    return {
        "env": cfg.env, "method": cfg.method, "preset": cfg.preset, "seed": cfg.seed,
        "eval_return": final["return_standard"], "eval_return_std": final["return_standard_std"],
        "eval_episodes": final["episodes"], "eval_return_train_len": final["return_train_len"],
        "random_return": random["mean"], "random_return_std": random["std"],
        "model_mse30": final.get("model_mse30"),
        "model_mse30_naive": final.get("model_mse30_naive"),
        "env_steps": agent.env_steps,
        "decisions": agent.counters["decisions"], "updates": agent.updates,
        "wall_s": round(agent.counters["wall_s"], 1), "threads": torch.get_num_threads(),
        "stopped_by": stopped_by, "minutes_cap_bound": stopped_by == "minutes",
        "initial_phase_ended_at": int(agent.rewo.switched_at),
        "init_from": cfg.init_from, "agent_from": cfg.agent_from,
        "reward_from": cfg.reward_from or (cfg.agent_from if cfg.agent_from_reward else None),
        "agent_frozen": cfg.freeze_agent,
        "agent_trains_from": (agent.counters["agent_trains_from"] if cfg.agent_waits_for_model
                              else 0),
        "standard_episode_env_steps": agent.eval_len * cfg.action_repeat,
        "warmup_kl_z": list(agent.counters.get("warmup_kl_z", [])), "base_kl_z": agent.base_kl_z,
    }
