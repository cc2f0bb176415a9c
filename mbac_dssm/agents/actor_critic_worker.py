"""The actor-critic step in a process of its own, beside the world model's (``--overlap-actor-
critic``): the two steps of an MBAC update on two cores at once.

Algorithm 1 is unchanged. Update ``k`` trains the world model on batch ``k`` (line 6), then the
actor and critic in imagination from that batch's posterior latents, through the transition and
reward model the world-model step just left (lines 7-10). The actor-critic step reads nothing the
next world-model step writes, so the worker runs step ``k`` while the main process runs the world
model's step ``k + 1``:

    main:    WM k ──▶ send(starts k, transition and reward k) ──▶ WM k+1 ──▶ wait(AC k) ──▶ send …
    worker:                                   AC k ─────────────────────▶ done

What crosses is small and goes through shared memory: the imagination starts ``[n, d_z]`` and the
transition and reward weights (one flat vector each way per update), and the actor's weights back.
The main process *drains* the worker (waits for its step and takes the actor's weights) before
anything reads the actor: at the end of each collect cycle (the actor then acts) and at every
checkpoint (which then holds the worker's whole state: critic, target critic, both optimisers and
its random generator), so a killed and resumed run repeats an uninterrupted one. The worker draws
its own random numbers (imagination's transitions and the actor's samples) from its own generator,
seeded from the run's seed: the same run on every machine, another stream than the one-process
run's, the same algorithm.

Per update, a state run spends ~50 ms in the world model and ~30 ms in the actor-critic on one
core (``benchmarks/mbac_update.py``): in series 80 ms, side by side the longer of the two.
"""
from __future__ import annotations

import multiprocessing
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict
from torch import nn

from mbac_dssm.agents.world_model_training import NonFiniteLossError

if TYPE_CHECKING:
    from mbac_dssm.agents.mbac import MBACConfig

WORKER_SEED_OFFSET = 7919
"""the worker's generator starts at ``seed + WORKER_SEED_OFFSET`` (a fresh run)"""


def imagination_parameters(world_model: nn.Module, agent: nn.Module) -> list[nn.Parameter]:
    """What imagination reads of the world model and the reward model: the transition (and the
    action gain, where the model has one) and the reward network, in a fixed order."""
    gain = [world_model.log_action_gain] if world_model.log_action_gain is not None else []
    return [*world_model.transition.parameters(), *gain, *agent.reward_model.parameters()]


def _flat(params: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1).float() for p in params])


def _copy_into(params: list[torch.Tensor], flat: torch.Tensor) -> None:
    """Copy ``flat`` into ``params`` (a copy, never a view: the buffer is rewritten later)."""
    with torch.no_grad():
        start = 0
        for p in params:
            p.copy_(flat[start:start + p.numel()].view_as(p))
            start += p.numel()


class ActorCriticWorker:
    """A process that runs :class:`~mbac_dssm.agents.actor_critic_training.ActorCriticTrainer`
    steps for the main process, one at a time, beside its world-model steps.

    Args:
        cfg: the run's (resolved) config; the worker builds its own world model, agent and
            trainer from it (:func:`~mbac_dssm.agents.mbac.build_actor_critic`).
        world_model: the main process's world model (its config and weights are sent).
        agent: the main process's agent (reward model, actor, critic).
        ac_trainer: the main process's actor-critic trainer (its state is sent).
        action_spec: the env's action spec.
        rng: the worker's torch generator state (None: seeded from ``cfg.seed``).
        starts: the number of imagination starts per step.
    """

    def __init__(self, cfg: "MBACConfig", world_model: nn.Module, agent: nn.Module, ac_trainer,
                 action_spec, rng: torch.Tensor | None, starts: int):
        import dataclasses

        context = multiprocessing.get_context("spawn")  # a clean interpreter: no GL, no OpenMP
        size = lambda params: sum(p.numel() for p in params)  # noqa: E731
        self.shared = {
            "starts": torch.zeros(starts, cfg.d_z).share_memory_(),
            "imagination": torch.zeros(size(imagination_parameters(world_model, agent)))
            .share_memory_(),
            "actor": torch.zeros(size(agent.actor.parameters())).share_memory_()}
        state = {"world_model": world_model.state_dict(), "agent": agent.state_dict(),
                 "ac_trainer": ac_trainer.state_dict()}
        self.conn, child = context.Pipe()
        self.process = context.Process(
            target=_serve, daemon=True,
            args=(child, dataclasses.asdict(cfg), world_model.config.as_dict(), action_spec, state,
                  rng, self.shared))
        self.process.start()
        child.close()
        self._answer()  # built and loaded
        self.pending = False

    def _answer(self):
        try:
            kind, payload = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"the actor-critic worker (pid {self.process.pid}) ended "
                               f"unexpectedly (exit code {self.process.exitcode})") from None
        if kind == "error":
            raise NonFiniteLossError(payload)
        if kind == "failed":
            raise RuntimeError(f"the actor-critic worker failed:\n{payload}")
        return payload

    def step(self, starts: torch.Tensor, imagination: list[torch.Tensor]) -> dict[str, float]:
        """Start an actor-critic step from ``starts`` ``[n, d_z]`` through the weights
        ``imagination`` (:func:`imagination_parameters`, as the world-model step left them);
        the logs of the step before it (empty if none was pending)."""
        logs = self.wait()
        self.shared["starts"].copy_(starts.detach())
        self.shared["imagination"].copy_(_flat(imagination))
        self.conn.send(("step", None))
        self.pending = True
        return logs

    def wait(self) -> dict[str, float]:
        """Wait for the pending step (if any); its logs."""
        if not self.pending:
            return {}
        self.pending = False
        return self._answer()

    def actor_into(self, actor: nn.Module) -> None:
        """Copy the worker's actor weights (after :meth:`wait`) into ``actor``."""
        _copy_into(list(actor.parameters()), self.shared["actor"])

    def state(self) -> dict:
        """The worker's ``agent`` (actor and critic), ``ac_trainer`` and ``rng`` state (after
        :meth:`wait`)."""
        self.conn.send(("state", None))
        return self._answer()

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
        self.conn.close()


def _serve(conn, cfg_dict: dict, world_model_config: dict, action_spec, state: dict,
           rng: torch.Tensor | None, shared: dict) -> None:
    """The worker's loop: build, load, then answer ``step`` / ``state`` / ``close``."""
    import traceback

    try:
        from mbac_dssm.agents.mbac import (MBACConfig, build_actor_critic,
                                           build_latent_agent)
        from mbac_dssm.cli import config_from_dict
        from mbac_dssm.modules.world_model import MultiLevelDVBF, WorldModelConfig

        torch.set_num_threads(1)
        cfg = config_from_dict(MBACConfig, cfg_dict)
        world_model = MultiLevelDVBF(WorldModelConfig.from_dict(world_model_config))
        world_model = world_model.to(cfg.device)
        world_model.load_state_dict(state["world_model"])
        agent = build_latent_agent(cfg, action_spec)
        agent.load_state_dict(state["agent"])
        _, trainer = build_actor_critic(cfg, world_model, agent)
        trainer.load_state_dict(state["ac_trainer"])
        if rng is None:
            torch.manual_seed(cfg.seed + WORKER_SEED_OFFSET)
        else:
            torch.set_rng_state(rng)
        imagination = imagination_parameters(world_model, agent)
        actor = list(agent.actor.parameters())
        conn.send(("ready", None))
    except Exception:  # noqa: BLE001 -- whatever it is, the main process says it
        conn.send(("failed", traceback.format_exc()))
        return
    while True:
        try:
            kind, _ = conn.recv()
        except EOFError:  # the main process is gone
            return
        if kind == "close":
            return
        try:
            if kind == "step":
                _copy_into(imagination, shared["imagination"])
                starts = TensorDict(z=shared["starts"].clone(), batch_size=[len(shared["starts"])])
                logs = trainer.step(starts)
                shared["actor"].copy_(_flat(actor))
                conn.send(("done", logs))
            elif kind == "state":
                conn.send(("state", {
                    "agent": {k: v for k, v in agent.state_dict().items()
                              if k.startswith(("actor.", "critic."))},
                    "ac_trainer": trainer.state_dict(), "rng": torch.get_rng_state()}))
        except NonFiniteLossError as error:
            conn.send(("error", str(error)))
        except Exception:  # noqa: BLE001
            conn.send(("failed", traceback.format_exc()))
