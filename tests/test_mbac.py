"""Model-based actor-critic parts: imagination, λ-returns, online filtering, the full loop."""
import dataclasses
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.imagined_env import LatentImaginationEnv
from mbac_dssm.agents.online_filter import acting_env, acting_policy
from mbac_dssm.envs import make_env
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.modules.agent import make_actor, make_critic, make_reward_module
from mbac_dssm.objectives.actor_critic import ImaginedActorCriticLoss

ROOT = Path(__file__).resolve().parents[1]


def world_model(obs_shape=(2,), d_z=4):
    return MultiLevelDVBF(WorldModelConfig(obs_shape=obs_shape, d_z=d_z, conv_channels=(8, 8, 8)))


class _Const(nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, z, *rest):
        return torch.full((*z.shape[:-1], 1), self.value) + 0 * self.dummy


def test_imagined_env_rolls_latents_and_lets_gradients_reach_the_actor_only():
    wm = world_model()
    env = LatentImaginationEnv(wm, make_reward_module(4, 1))
    actor = make_actor(4, env.action_spec)
    start = env.reset(TensorDict(z=torch.randn(6, 4), batch_size=[6]))
    td = env.rollout(7, policy=actor, auto_reset=False, tensordict=start)
    assert td["next", "z"].shape == (6, 7, 4) and td["next", "reward"].shape == (6, 7, 1)
    assert torch.equal(td["z"][:, 1:], td["next", "z"][:, :-1])  # a chain of latent steps
    assert not td["next", "done"].any()
    prior = env.reset()
    assert prior["z"].shape == (4,)  # no TensorDict: start from N(0, I)


def test_transition_mean_steps_with_the_mean_while_the_actor_still_samples():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    wm = world_model()
    env = LatentImaginationEnv(wm, make_reward_module(4, 1))
    actor = make_actor(4, env.action_spec)
    start = TensorDict(z=torch.randn(6, 4), batch_size=[6])

    def roll(fast, seed):
        torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            if fast:
                return env.fast_rollout(5, actor, start.clone())
            return env.rollout(5, policy=actor, auto_reset=False, tensordict=env.reset(start))

    def off_mean(td):  # how far each next z is from the transition's mean
        loc, _ = wm.latent_transition(td["z"], td["action"])
        return float((td["next", "z"] - loc).abs().max())

    assert off_mean(roll(True, 0)) > 1e-3  # default: a draw
    env.transition_mean = True
    assert env.transition_mean and wm.transition_module().module.mean_only is False
    for fast in (True, False):
        a, b = roll(fast, 0), roll(fast, 1)
        assert off_mean(a) < 1e-5 and off_mean(b) < 1e-5
        assert not torch.allclose(a["action"], b["action"])  # the actor still samples
    torch.testing.assert_close(roll(True, 3)["next", "z"], roll(False, 3)["next", "z"])


def test_lambda_returns_match_the_closed_form_for_constant_reward_and_value():
    wm = world_model()
    reward = TensorDictModule(_Const(1.0), in_keys=["z", "action"], out_keys=["reward"])
    env = LatentImaginationEnv(wm, reward)
    critic = TensorDictModule(_Const(10.0), in_keys=["z"], out_keys=["state_value"])
    gamma, lmbda, horizon = 0.9, 0.8, 5
    loss = ImaginedActorCriticLoss(make_actor(4, env.action_spec), critic, env,
                                   horizon=horizon, gamma=gamma, lmbda=lmbda)
    out = loss(TensorDict(z=torch.randn(3, 4), batch_size=[3]))
    g = 1.0 + gamma * 10.0  # G_{H-1}
    returns = [g]
    for _ in range(horizon - 1):  # G_t = r + γ((1-λ) V + λ G_{t+1})
        g = 1.0 + gamma * ((1 - lmbda) * 10.0 + lmbda * g)
        returns.append(g)
    assert out["lambda_return"].item() == pytest.approx(sum(returns) / horizon, rel=1e-5)
    assert out["imagined_reward"].item() == pytest.approx(1.0)


def test_actor_critic_loss_trains_actor_and_critic_but_not_the_world_model():
    wm = world_model()
    reward = make_reward_module(4, 1)
    env = LatentImaginationEnv(wm, reward)
    actor, critic = make_actor(4, env.action_spec), make_critic(4)
    loss = ImaginedActorCriticLoss(actor, critic, env, horizon=6)
    out = loss(TensorDict(z=torch.randn(2, 5, 4), batch_size=[2, 5]))
    (out["loss_actor"] + out["loss_value"]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())
    assert all(p.grad is None for p in wm.parameters())
    assert all(p.grad is None for p in reward.parameters())
    assert all(p.requires_grad for p in wm.parameters())  # held out only during the loss
    loss.set_keys(state="latent")
    assert loss(TensorDict(latent=torch.randn(3, 4), batch_size=[3]))["loss_actor"].isfinite()


@pytest.mark.parametrize("name", ["pendulum-state", "pendulum-pixels"])
def test_online_filter_gives_the_training_filters_posterior_while_acting(name):
    pixels = name.endswith("pixels")
    wm = world_model((3, 32, 32) if pixels else (2,))
    env = acting_env(make_env(name, seed=0, max_steps=10), wm)
    policy = acting_policy(wm, make_actor(4, env.action_spec), "pixels" if pixels else
                           "observation")
    td = env.rollout(10, policy=policy)
    key = "pixels" if pixels else "observation"
    offline = wm.filter(td[key][None], td["action"][None], sample_latents=False).z_loc[0]
    k = wm.config.k_init
    torch.testing.assert_close(td["z"][k - 1:], offline[k - 1:], atol=1e-5, rtol=1e-5)
    td2 = env.rollout(4, policy=policy)  # a new episode restarts the filter
    assert td2["filter_t"][0].item() == 0


def test_online_filter_restarts_a_row_whose_fused_mean_diverges():
    """A transition z' = 2 z with its std at the floor: the fusion trusts it and, open loop,
    the filter's mean doubles each step (inf within ~130 of a 250-decision episode). The guard
    restarts the row from the latest observation as at a reset, so every z stays in bounds."""
    from mbac_dssm.modules.networks import Transition

    wm = world_model((2,))
    c = wm.config
    unstable = Transition(c.d_z, c.action_dim, hidden=())
    with torch.no_grad():
        last = unstable.net[-1]
        last.weight.zero_(), last.bias.zero_()
        last.weight[:c.d_z, :c.d_z] = torch.eye(c.d_z)  # delta = z
        last.bias[c.d_z:] = -30.0  # the std at its floor
    wm.transition = unstable
    env = acting_env(make_env("pendulum-state", seed=0, max_steps=250), wm)
    actor = make_actor(4, env.action_spec)
    policy = acting_policy(wm, actor, "observation", restart_above=1e9)
    td = env.rollout(250, policy=policy)
    z = td["z"]
    assert torch.isfinite(z).all() and z.abs().max() <= 1e9
    t_next = td["next", "filter_t"].reshape(-1)
    restarts = int((t_next[1:] == 1).sum())
    assert restarts >= 2 and policy[0].restarts == restarts
    # what it replaces: without a restart z overflows, the actor's action is NaN and MuJoCo
    # stops the episode
    from dm_control.rl.control import PhysicsError

    free = acting_policy(wm, actor, "observation", restart_above=float("inf"))
    with pytest.raises(PhysicsError, match="BADCTRL"):
        env.rollout(250, policy=free)
    # restarted rows follow the reset's schedule: z at t = k - 1 after a restart is the
    # training filter's on the k observations since it
    restart = int((t_next[1:] == 1).nonzero()[0]) + 1
    k = c.k_init
    window = slice(restart, restart + k)
    offline = wm.filter(td["observation"][window][None], td["action"][window][None],
                        sample_latents=False).z_loc[0, -1]
    torch.testing.assert_close(td["z"][restart + k - 1], offline, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="restart_above"):
        acting_policy(wm, actor, "observation", restart_above=0.0)


def _mbac_args(out, env_steps):
    return [sys.executable, str(ROOT / "recipes" / "train_mbac.py"), "--env",
            "pendulum-pixels", "--out", str(out), "--env-steps", str(env_steps),
            "--init-steps", "40", "--warmup-updates", "4", "--traj-len", "20",
            "--collect-every", "3", "--eval-every", "160", "--eval-episodes", "1",
            "--final-episodes", "2", "--checkpoint-every", "2", "--batch-size", "4",
            "--seq-len", "8", "--d-y", "4", "--d-z", "3", "--conv-channels", "8", "8", "8",
            "--threads", "1", "--no-progress"]


def test_full_mbac_loop_warms_up_updates_collects_evaluates_and_resumes_after_a_kill(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    # 1. start a run and kill it once it has checkpointed inside the main loop
    proc = subprocess.Popen(_mbac_args(out, 2000), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    ckpt = out / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline:
        if ckpt.exists():
            try:
                state = load_checkpoint(ckpt)
            except Exception:  # noqa: BLE001 - being replaced right now
                state = None
            if state and state["counters"]["episodes"] >= 3:
                break
        if proc.poll() is not None:
            pytest.fail(f"run ended before it could be killed: {proc.stderr.read()[-2000:]}")
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = load_checkpoint(ckpt)
    assert before["counters"]["updates"] >= 4 and not (out / "summary.json").exists()
    # 2. resume: continues from the checkpoint with the replay buffer intact, then finishes
    resumed = subprocess.run([*_mbac_args(out, 480)[:2], "--resume", str(out), "--env-steps",
                              "480", "--no-progress"], env=env, capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    after = load_checkpoint(ckpt)
    assert summary["env_steps"] >= 480 and after["counters"]["updates"] > before["counters"][
        "updates"]
    assert after["counters"]["episodes"] > before["counters"]["episodes"]
    assert summary["random_return"] >= 0 and "eval_return" in summary
    rows = json.loads((out / "eval.json").read_text())  # periodic: 1 episode, the final: 2
    assert summary["eval_episodes"] == 2 and rows[-1]["episodes"] == 2
    assert rows[-1]["return_standard"] == summary["eval_return"]
    assert {r["episodes"] for r in rows[:-1]} == {1}
    for key in ("filter_restarts", "collect_filter_restarts"):  # the guard's counts
        assert all(isinstance(r[key], int) and r[key] >= 0 for r in rows), key
    from mbac_dssm.data import read_memmap_tree
    replay = read_memmap_tree(out / after["replay"]["folder"], after["replay"]["len"])
    assert len(replay) == after["counters"]["decisions"]
    eps = replay["episode"]
    assert torch.equal(eps.unique(), torch.arange(after["counters"]["episodes"]))
    for name in ("rewards.png", "rollout.gif", "eval.json", "world_model_curves.png"):
        assert (out / name).stat().st_size > 0
    # 3. the checkpoint carries what transfer needs
    assert {"psi_star", "fisher", "agent", "world_model_config"} <= set(after)


@pytest.mark.parametrize("minutes, expected, eta", [(0.5, 320, "00:08"), (60.0, 2000, "02:56"),
                                                    (0.0, 2000, "02:56")])
def test_progress_bar_total_is_the_env_steps_the_minutes_let_the_run_reach(tmp_path, minutes,
                                                                          expected, eta):
    """At a steady 8 s per 80-env-step cycle a 30-second cap ends a 2000-env-step run at 320:
    at 240 env steps (24 s) one more cycle starts before the cap. The bar says 320, not 2000,
    and its ETA is that cycle's 8 s; without a binding cap it keeps --env-steps, 176 s away."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.recipes.logs import make_logger
    from mbac_dssm.recipes.progress import Progress

    cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                      out=str(tmp_path / "run"), seed=0, traj_len=20, seq_len=16, init_steps=60,
                      device="cpu", env_steps=2000, minutes=minutes, progress=True,
                      warmup_updates=0, eval_every=100_000, final_episodes=0)
    agent = MBACAgent(cfg)
    agent.evals = [{"env_steps": 0}]  # the warm-up's evaluation is done
    progress = Progress(agent, make_logger(cfg, agent.out), clock=lambda: agent.env_steps / 10)
    assert "<?, ?env step/s" in progress.bar.format_meter(**progress.bar.format_dict)
    progress.main_loop()  # the warm-up collection stands in for the main loop's trajectories
    agent.collect_warmup(on_trajectory=progress.collected)
    meter = progress.bar.format_meter(**progress.bar.format_dict)
    progress.close()
    agent.close()
    assert agent.env_steps == 60 * cfg.action_repeat < expected
    assert progress.bar.total == expected
    assert f"<{eta}, 10.00env step/s" in meter, meter


def test_eta_sums_the_warmup_the_cycles_and_the_evaluations_left_at_their_measured_costs(
        tmp_path):
    """Before the main loop has run, a cycle costs its updates at the timed world-model and
    actor-critic steps plus its trajectory; then the loop's own pace takes over."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.recipes.progress import WorkClock

    cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                      out=str(tmp_path / "run"), traj_len=20, collect_every=20, init_steps=40,
                      warmup_updates=10, env_steps=400, eval_every=160, eval_episodes=2,
                      final_episodes=3, device="cpu", progress=False)
    agent = MBACAgent(cfg)
    now = [0.0]
    work = WorkClock(agent, clock=lambda: now[0])
    assert math.isnan(work.seconds_left(400))  # nothing measured yet
    work.parts = {"world_model": 0.2, "actor_critic": 0.05}
    work.decision, work.warmup_update = 0.01, 0.3
    agent.counters["decisions"] = 40  # 160 env steps collected, no update yet
    standard = agent.eval_len
    cycles = 3  # 160 -> 400 env steps, 80 a cycle
    cycle = 20 * (0.2 + 0.05) + 20 * 0.01
    evals = (400 // 160 - 160 // 160) + 1  # 320, and the warm-up's own
    expected = (10 * 0.3 + cycles * cycle + evals * 2 * (20 + standard) * 0.01
                + 3 * (20 + 2 * standard) * 0.01)
    assert work.seconds_left(400) == pytest.approx(expected)
    work.cycle_done(), work.cycle_done()  # the loop's own pace: 0 s a cycle here
    now[0] = 7.0
    work.cycle_done()
    assert work.cycle_seconds() == pytest.approx(3.5)
    # REWO's initial phase ends: its dearer cycles leave the pace, which is measured anew
    agent.rewo._initial_phase.fill_(False)
    now[0] = 9.0
    work.cycle_done()
    assert work.cycle_seconds() == pytest.approx(cycle)  # one point: the parts' cost again
    now[0] = 10.0
    work.cycle_done()
    assert work.cycle_seconds() == pytest.approx(1.0)
    agent.close()


def test_timing_the_update_parts_leaves_the_run_as_it_was(tmp_path):
    """Two runs of the same seed, one of them timing its update's parts on copies first, reach
    the same weights after an update."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    def one_update(name, timed):
        torch.manual_seed(0)
        cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                          out=str(tmp_path / name), traj_len=20, seq_len=8, batch_size=4,
                          init_steps=40, device="cpu", progress=False)
        agent = MBACAgent(cfg)
        agent.collect_warmup()
        if timed:
            seconds = agent.time_update_parts()
            assert set(seconds) == {"world_model", "actor_critic"}
            assert min(seconds.values()) > 0
            assert agent.rewo.initial_phase  # the copy's REWO went to the main phase, not this
        agent.update(train_agent=True)
        agent.close()
        return [p.detach().clone() for p in (*agent.world_model.parameters(),
                                              *agent.agent.parameters())]

    for p, q in zip(one_update("plain", timed=False), one_update("timed", timed=True)):
        assert torch.equal(p, q)


def _tiny_state_base(tmp_path):
    """A 4-update pendulum-state sequence model (d_y 4, d_z 3) with ψ* and F at tmp_path/base."""
    from mbac_dssm.agents.presets import sequence_model_defaults, with_preset
    from mbac_dssm.data import collect_dataset
    from mbac_dssm.recipes import train_sequence_model as seq

    data = tmp_path / "pend"
    collect_dataset("pendulum-state", episodes=6, steps=40, out=data, progress=False)
    seq.main(with_preset(seq.Config, sequence_model_defaults, env="pendulum-state", data=str(data),
                         out=str(tmp_path / "base"), updates=4, d_y=4, d_z=3, batch_size=4,
                         seq_len=8, val_every=100, fisher_batches=1, progress=False, threads=1))


def test_mbac_with_bu_from_a_state_model_and_an_agent_from_another_run(tmp_path):
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.agents.transfer import transfer_alignment
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import train_mbac as mbac

    def config(**values):
        return with_preset(mbac.Config, mbac_defaults, **values)

    _tiny_state_base(tmp_path)
    tiny = dict(init_steps=40, warmup_updates=2, traj_len=20, collect_every=2, eval_every=10_000,
                eval_episodes=1, final_episodes=1, checkpoint_every=100, batch_size=4, seq_len=8,
                d_y=4, d_z=3, conv_channels=(8, 8, 8), threads=1, progress=False, env_steps=240)
    donor = mbac.main(config(env="pendulum-pixels", out=str(tmp_path / "donor"), **tiny))
    assert donor["method"] == "scratch"
    donor_path = str(tmp_path / "donor" / "checkpoint.pt")
    base_path = str(tmp_path / "base" / "checkpoint.pt")
    summary = mbac.main(config(env="pendulum-pixels-heavy", method="bu", init_from=base_path,
                               agent_from=donor_path, agent_from_reward=True,
                               out=str(tmp_path / "bu"), **tiny))
    assert summary["method"] == "bu" and summary["env"] == "pendulum-pixels-heavy"
    assert summary["reward_from"] == donor_path
    ckpt = load_checkpoint(tmp_path / "bu" / "checkpoint.pt")
    assert "curriculum" in ckpt["model_trainer"]

    def moved(run, part):
        """Largest change of the agent's ``part`` from the donor's."""
        own = load_checkpoint(tmp_path / run / "checkpoint.pt")["agent"]
        given = load_checkpoint(donor_path)["agent"]
        return max(float((own[k] - v).abs().max()) for k, v in given.items()
                   if k.startswith(part))

    assert moved("bu", "reward_model.") > 1e-5  # loaded, then trained on this run's replay
    # --freeze-agent: the loaded actor, critic and reward model act as loaded; ψ still learns
    frozen = mbac.main(config(env="pendulum-pixels-heavy", method="bu", init_from=base_path,
                              agent_from=donor_path, agent_from_reward=True, freeze_agent=True,
                              out=str(tmp_path / "frozen"), **tiny))
    assert frozen["agent_frozen"] and frozen["updates"] > 0
    assert max(moved("frozen", part) for part in ("actor.", "critic.", "reward_model.")) == 0.0
    psi = load_checkpoint(base_path)["world_model"]  # ψ*, loaded and trained under bu
    own = load_checkpoint(tmp_path / "frozen" / "checkpoint.pt")["world_model"]
    assert any(not torch.equal(own[k], v) for k, v in psi.items() if k.startswith("transition."))
    # --agent-waits-for-model: the loaded actor and critic act as loaded until λ_rec first
    # relaxes to 1 in REWO's main phase (never here: ζ_rec cannot be met), the reward model trains
    held = mbac.main(config(env="pendulum-pixels-heavy", method="bu", init_from=base_path,
                            agent_from=donor_path, agent_from_reward=True, zeta_rec=-1e9,
                            agent_waits_for_model=True, out=str(tmp_path / "held"), **tiny))
    assert held["agent_trains_from"] == -1
    assert max(moved("held", part) for part in ("actor.", "critic.")) == 0.0
    assert moved("held", "reward_model.") > 1e-5
    # met at the first update and λ_rec starting at 1: they train from the end of the warm-up
    waited = mbac.main(config(env="pendulum-pixels-heavy", method="bu", init_from=base_path,
                              agent_from=donor_path, agent_from_reward=True, zeta_rec=1e9,
                              lambda_rec_init=1.0, agent_waits_for_model=True,
                              out=str(tmp_path / "waited"), **tiny))
    assert waited["agent_trains_from"] == tiny["warmup_updates"]
    assert min(moved("waited", part) for part in ("actor.", "critic.")) > 1e-5
    # --reward-from: the donor's reward model alone; the actor starts fresh
    summary = mbac.main(config(env="pendulum-pixels-heavy", method="bu", init_from=base_path,
                               reward_from=donor_path, out=str(tmp_path / "donor-reward"),
                               seed=1, **tiny))  # another seed: another initial actor
    assert summary["reward_from"] == donor_path and summary["agent_from"] is None
    fresh = load_checkpoint(tmp_path / "donor-reward" / "checkpoint.pt")["agent"]
    given = load_checkpoint(donor_path)["agent"]
    assert max(float((fresh[k] - v).abs().max()) for k, v in given.items()
               if k.startswith("actor.")) > 0.01  # not the donor's actor
    with pytest.raises(ConfigError, match="needs --init-from"):
        mbac.main(config(env="pendulum-pixels", method="pt", out=str(tmp_path / "x"), **tiny))
    with pytest.raises(ValueError, match="pixel model with no state base"):
        transfer_alignment(tmp_path / "bu" / "checkpoint.pt", donor_path)
    with pytest.raises(ConfigError, match="give one"):
        mbac.main(config(env="pendulum-pixels", agent_from=donor_path, agent_from_reward=True,
                         reward_from=donor_path, out=str(tmp_path / "x"), **tiny))
    with pytest.raises(ConfigError, match="--freeze-agent keeps a loaded agent"):
        mbac.main(config(env="pendulum-pixels", freeze_agent=True, out=str(tmp_path / "x"),
                         **tiny))
    with pytest.raises(ConfigError, match="--agent-waits-for-model holds the agent"):
        mbac.main(config(env="pendulum-pixels", agent_waits_for_model=True, freeze_agent=True,
                         agent_from=donor_path, out=str(tmp_path / "x"), **tiny))
    # a fresh agent waits as a loaded one: held while ζ_rec is unmet, whatever the updates
    for steps in (240, 320):
        held = mbac.main(config(env="pendulum-pixels", zeta_rec=-1e9, agent_waits_for_model=True,
                                out=str(tmp_path / f"fresh-held-{steps}"),
                                **dict(tiny, env_steps=steps)))
        assert held["agent_trains_from"] == -1
    agents = [load_checkpoint(tmp_path / f"fresh-held-{steps}" / "checkpoint.pt")["agent"]
              for steps in (240, 320)]
    assert all(torch.equal(agents[0][k], v) for k, v in agents[1].items()
               if k.startswith(("actor.", "critic.")))
    assert any(not torch.equal(agents[0][k], v) for k, v in agents[1].items()
               if k.startswith("reward_model."))
    waited = mbac.main(config(env="pendulum-pixels", zeta_rec=1e9, lambda_rec_init=1.0,
                              agent_waits_for_model=True, out=str(tmp_path / "fresh-waited"),
                              **tiny))
    assert waited["agent_trains_from"] == tiny["warmup_updates"]


def test_held_out_restores_each_parameters_flag_where_torchrls_hold_out_net_does_not():
    from torchrl.objectives.utils import hold_out_net

    from mbac_dssm.objectives.actor_critic import held_out

    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 2))  # trainable, frozen
    net[1].requires_grad_(False)
    with held_out(net):
        assert not any(p.requires_grad for p in net.parameters())
    assert [p.requires_grad for p in net.parameters()] == [True, True, False, False]
    with hold_out_net(net):
        pass
    assert all(p.requires_grad for p in net.parameters())  # the frozen layer came back trainable


def test_freeze_keeps_those_parts_of_the_base_psi_through_model_and_actor_critic_updates(tmp_path):
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.agents.transfer import psi_state, world_model_of
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import train_mbac as mbac

    _tiny_state_base(tmp_path)
    base_path = tmp_path / "base" / "checkpoint.pt"
    base = load_checkpoint(base_path)
    tiny = dict(env="pendulum-pixels", method="pt", init_from=str(base_path), init_steps=40,
                warmup_updates=2, traj_len=20, collect_every=2, eval_every=10_000,
                eval_episodes=1, final_episodes=1, checkpoint_every=100, batch_size=4, seq_len=8,
                d_y=4, d_z=3, conv_channels=(8, 8, 8), threads=1, progress=False, env_steps=240)

    def psi_moved(name, part=""):
        wm, _ = world_model_of(tmp_path / name / "checkpoint.pt")
        base_psi = {k: v for k, v in base["world_model"].items() if k in psi_state(wm)
                    and k.startswith(part)}
        return max(float((psi_state(wm)[k] - v).abs().max()) for k, v in base_psi.items())

    every = ("z_encoder", "transition", "initial_net")
    for name, freeze in (("free", ()), ("frozen", every), ("transition", ("transition",))):
        mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / name),
                              freeze=freeze, **tiny))
    assert psi_moved("free") > 1e-4  # pt trains ψ (slowly) ...
    assert psi_moved("frozen") == 0.0  # ... frozen, not one actor-critic step made it trainable
    assert psi_moved("transition", "transition") == 0.0 < psi_moved("transition", "z_encoder")
    # the action gain trains beside the frozen transition (a task parameter, outside ψ)
    mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "gain"),
                          freeze=("transition",), action_gain=True, **tiny))
    assert psi_moved("gain", "transition") == 0.0
    gained, _ = world_model_of(tmp_path / "gain" / "checkpoint.pt")
    assert gained.log_action_gain is not None and float(gained.log_action_gain.abs()) > 0
    # a known gain stays where it is set
    mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "known"),
                          freeze=("transition",), action_gain=True, action_gain_fixed=0.5, **tiny))
    known, _ = world_model_of(tmp_path / "known" / "checkpoint.pt")
    assert float(known.action_gain()) == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(ConfigError, match="give --action-gain too"):
        mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "z"),
                              action_gain_fixed=0.5, **tiny))
    with pytest.raises(ConfigError, match="--freeze keeps"):
        mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "x"),
                              **{**tiny, "method": "scratch", "init_from": None,
                                 "freeze": every}))
    with pytest.raises(ConfigError, match="not a part of ψ"):
        mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "y"),
                              **{**tiny, "freeze": ("y_encoder",)}))


def test_balanced_reward_loss_gives_rare_rewards_half_the_weight():
    from mbac_dssm.objectives.reward import RewardModelLoss

    reward = TensorDictModule(_Const(0.0), in_keys=["z", "action"], out_keys=["reward"])
    r = torch.zeros(2, 50, 1)
    r[0, 3] = 4.0  # one rewarded step in a hundred
    batch = TensorDict({("posterior", "z"): torch.randn(2, 50, 4), "action": torch.rand(2, 50, 1),
                        ("next", "reward"): r}, batch_size=[2, 50])
    plain = RewardModelLoss(reward)(batch)["loss_reward"]
    balanced = RewardModelLoss(reward, balance=True)(batch)["loss_reward"]
    assert plain.item() == pytest.approx(0.5 * 16 / 100)
    assert balanced.item() == pytest.approx(0.25 * 16)  # the rewarded step's error counts as half


class _Level(nn.Module):
    """One learnable prediction for every step."""

    def __init__(self):
        super().__init__()
        self.level = nn.Parameter(torch.zeros(()))

    def forward(self, z, *rest):
        return self.level.expand(*z.shape[:-1], 1)


def test_reward_loss_share_sets_the_floor_of_an_uninformed_model():
    from mbac_dssm.objectives.reward import RewardModelLoss

    r = torch.zeros(2, 50, 1)
    r[0, 3] = 4.0  # one rewarded step in a hundred
    batch = TensorDict({("posterior", "z"): torch.randn(2, 50, 4), "action": torch.rand(2, 50, 1),
                        ("next", "reward"): r}, batch_size=[2, 50])
    for share in (0.5, 0.2, 0.05):
        level = _Level()
        loss = RewardModelLoss(TensorDictModule(level, in_keys=["z", "action"],
                                                out_keys=["reward"]),
                               balance=True, rewarded_share=share)
        assert loss(batch)["loss_reward"].item() == pytest.approx(0.5 * share * 16)
        opt = torch.optim.SGD(level.parameters(), lr=0.5)
        for _ in range(200):
            opt.zero_grad()
            loss(batch)["loss_reward"].backward()
            opt.step()
        # ½[s (c - 4)² + (1 - s) c²] is least at c = 4 s: the share is the floor's scale
        assert level.level.item() == pytest.approx(4.0 * share, abs=1e-4)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="rewarded_share"):
            RewardModelLoss(TensorDictModule(_Level(), in_keys=["z", "action"],
                                             out_keys=["reward"]), rewarded_share=bad)


def test_reward_loss_lets_its_share_of_the_gradient_into_the_latents():
    from mbac_dssm.objectives.reward import RewardModelLoss

    torch.manual_seed(0)
    reward = make_reward_module(3, 1, (16,))
    z0, r = torch.randn(2, 5, 3), 2.0 * torch.rand(2, 5, 1)

    def grads(share):
        z = z0.clone().requires_grad_(True)
        reward.zero_grad()
        batch = TensorDict({("posterior", "z"): z, "action": torch.ones(2, 5, 1),
                            ("next", "reward"): r}, batch_size=[2, 5])
        loss = RewardModelLoss(reward, latent_grad=share)(batch)["loss_reward"]
        loss.backward()
        return loss.detach(), z.grad, [p.grad.clone() for p in reward.parameters()]

    detached, half, whole = grads(0.0), grads(0.5), grads(1.0)
    assert detached[1] is None  # the default: the latent space is the ELBO's alone
    assert whole[1].abs().sum() > 0
    torch.testing.assert_close(half[1], 0.5 * whole[1])
    for value, _, own in (half, whole):  # the loss and the reward model's own step unchanged
        assert value == detached[0]
        for a, b in zip(own, detached[2]):
            torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="latent_grad"):
        RewardModelLoss(reward, latent_grad=1.5)


def test_bounded_reward_model_stays_in_range_and_fits_rewards_inside_it():
    from mbac_dssm.objectives.reward import RewardModelLoss

    torch.manual_seed(0)
    reward = make_reward_module(2, 1, (32, 32), reward_range=(0.0, 4.0))
    far = reward(TensorDict(z=1e3 * torch.randn(256, 2), action=torch.rand(256, 1),
                            batch_size=[256]))["reward"]
    assert far.min() >= 0.0 and far.max() <= 4.0  # no extrapolation outside the range
    z = torch.randn(8, 32, 2)
    target = 4.0 * (z[..., :1] > 1.0).float()  # sparse: ~16 % of the steps earn 4
    batch = TensorDict({("posterior", "z"): z, "action": torch.zeros(8, 32, 1),
                        ("next", "reward"): target}, batch_size=[8, 32])
    loss = RewardModelLoss(reward, balance=True)
    opt = torch.optim.Adam(reward.parameters(), lr=3e-3)
    first = loss(batch)["reward_mse"].item()
    for _ in range(300):
        opt.zero_grad()
        loss(batch)["loss_reward"].backward()
        opt.step()
    assert loss(batch)["reward_mse"].item() < 0.05 * first
    with pytest.raises(ValueError, match="high > low"):
        make_reward_module(2, 1, reward_range=(1.0, 1.0))


def test_compare_mbac_runs_methods_in_parallel_reuses_finished_runs_and_reports(tmp_path):
    from mbac_dssm.recipes import compare_mbac as compare

    _tiny_state_base(tmp_path)
    tiny = ("--init-steps 40 --warmup-updates 2 --traj-len 20 --collect-every 2 --eval-every 80 "
            "--eval-episodes 1 --final-episodes 2 --batch-size 4 --seq-len 8 --env-steps 240")
    cfg = compare.Config(base=str(tmp_path / "base" / "checkpoint.pt"), env="pendulum-state",
                         seeds=(0,), run_args=tiny, jobs=2, threads=1, out=str(tmp_path / "cmp"))
    summary = compare.main(cfg)
    rows = summary["methods"]
    assert set(rows) == {"scratch", "pt", "bu"}
    for method, row in rows.items():
        run = json.loads((tmp_path / "cmp" / f"{method}-s0" / "summary.json").read_text())
        assert run["method"] == method and run["env_steps"] == 240 and run["seed"] == 0
        assert row["eval_return"] == [run["eval_return"]]  # the table quotes the runs
        ckpt = load_checkpoint(tmp_path / "cmp" / f"{method}-s0" / "checkpoint.pt")
        assert (ckpt["world_model_config"]["d_y"], ckpt["world_model_config"]["d_z"]) == (4, 3)
        assert (ckpt["config"]["init_from"] is None) == (method == "scratch")
    assert rows["bu"]["beats_scratch"] == [rows["bu"]["eval_return"][0]
                                           > rows["scratch"]["eval_return"][0]]
    assert "| bu |" in (tmp_path / "cmp" / "compare.md").read_text()
    assert (tmp_path / "cmp" / "returns.png").stat().st_size > 0
    # a second seed: only its runs are launched, seed 0's are reused
    summary = compare.main(dataclasses.replace(cfg, seeds=(0, 1), methods=("scratch", "bu")))
    assert summary["methods"]["bu"]["seeds"] == [0, 1]
    log = (tmp_path / "cmp" / "bu-s0" / "run.log").read_text()
    assert log.count("$ ") == 1
    with pytest.raises(SystemExit, match="unknown methods"):
        compare.main(dataclasses.replace(cfg, methods=("sac",)))
    # the same finished folders compared by arm (compare_runs: runs launched by hand)
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import compare_runs

    folders = {m: [tmp_path / "cmp" / f"{m}-s{s}" for s in (0, 1)] for m in ("scratch", "bu")}
    evals = {m: [{row["env_steps"]: row["return_standard"]
                  for row in json.loads((f / "eval.json").read_text())} for f in fs]
             for m, fs in folders.items()}
    target = min(max(curve.values()) for curves in evals.values() for curve in curves)
    first = {m: [min(step for step, r in curve.items() if r >= target) for curve in curves]
             for m, curves in evals.items()}
    by_arm = compare_runs.main(compare_runs.Config(
        arms=tuple(f"{m}={','.join(map(str, fs))}" for m, fs in folders.items()),
        reach_return=target, bootstrap_reps=50, out=str(tmp_path / "arms")))
    assert by_arm["baseline"] == "scratch"  # the first arm
    for m in folders:
        assert by_arm["arms"][m]["reach_env_steps"] == first[m]
        assert by_arm["arms"][m]["eval_return"] == summary["methods"][m]["eval_return"]
    assert by_arm["arms"]["bu"]["reach_ratio_to_baseline"] == pytest.approx(
        statistics.median(first["bu"]) / statistics.median(first["scratch"]))
    assert "| bu |" in (tmp_path / "arms" / "compare.md").read_text()
    assert (tmp_path / "arms" / "returns.png").stat().st_size > 0
    for arms, match in ((("bu",), "LABEL=RUN"), (("bu=" + str(tmp_path),), "no summary.json"),
                        (("a=" + str(folders["bu"][0]), "a=" + str(folders["bu"][1])), "twice")):
        with pytest.raises(ConfigError, match=match):
            compare_runs.Config(arms=arms).parsed_arms()


def test_compare_runs_reach_ratio_is_a_bound_where_the_baseline_never_reaches():
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import compare_runs

    def run(seed, steps, returns):
        evals = [{"env_steps": s, "return_standard": r} for s, r in zip(steps, returns)]
        return {"seed": seed, "run": f"r{seed}", "evals": evals,
                "summary": {"eval_return": returns[-1], "env_steps": steps[-1], "updates": 1}}

    results = {"fresh": [run(0, (20_000, 60_000, 100_000), (40.0, 60.0, 50.0))],
               "agent": [run(0, (20_000, 24_000, 28_000), (100.0, 600.0, 300.0)),
                         run(1, (20_000, 24_000), (550.0, 200.0))]}
    cfg = compare_runs.Config(reach_return=500.0, bootstrap_reps=20)
    arms = compare_runs.summarise(results, cfg)["arms"]
    assert arms["agent"]["reach_env_steps"] == [24_000, 20_000]
    assert arms["fresh"]["reach_env_steps"] == [None]
    assert arms["agent"]["reach_ratio_to_baseline"] is None
    assert arms["agent"]["reach_ratio_below"] == pytest.approx(22_000 / 100_000)
    both = compare_runs.summarise({"fresh": results["agent"][1:], "agent": results["agent"][:1]},
                                  cfg)["arms"]["agent"]
    assert both["reach_ratio_to_baseline"] == pytest.approx(24_000 / 20_000)
    assert both["reach_ratio_below"] is None
    # sustained: the mean of two consecutive evaluations (600 then 300: 450) never reaches 500
    sustained = compare_runs.summarise(results, dataclasses.replace(cfg, reach_window=2))
    assert sustained["arms"]["agent"]["reach_env_steps"] == [None, None]
    assert "the mean of it and the 1 before it" in compare_runs.markdown(sustained)
    with pytest.raises(ConfigError, match="--reach-window"):
        compare_runs.Config(arms=("a=nowhere",), reach_window=0).parsed_arms()


def test_return_normalisation_scales_the_actor_loss_by_the_percentile_range():
    wm = world_model((2,), d_z=3)
    env = LatentImaginationEnv(wm, make_reward_module(3, 1))
    actor, critic = make_actor(3, env.action_spec), make_critic(3)
    plain = ImaginedActorCriticLoss(actor, critic, env, horizon=5)
    normed = ImaginedActorCriticLoss(actor, critic, env, horizon=5, return_norm=True,
                                     return_norm_decay=0.5)
    normed.load_state_dict(plain.state_dict(), strict=False)
    returns = torch.tensor([[0.0, 10.0, 20.0, 30.0]]).repeat(50, 1)
    spread = torch.quantile(returns.flatten(), torch.tensor([0.05, 0.95]))
    first = normed._return_scale(returns)
    assert float(first) == pytest.approx(float(spread[1] - spread[0]))
    small = normed._return_scale(0.01 * returns)  # EMA with decay 0.5, then the floor of 1
    assert float(small) == pytest.approx(max(1.0, 0.5 * float(first) + 0.5 * 0.3), rel=1e-4)
    assert plain._return_scale(returns) == 1.0
    z = TensorDict(z=torch.randn(16, 3), batch_size=[16])
    torch.manual_seed(1)
    a = plain(z)
    torch.manual_seed(1)
    b = normed(z)
    scale = float(b["return_range"].clamp(min=1.0))
    torch.testing.assert_close(b["loss_actor"], a["loss_actor"] / scale)


def test_advantage_objective_is_the_score_function_of_the_fixed_imagined_actions():
    """H = 1 with a constant reward r and a constant critic c: every advantage is r + γc − c, so
    the actor's loss is −(r + γc − c) · mean log π(u | z) of the imagined actions; the world
    model gets no gradient."""
    from torchrl.modules import ValueOperator

    r, c, gamma = 2.0, 5.0, 0.9
    wm = world_model((2,), d_z=3)
    reward = TensorDictModule(_Const(r), in_keys=["z", "action"], out_keys=["reward"])
    env = LatentImaginationEnv(wm, reward)
    actor = make_actor(3, env.action_spec)
    loss = ImaginedActorCriticLoss(actor, ValueOperator(_Const(c), in_keys=["z"]), env,
                                   horizon=1, gamma=gamma, actor_objective="advantage")
    start = TensorDict(z=torch.randn(64, 3), batch_size=[64])
    torch.manual_seed(3)
    out = loss(start)
    torch.manual_seed(3)
    with torch.no_grad():
        traj = loss.imagine(start)
    dist = actor.get_dist(traj.select("z"))
    expected = -(r + gamma * c - c) * dist.log_prob(traj["action"]).mean()
    torch.testing.assert_close(out["loss_actor"], expected)
    out["loss_actor"].backward()
    assert all(p.grad is None for p in wm.parameters())
    assert sum(float(p.grad.abs().sum()) for p in actor.parameters()) > 0
    with pytest.raises(ValueError, match="actor_objective"):
        ImaginedActorCriticLoss(actor, make_critic(3), env, actor_objective="reinforce")


def test_actor_loc_bound_keeps_the_location_before_the_tanh_inside_the_bound():
    from torchrl.data import Bounded

    spec = Bounded(-1.0, 1.0, shape=(1,))
    z = TensorDict(z=torch.randn(5, 3), batch_size=[5])
    for bound, expected in ((5.0, 5.0), (0.0, 100.0)):
        actor = make_actor(3, spec, loc_bound=bound)
        last = [m for m in actor.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(100.0)
        torch.testing.assert_close(actor.get_dist(z).loc, torch.full((5, 1), expected))


def test_value_range_keeps_every_lambda_return_inside_the_possible_values():
    wm = world_model((2,), d_z=3)
    reward = make_reward_module(3, 1, reward_range=(0.0, 1.0))
    env = LatentImaginationEnv(wm, reward)
    critic = make_critic(3)
    with torch.no_grad():  # a critic that overestimates wildly
        critic.module[-1].bias.fill_(1e4)
    loss = ImaginedActorCriticLoss(make_actor(3, env.action_spec), critic, env, horizon=6,
                                   gamma=0.9, value_range=(0.0, 10.0))
    free = ImaginedActorCriticLoss(make_actor(3, env.action_spec), critic, env, horizon=6,
                                   gamma=0.9)
    z = TensorDict(z=torch.randn(32, 3), batch_size=[32])
    assert 0.0 <= loss(z)["lambda_return"].item() <= 10.0
    assert free(z)["lambda_return"].item() > 1e3


def test_curriculum_trains_a_state_base_then_pixels_from_it_and_reuses_finished_stages(tmp_path):
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    tiny = ("--init-steps 40 --warmup-updates 2 --traj-len 20 --collect-every 2 --eval-every 10000 "
            "--eval-episodes 1 --final-episodes 1 --batch-size 4 --seq-len 8 --d-y 4 --d-z 3 "
            "--conv-channels 8 8 8 --fisher-batches 1")
    cfg = curriculum.Config(out=str(tmp_path / "cur"), state_env_steps=240, pixel_env_steps=240,
                            stage_args=tiny, pixel_args="--collect-every 3", threads=1,
                            progress=False, preset="cpu")
    summary = curriculum.main(cfg)
    state = load_checkpoint(tmp_path / "cur" / "state" / "checkpoint.pt")
    pixels = load_checkpoint(tmp_path / "cur" / "pixels" / "checkpoint.pt")
    assert pixels["config"]["init_from"].endswith("state/checkpoint.pt")
    assert pixels["config"]["method"] == "bu" and "curriculum" in pixels["model_trainer"]
    # by default the base's transition is kept (the latent space stays the state agent's)
    pixel_cfg = pixels["config"]
    assert tuple(pixel_cfg["freeze"]) == ("transition",) and pixel_cfg["initial_phase_means"]
    assert pixel_cfg["initial_phase_measurement"] and pixel_cfg["initial_phase_kl_z"]
    assert not state["config"]["initial_phase_measurement"]  # the pixel stage's only
    assert not state["config"]["initial_phase_kl_z"]
    assert (pixel_cfg["noise_ramp_updates"], pixel_cfg["lambda_rec_step"]) == (500, 0.01)
    assert (state["config"]["noise_ramp_updates"], state["config"]["lambda_rec_step"]) == (0, 0.1)
    # a quarter of the pixel stage's imagination starts drawn by reward, as the state preset's
    assert pixel_cfg["imagine_reward_share"] == state["config"]["imagine_reward_share"] == 0.25
    # the stop check's episodes: --stage-args (here 1) override the pixel stage's 20 as well
    assert pixel_cfg["final_episodes"] == state["config"]["final_episodes"] == 1
    values = curriculum.pixel_stage_values(curriculum.Config(), "base.pt", "n", {}, {})
    assert values["final_episodes"] == 20
    assert (state["config"]["collect_every"], pixel_cfg["collect_every"]) == (2, 3)  # --pixel-args
    # the pixel stage ends at its own confirmed balance, evaluated at its own pace
    assert (pixel_cfg["stop_return"], pixel_cfg["eval_every"]) == (800.0, 2000)
    assert state["config"]["eval_every"] == 10000  # --stage-args
    moved = [k for k, v in state["world_model"].items() if k.startswith("transition.")
             and not torch.equal(v, pixels["world_model"][k])]
    assert not moved and any(not torch.equal(v, pixels["world_model"][k])
                             for k, v in state["world_model"].items() if k.startswith("z_encoder."))
    # the pixel agent started from the state agent's actor (same latent space)
    assert summary["state_env_steps"] == 240 and summary["pixel_env_steps"] == 240
    assert {"pixel_return", "random_return", "state_base_return"} <= set(summary)
    alignment = summary["latent_alignment"]  # the pixel z against the state z (tiny: unaligned)
    assert alignment["linear_r2"] <= 1.0 and 0.0 <= alignment["angle_err"] <= 180.0
    assert summary["state_base_return"] == state["evals"][-1]["return_standard"]
    before = (tmp_path / "cur" / "state" / "summary.json").stat().st_mtime
    again = curriculum.main(cfg)  # finished stages are reused, not retrained
    assert again["pixel_return"] == summary["pixel_return"]
    assert (tmp_path / "cur" / "state" / "summary.json").stat().st_mtime == before


def test_curriculum_runs_the_cartpole_system_through_the_same_stages(tmp_path):
    """... and each stage with its own threads: the state stage's overlapped actor-critic takes
    a core from its updates, the pixel stage after it has the machine's again."""
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    tiny = ("--init-steps 20 --warmup-updates 2 --traj-len 10 --collect-every 2 --eval-every "
            "10000 --eval-episodes 1 --final-episodes 1 --batch-size 4 --seq-len 8 --d-y 4 "
            "--d-z 3 --conv-channels 8 8 8 --fisher-batches 1")
    cfg = curriculum.Config(out=str(tmp_path / "cp"), system="cartpole", state_env_steps=240,
                            pixel_env_steps=240, stage_args=tiny, progress=False, preset="cpu",
                            pixel_base_frame_updates=20)
    machine = torch.get_num_threads()
    summary = curriculum.main(cfg)
    assert summary["state"]["threads"] == max(1, machine - 1)  # its preset overlaps
    assert summary["pixels"]["threads"] == machine == torch.get_num_threads()
    state = json.loads((tmp_path / "cp" / "state" / "config.json").read_text())
    pixels = json.loads((tmp_path / "cp" / "pixels" / "config.json").read_text())
    assert (state["env"], pixels["env"]) == ("cartpole-state", "cartpole-pixels")
    assert state["action_repeat"] == pixels["action_repeat"] == 8  # the cart-pole presets'
    assert summary["system"] == "cartpole" and summary["minutes_cap_bound"] is False
    assert summary["state"]["stopped_by"] == "env_steps" == summary["pixels"]["stopped_by"]
    fitted = load_checkpoint(tmp_path / "cp" / "pixels" / "checkpoint.pt")["counters"]
    assert pixels["base_frame_updates"] == 20 and pixels["warmup_restarts"] == 0
    assert fitted["base_frames"]["frames"] == summary["state"]["env_steps"] // 8  # its replay
    alignment = summary["latent_alignment"]  # the pixel z against the cart-pole state z
    assert alignment["linear_r2"] <= 1.0 and 0.0 <= alignment["angle_err"] <= 180.0


def test_curriculum_pixel_budget_is_the_systems_unless_given(tmp_path, capsys):
    """The pendulum's pixel stage ends at 22k pixel env steps at the latest (the carried-over
    agent balances by then), the cart-pole's at the published tables' 100k."""
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    def budget(argv):
        cfg = curriculum.parse_config(curriculum.Config, argv)
        return curriculum.pixel_stage_values(cfg, "base.pt", "run", {}, {})["env_steps"]

    assert budget([]) == 22_000
    assert budget(["--system", "cartpole"]) == 100_000
    assert budget(["--system", "cartpole", "--pixel-env-steps", "5000"]) == 5000
    with pytest.raises(SystemExit):
        curriculum.cli(["--pixel-env-steps", "0", "--out", str(tmp_path / "cur")])
    assert "--pixel-env-steps must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "cur").exists()


def test_curriculum_pixel_warmup_is_its_own_unless_stage_or_pixel_args_name_it():
    """The pixel stage's warm-up: the curriculum's --pixel-warmup-updates (600, where REWO's
    initial phase ends with KL_z), not the pixel preset's 1,500; --stage-args, then
    --pixel-args, override it; the state stage keeps its preset's."""
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    def pixel_warmup(argv):
        cfg = curriculum.parse_config(curriculum.Config, argv)
        common = curriculum.stage_flags(cfg.stage_args, "--stage-args")
        pixel_only = curriculum.stage_flags(cfg.pixel_args, "--pixel-args")
        values = curriculum.pixel_stage_values(cfg, "base.pt", "run", common, pixel_only)
        assert values["env"] == "pendulum-pixels" and values["init_from"] == "base.pt"
        assert values["run_name"] == "run-pixels"
        return values["warmup_updates"]

    assert curriculum.Config().pixel_warmup_updates == 600
    from mbac_dssm.agents.presets import mbac_preset

    assert mbac_preset("pendulum-pixels", "cpu")["warmup_updates"] == 1500  # the preset's own
    assert pixel_warmup([]) == 600
    assert pixel_warmup(["--pixel-warmup-updates", "900"]) == 900
    assert pixel_warmup(["--stage-args", "--warmup-updates 7"]) == 7
    assert pixel_warmup(["--stage-args", "--warmup-updates 7",
                         "--pixel-args", "--warmup-updates 9"]) == 9


def test_curriculum_fits_the_cartpoles_frames_to_its_base_and_not_the_pendulums():
    """The cart-pole's pixel stage starts from frames rendered from its base's replay (1,000
    fit updates, no warm-up restarts, a tenth of the task parts' rate in the initial phase);
    the pendulum's keeps its restarts and rates, and the flag sets either."""
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    def values(argv):
        cfg = curriculum.parse_config(curriculum.Config, argv)
        return curriculum.pixel_stage_values(cfg, "base.pt", "run", {}, {})

    cartpole, pendulum = values(["--system", "cartpole"]), values([])
    assert (cartpole["base_frame_updates"], cartpole["warmup_restarts"],
            cartpole["new_lr_scale"]) == (1000, 0, 0.1)
    assert "base_frame_updates" not in pendulum and "new_lr_scale" not in pendulum
    assert pendulum["warmup_restarts"] == 2
    assert "base_frame_updates" not in values(["--system", "cartpole",
                                               "--pixel-base-frame-updates", "0"])
    assert values(["--pixel-base-frame-updates", "30"])["base_frame_updates"] == 30


@pytest.mark.parametrize("flag, value", [("--stage-args", "--seed 3"),
                                         ("--stage-args", "--env pendulum-pixels"),
                                         ("--pixel-args", "--minutes 5"),
                                         ("--pixel-args", "--run-name x"),
                                         ("--pixel-args", "--eval-every 500")])
def test_curriculum_refuses_stage_flags_it_sets_itself_before_any_stage_runs(tmp_path, capsys,
                                                                             flag, value):
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    out = tmp_path / "cur"
    with pytest.raises(SystemExit) as exit_:
        curriculum.cli(["--out", str(out), flag, value, "--no-progress"])
    assert exit_.value.code == 2
    named = "--" + value.split()[0].lstrip("-")
    assert f"{flag} may not name {named}" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("extra", [[], ["--pixel-warmup-restarts", "0",
                                         "--pixel-args", "--warmup-restarts 1"]])
def test_curriculum_refuses_warmup_restarts_without_kl_z_before_any_stage_runs(tmp_path, capsys,
                                                                             extra):
    """A restart compares the warm-up's KL_z with the base's: without KL_z in the warm-up every
    start would be redrawn, so the curriculum refuses the pair before the state stage runs."""
    from mbac_dssm.recipes import curriculum_mbac as curriculum

    out = tmp_path / "cur"
    with pytest.raises(SystemExit) as exit_:  # the stage's own default: 2 restarts
        curriculum.cli(["--out", str(out), "--no-initial-phase-kl-z", "--no-progress", *extra])
    assert exit_.value.code == 2
    assert "give --pixel-warmup-restarts 0 too" in capsys.readouterr().err
    assert not out.exists()


def test_imagination_starts_draw_the_reward_share_from_rewarded_steps_only():
    from mbac_dssm.agents.mbac import imagination_starts

    B, T = 4, 25  # z = the step's index; reward on 3 of the 100 steps, one of them twice as much
    reward = torch.zeros(B, T, 1)
    reward.view(-1)[[7, 40, 93]] = torch.tensor([1.0, 1.0, 2.0])
    batch = TensorDict(posterior=TensorDict(z=torch.arange(B * T).float()
                                            .view(B, T, 1), batch_size=[B, T]),
                       next=TensorDict(reward=reward, batch_size=[B, T]), batch_size=[B, T])
    torch.manual_seed(0)
    uniform = imagination_starts(batch, 40)["z"].squeeze(-1).long()
    torch.manual_seed(0)  # share 0 draws exactly what the uniform draw did
    assert torch.equal(imagination_starts(batch, 40, 0.0)["z"].squeeze(-1).long(), uniform)
    assert uniform.unique().numel() == 40  # without replacement
    assert torch.equal(imagination_starts(batch, 0)["z"].squeeze(-1).long(), torch.arange(100))

    torch.manual_seed(1)
    draws = torch.cat([imagination_starts(batch, 40, 0.5)["z"].squeeze(-1).long()
                       for _ in range(200)]).view(200, 40)
    rewarded, rest = draws[:, :20], draws[:, 20:]
    assert set(rewarded.unique().tolist()) == {7, 40, 93}
    share_93 = float((rewarded == 93).float().mean())  # weight 2 of 4
    assert 0.45 < share_93 < 0.55
    assert all(row.unique().numel() == 20 for row in rest)  # the uniform half: no repeats

    all_rewarded = imagination_starts(batch, 10, 1.0)["z"].squeeze(-1).long()
    assert set(all_rewarded.tolist()) <= {7, 40, 93} and all_rewarded.numel() == 10
    unrewarded = batch.clone()
    unrewarded["next", "reward"].zero_()  # nothing rewarded: uniform, without replacement
    assert imagination_starts(unrewarded, 40, 1.0)["z"].unique().numel() == 40


def test_an_evaluation_plays_its_episodes_at_once_as_each_env_would_alone(tmp_path):
    """The evaluation envs step together (one filter and actor call per step for all of them):
    each episode is the one its env, seeded as :meth:`MBACAgent._eval_batch` says, plays alone
    with the same policy."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.envs import WORKER_SEED_STRIDE
    from mbac_dssm.evaluation.rollouts import play_episodes

    cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                      out=str(tmp_path / "run"), device="cpu", mlp_precision="float32",
                      eval_episodes=3, progress=False)
    agent = MBACAgent(cfg)
    torch.manual_seed(0)
    for p in agent.agent.actor.parameters():  # an actor that swings: actions far from zero
        p.data.normal_(0.0, 0.5)
    together, = play_episodes(agent.eval_envs, agent.policy, episodes=3, max_steps=60)
    assert together["observation"].shape[:2] == (3, 60)
    for i in range(3):
        alone = acting_env(make_env("pendulum-state", action_repeat=cfg.action_repeat,
                                    max_steps=agent.eval_len,
                                    seed=cfg.seed + 1000 + i * WORKER_SEED_STRIDE),
                           agent.world_model)
        episode, = play_episodes(alone, agent.policy, episodes=1, max_steps=60)
        torch.testing.assert_close(together["observation"][i], episode["observation"],
                                   atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(together["action"][i], episode["action"], atol=1e-4,
                                   rtol=1e-4)
        alone.close()
    assert together["action"].abs().mean() > 0.1  # the episodes differ from a resting pole
    assert not torch.allclose(together["observation"][0], together["observation"][1])
    agent.close()


def test_an_evaluation_measures_the_models_mse30_on_held_out_episodes_and_leaves_the_run_alone(
        tmp_path):
    """Every evaluation row holds the world model's open-loop MSE-30 on the run's held-out
    episodes (random actions from the task's sequence-model start, drawn from the seed): the value
    ``open_loop_mse`` gives on those episodes made independently, the same episodes at every
    evaluation (the naive predictor's error repeats) while the model's moves with an update; and
    a run that measures it plays and learns exactly as one that does not."""
    from mbac_dssm.agents.mbac import MODEL_EPISODES_SEED, MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.agents.transfer import alignment_episodes
    from mbac_dssm.evaluation.metrics import open_loop_mse

    def run(name, episodes):
        torch.manual_seed(0)
        cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                          out=str(tmp_path / name), traj_len=20, seq_len=8, batch_size=4,
                          init_steps=40, eval_episodes=1, model_eval_episodes=episodes,
                          device="cpu", progress=False)
        agent = MBACAgent(cfg)
        agent.collect_warmup()
        rows = [agent.evaluate()]
        agent.update(train_agent=True)
        rows.append(agent.evaluate())
        expected = None
        if episodes:  # 33 decisions: the k_init context and the 30 predicted (traj_len is 20)
            held_out = alignment_episodes("pendulum-state", cfg.action_repeat, episodes=episodes,
                                          steps=33, seed=cfg.seed + MODEL_EPISODES_SEED,
                                          reset_mode="random")
            expected = open_loop_mse(agent.world_model, held_out, agent.obs_key)
        agent.update(train_agent=True)
        agent.close()
        return rows, expected, [p.detach().clone() for p in (*agent.world_model.parameters(),
                                                              *agent.agent.parameters())]

    plain, _, plain_weights = run("plain", 0)
    measured, expected, weights = run("measured", 2)
    assert "model_mse30" not in plain[0]
    assert measured[1]["model_mse30"] == pytest.approx(expected["mse30"], rel=1e-6)
    assert measured[1]["model_mse30_naive"] == pytest.approx(expected["mse30_naive"], rel=1e-6)
    assert measured[0]["model_mse30_naive"] == measured[1]["model_mse30_naive"] > 0
    assert measured[0]["model_mse30"] != measured[1]["model_mse30"]
    for a, b in zip(plain, measured):
        assert a["return_standard"] == b["return_standard"]
    for p, q in zip(plain_weights, weights):
        assert torch.equal(p, q)


def test_compare_plots_the_model_mse30_of_the_methods_whose_runs_all_measured_it():
    from mbac_dssm.recipes.compare_mbac import final_model_mse, model_mse_curves, mse_cell

    def run(rows):
        return {"evals": [{"env_steps": s, "return_standard": 0.0, **extra} for s, extra in rows]}

    results = {"new": [run([(10, {"model_mse30": 4.0}), (20, {"model_mse30": 2.0})]),
                       run([(20, {"model_mse30": 3.0}), (30, {"model_mse30": 1.0})])],
               "old": [run([(10, {}), (20, {})])]}
    assert model_mse_curves(results) == {"new": ([20], [[2.0], [3.0]])}
    assert mse_cell(final_model_mse([{"summary": {"model_mse30": 1.2345}}, {"summary": {}}])
                    ) == "1.23, -"


def test_a_log_panel_stops_below_one_diverged_point_and_keeps_the_others_on_the_axis(tmp_path):
    """One open-loop MSE of 10¹² among values near 0.05 would set a log axis alone; the axis
    stops at 100x the panel's 90th percentile instead, and a panel without such a point is left
    to matplotlib."""
    from mbac_dssm.evaluation.plots import log_panel_top, plot_seed_bands

    healthy = [[0.12, 0.06, 0.05, 0.04], [0.13, 0.07, 0.05, 0.03]]
    diverged = [[6e11, 0.1, 0.06, 0.04]]
    top = log_panel_top([healthy, diverged])
    assert top is not None and 0.13 * 100 >= top >= 0.05 * 100  # 100x the bulk, far below 6e11
    assert log_panel_top([healthy]) is None
    assert log_panel_top([[[float("nan"), 0.0]]]) is None
    xs = [10, 16, 24, 32]
    out = plot_seed_bands({"MSE-30": {"a": (xs, healthy), "b": (xs, diverged)}},
                          tmp_path / "bands.png", x_label="env steps", log_panels=["MSE-30"])
    assert out.stat().st_size > 0


def test_stop_return_ends_the_run_only_on_an_evaluation_of_final_episodes_that_reaches_it(
        tmp_path):
    """A periodic evaluation above --stop-return is not enough: the run stops only where the
    last row has --final-episodes episodes and reaches it; without --stop-return only the
    budget ends it."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                      out=str(tmp_path / "run"), traj_len=20, seq_len=16, init_steps=40,
                      device="cpu", env_steps=400, stop_return=500.0, eval_episodes=3,
                      final_episodes=10, progress=False)
    agent = MBACAgent(cfg)

    def row(ret, episodes):
        return {"env_steps": agent.env_steps, "return_standard": ret, "episodes": episodes}

    assert agent.stop_reason() is None  # no evaluation yet
    agent.evals = [row(900.0, 3)]
    assert agent.stop_reason() is None  # three episodes: the check has not run
    agent.evals.append(row(450.0, 10))
    assert agent.stop_reason() is None  # the check fell short
    agent.evals.append(row(520.0, 10))
    assert agent.stop_reason() == "stop_return"
    agent.cfg = dataclasses.replace(cfg, stop_return=0.0)
    assert agent.stop_reason() is None
    agent.collect_warmup()
    agent.cfg = dataclasses.replace(cfg, env_steps=agent.env_steps)
    assert agent.stop_reason() == "env_steps"
    agent.close()


def test_a_binding_minutes_cap_is_said_in_the_summary_and_a_budget_run_says_it_was_not(tmp_path):
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.recipes import train_mbac as mbac

    tiny = dict(env="pendulum-state", preset="cpu", init_steps=40, warmup_updates=2,
                traj_len=20, collect_every=2, eval_every=10_000, eval_episodes=1,
                final_episodes=1, batch_size=4, seq_len=8, d_y=4, d_z=3, fisher_batches=1,
                threads=1, progress=False)
    capped = mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "capped"),
                                   env_steps=100_000, minutes=1e-4, **tiny))
    assert capped["stopped_by"] == "minutes" and capped["minutes_cap_bound"] is True
    assert capped["env_steps"] < 100_000
    logged = (tmp_path / "capped" / "logs" / "scalars" / "train" / "minutes_cap_bound.csv")
    assert logged.read_text().strip().endswith("1.0")
    budget = mbac.main(with_preset(mbac.Config, mbac_defaults, out=str(tmp_path / "budget"),
                                   env_steps=240, **tiny))
    assert budget["stopped_by"] == "env_steps" and budget["minutes_cap_bound"] is False
    assert budget["env_steps"] == 240


def test_the_overlapped_actor_critic_step_is_the_serial_step_from_the_same_generator(tmp_path):
    """With --overlap-actor-critic the worker's step reads what the serial step reads (the
    update's batch, its posterior starts, the transition and reward after the world-model step)
    and gives the same actor and critic, drawing from its own generator: here the serial step's
    global generator is set to the worker's seed to compare them."""
    from mbac_dssm.agents.actor_critic_worker import WORKER_SEED_OFFSET
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the worker's count: the same reductions in both

    def run(name, overlap):
        torch.manual_seed(0)
        cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                          out=str(tmp_path / name), traj_len=20, seq_len=8, batch_size=4,
                          init_steps=40, device="cpu", progress=False, imagine_starts=16,
                          overlap_actor_critic=overlap)
        agent = MBACAgent(cfg)
        agent.collect_warmup()
        if overlap:
            agent.update(train_agent=True)
            state = agent.state_dict()  # drains the worker and takes its state back
            assert state["actor_critic_worker_rng"] is not None
        else:
            batch = agent.loader.sample()
            agent.model_trainer.step(batch)
            starts = agent.imagination_starts(batch)
            torch.manual_seed(cfg.seed + WORKER_SEED_OFFSET)
            agent.ac_trainer.step(starts)
        params = [p.detach().clone() for p in (*agent.agent.actor.parameters(),
                                                *agent.agent.critic.parameters(),
                                                *agent.world_model.parameters())]
        agent.close()
        return params

    try:
        serial, overlapped = run("serial", False), run("overlap", True)
    finally:
        torch.set_num_threads(threads)
    assert len(serial) == len(overlapped)
    for p, q in zip(serial, overlapped):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_taking_the_worker_state_back_leaves_the_world_model_and_reward_model_as_they_are(
        tmp_path):
    """The worker's copy of the world model is stale but for the transition it reads: a
    checkpoint that takes the actor-critic back must not write that copy over the encoder,
    decoder or reward model the main process trains."""
    from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
    from mbac_dssm.agents.presets import mbac_defaults, with_preset

    cfg = with_preset(MBACConfig, mbac_defaults, env="pendulum-state", preset="cpu",
                      out=str(tmp_path / "run"), traj_len=20, seq_len=8, batch_size=4,
                      init_steps=40, device="cpu", progress=False, imagine_starts=16,
                      overlap_actor_critic=True)
    agent = MBACAgent(cfg)
    agent.collect_warmup()
    for _ in range(3):  # the worker starts at the first: the next two move the encoder on
        agent.update(train_agent=True)
    before = {k: v.clone() for k, v in agent.world_model.state_dict().items()}
    reward = {k: v.clone() for k, v in agent.agent.reward_model.state_dict().items()}
    critic = [p.clone() for p in agent.agent.critic.parameters()]
    state = agent.state_dict()
    agent.close()
    for k, v in agent.world_model.state_dict().items():
        assert torch.equal(v, before[k]), k
        assert torch.equal(state["world_model"][k], before[k]), k
    for k, v in agent.agent.reward_model.state_dict().items():
        assert torch.equal(v, reward[k]), k
    # while the worker's critic did come back (three steps on from the main process's copy)
    assert any(not torch.equal(p, q) for p, q in zip(agent.agent.critic.parameters(), critic))
    assert not any(k.startswith("imagined_env.") for k in state["ac_trainer"]["loss"])


def test_warmup_restarts_keep_the_start_whose_latent_least_surprises_the_bases_transition(
        tmp_path):
    """--warmup-restarts: each start draws the task's own parts anew from the same state, the one
    with the lowest KL_z is kept, and a first start under the base's KL_z is the run without
    restarts, bit for bit."""
    from mbac_dssm.agents.mbac import MBACAgent, base_kl_z
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import train_mbac as mbac

    tiny = dict(init_steps=40, traj_len=20, collect_every=2, eval_every=10_000, eval_episodes=1,
                final_episodes=1, checkpoint_every=100, batch_size=4, seq_len=8, d_y=4, d_z=3,
                conv_channels=(8, 8, 8), threads=1, progress=False, log_every=1)
    mbac.main(with_preset(mbac.Config, mbac_defaults, env="pendulum-state", warmup_updates=2,
                          env_steps=240, out=str(tmp_path / "base"), **tiny))
    base = str(tmp_path / "base" / "checkpoint.pt")
    assert base_kl_z(base) > 0 and base_kl_z(None) is None

    def warmed(name, restarts, reference=None):
        cfg = with_preset(mbac.Config, mbac_defaults, env="pendulum-pixels", method="bu",
                          init_from=base, freeze=("transition",), warmup_updates=4,
                          warmup_restarts=restarts, out=str(tmp_path / name), **tiny)
        torch.manual_seed(0)  # as the recipe seeds a run
        agent = MBACAgent(cfg)
        if reference is not None:
            agent.base_kl_z = reference
        agent.collect_warmup()
        agent.warm_up(on_update=lambda logs: agent.history.append(
            {"update": agent.updates, "kl_z": logs["kl_z"]}))
        state = {k: v.clone() for k, v in agent.world_model.state_dict().items()}
        starts = list(agent.counters.get("warmup_kl_z", []))
        agent.warm_up()  # as a resumed run calls it again: the choice stands
        assert agent.counters.get("warmup_kl_z", []) == starts
        assert all(torch.equal(v, agent.world_model.state_dict()[k]) for k, v in state.items())
        left = sorted(p.name for p in agent.out.glob("warmup-start*.pt"))
        agent.close()
        return state, starts, left

    plain, none, _ = warmed("plain", 0)
    assert none == []
    passed, starts, left = warmed("passed", 2, reference=float("inf"))
    assert len(starts) == 1 and left == []
    assert all(torch.equal(plain[k], passed[k]) for k in plain)  # nothing changed
    chosen, starts, left = warmed("all", 2, reference=-1.0)  # no start passes: all three run
    assert len(starts) == 3 and len(set(starts)) == 3 and left == []
    same = all(torch.equal(plain[k], chosen[k]) for k in plain)
    assert same == (min(range(3), key=starts.__getitem__) == 0)
    assert all(torch.equal(plain[k], chosen[k]) for k in plain if k.startswith("transition"))
    with pytest.raises(ConfigError, match="--warmup-restarts"):
        with_preset(mbac.Config, mbac_defaults, env="pendulum-pixels", warmup_restarts=1,
                    out=str(tmp_path / "x"), **tiny).validate()
    with pytest.raises(ConfigError, match="without --initial-phase-kl-z"):
        with_preset(mbac.Config, mbac_defaults, env="pendulum-pixels", method="bu",
                    init_from=base, warmup_restarts=1, initial_phase_kl_z=False,
                    out=str(tmp_path / "x"), **tiny).validate()
    with_preset(mbac.Config, mbac_defaults, env="pendulum-pixels", method="bu", init_from=base,
                warmup_restarts=1, initial_phase_kl_z=True, out=str(tmp_path / "x"),
                **tiny).validate()
