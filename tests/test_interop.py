"""Our parts driven by TorchRL's own classes: WorldModelEnv, DreamerActorLoss, ClipPPOLoss + GAE,
exploration types, recurrent-state primers; and the fast imagination path against env.rollout."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.model_based import WorldModelEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator, WorldModel
from torchrl.modules.utils import get_primers_from_module
from torchrl.objectives import ClipPPOLoss, DreamerActorLoss, DreamerValueLoss
from torchrl.objectives.value import GAE

from mbac_dssm.agents.imagined_env import LatentImaginationEnv, torchrl_world_model_env
from mbac_dssm.agents.online_filter import OnlineFilter, acting_env, acting_policy
from mbac_dssm.envs import make_env
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.modules.agent import make_actor, make_critic, make_reward_module
from mbac_dssm.objectives.actor_critic import ImaginedActorCriticLoss

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def world_model(d_z=4):
    return MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_z=d_z))


class ReachHalf(nn.Module):
    """A toy reward ``r(z, u) = -(u - 0.5)²``: a policy learns it iff its actions move to 0.5."""

    def forward(self, z, u):
        return -(u - 0.5).pow(2).sum(-1, keepdim=True)


def toy_env(latent_key="z"):
    reward = TensorDictModule(ReachHalf(), in_keys=[latent_key, "action"], out_keys=["reward"])
    return LatentImaginationEnv(world_model(), reward, latent_key=latent_key)


def mean_reward(env, actor, start, horizon):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(horizon, actor, auto_reset=False, tensordict=env.reset(start.clone()))
    return td["next", "reward"].mean().item()


# -- TorchRL's WorldModelEnv over our transition and reward ---------------------------------------
@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_torchrl_world_model_env_gives_the_same_nonzero_rewards_as_ours(mode):
    wm, reward = world_model(), make_reward_module(4, 1)
    ours = LatentImaginationEnv(wm, reward)
    theirs = torchrl_world_model_env(wm, reward, [6])
    assert type(theirs) is WorldModelEnv and isinstance(theirs._world_model, WorldModel)
    actor = make_actor(4, ours.action_spec)
    start = TensorDict(z=torch.randn(6, 4), batch_size=[6])
    with set_exploration_type(mode):
        torch.manual_seed(1)
        a = ours.rollout(5, actor, auto_reset=False, tensordict=ours.reset(start.clone()))
        torch.manual_seed(1)
        b = theirs.rollout(5, actor, auto_reset=False, tensordict=theirs.reset(start.clone()))
    assert (a["next", "reward"].abs() > 1e-4).all()
    torch.testing.assert_close(b["next", "reward"], a["next", "reward"])
    torch.testing.assert_close(b["next", "z"], a["next", "z"])
    # the reward of a step is r(z_t, u_t), not r(z_{t+1}, u_t)
    torch.testing.assert_close(a["next", "reward"], reward.module(a["z"], a["action"]))


# -- TorchRL-native losses train a policy inside our imagined env ----------------------------------
def test_dreamer_actor_loss_trains_a_policy_in_our_imagined_env():
    env = toy_env(latent_key="state")  # Dreamer's name for the latent: no extra key needed
    actor = make_actor(4, env.action_spec, latent_key="state")
    critic = make_critic(4, (64, 64), latent_key="state")
    actor_loss = DreamerActorLoss(actor, critic, env, imagination_horizon=5)
    actor_loss.set_keys(belief="state")
    actor_loss.make_value_estimator(gamma=0.9, lmbda=0.95)
    value_loss = DreamerValueLoss(critic, discount_loss=True, gamma=0.9)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
    start = TensorDict(state=torch.randn(32, 4), batch_size=[32])
    before = mean_reward(env, actor, start, 5)
    for _ in range(30):
        out, imagined = actor_loss(start)
        actor_opt.zero_grad()
        out["loss_actor"].backward()
        actor_opt.step()
        value, _ = value_loss(imagined)
        critic_opt.zero_grad()
        value["loss_value"].backward()
        critic_opt.step()
    after = mean_reward(env, actor, start, 5)
    assert torch.isfinite(out["loss_actor"])
    assert after > before + 0.15, (before, after)


def test_clip_ppo_with_gae_trains_a_policy_in_our_imagined_env():
    env = toy_env()
    actor, critic = make_actor(4, env.action_spec), make_critic(4, (64, 64))
    advantage = GAE(gamma=0.9, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic, entropy_coeff=0.0)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    start = TensorDict(z=torch.randn(64, 4), batch_size=[64])
    before = mean_reward(env, actor, start, 8)
    for _ in range(8):
        with torch.no_grad():
            data = env.rollout(8, actor, auto_reset=False, tensordict=env.reset(start.clone()))
            advantage(data)
        for _ in range(4):
            out = loss(data)
            opt.zero_grad()
            (out["loss_objective"] + out["loss_critic"]).backward()
            opt.step()
    after = mean_reward(env, actor, start, 8)
    assert torch.isfinite(out["loss_objective"])
    assert after > before + 0.1, (before, after)


# -- the imagined env: exploration type, any batch at reset, its latent key -----------------------
def test_imagined_env_takes_the_transition_mean_under_deterministic_and_draws_under_random():
    wm = world_model()
    env = LatentImaginationEnv(wm, make_reward_module(4, 1))
    start = TensorDict(z=torch.randn(5, 4), batch_size=[5])
    action = TensorDict(action=torch.rand(5, 1) * 2 - 1, batch_size=[5])

    def next_z(mode):
        with set_exploration_type(mode):
            return env.step(env.reset(start.clone()).update(action))["next", "z"]

    mean = wm.transition(start["z"], action["action"])[0]
    torch.testing.assert_close(next_z(ExplorationType.DETERMINISTIC), mean)
    draw_a, draw_b = next_z(ExplorationType.RANDOM), next_z(ExplorationType.RANDOM)
    assert not torch.allclose(draw_a, mean) and not torch.allclose(draw_a, draw_b)
    never = LatentImaginationEnv(wm, make_reward_module(4, 1),
                                 default_interaction_type=ExplorationType.DETERMINISTIC)
    torch.testing.assert_close(never.step(never.reset(start.clone()).update(action))["next", "z"],
                               mean)  # no exploration type set: the default applies


def test_imagined_env_built_for_three_starts_resets_and_rolls_out_seven():
    env = LatentImaginationEnv(world_model(), make_reward_module(4, 1), batch_size=[3])
    actor = make_actor(4, env.action_spec)
    start = env.reset(TensorDict(z=torch.randn(7, 4), batch_size=[7]))
    td = env.rollout(4, actor, auto_reset=False, tensordict=start)
    assert td.batch_size == (7, 4) and td["next", "reward"].shape == (7, 4, 1)
    assert env.batch_size == (7,) and env.action_spec.shape == (7, 1)
    assert env.reset()["z"].shape == (7, 4)  # the prior, at the new batch size


def test_imagined_env_and_actor_critic_loss_honour_every_key():
    """Renaming every key (latent, reward, value, log-prob, input) changes no number."""
    wm, reward = world_model(), make_reward_module(4, 1)
    env = LatentImaginationEnv(wm, reward)
    actor, critic = make_actor(4, env.action_spec), make_critic(4)
    renamed_reward = TensorDictModule(reward.module, in_keys=["s", "action"], out_keys=["r"])
    renamed_env = LatentImaginationEnv(wm, renamed_reward, latent_key="s")
    renamed_actor = make_actor(4, env.action_spec, latent_key="s", log_prob_key="lp")
    renamed_actor.load_state_dict(actor.state_dict())
    renamed_critic = ValueOperator(critic.module, in_keys=["s"], out_keys=["v"])
    assert renamed_env.reward_key == "r" and "s" in renamed_env.observation_spec.keys()
    kw = dict(horizon=4, gamma=0.9, lmbda=0.8, entropy_coef=0.1)
    loss = ImaginedActorCriticLoss(actor, critic, env, **kw)
    renamed = ImaginedActorCriticLoss(renamed_actor, renamed_critic, renamed_env, **kw)
    renamed.set_keys(state=("posterior", "z"), latent="s", reward="r", value="v", log_prob="lp")
    z = torch.randn(6, 4)
    torch.manual_seed(2)
    expected = loss(TensorDict(z=z, batch_size=[6]))
    torch.manual_seed(2)
    out = renamed(TensorDict({("posterior", "z"): z}, batch_size=[6]))
    for key in expected.keys():
        torch.testing.assert_close(out[key], expected[key], equal_nan=True)
    renamed.set_keys(action_scale="loc")  # the reported scale follows its key too
    torch.manual_seed(3)
    scale = renamed(TensorDict({("posterior", "z"): z}, batch_size=[6]))["action_scale"]
    torch.manual_seed(3)
    traj = renamed.imagine(TensorDict({("posterior", "z"): z}, batch_size=[6]))
    torch.testing.assert_close(scale, traj["loc"].mean())


# -- the online filter's primer --------------------------------------------------------------------
def test_online_filter_primer_builds_the_acting_env_without_acting_env():
    wm = world_model()
    env = TransformedEnv(make_env("pendulum-state", seed=0, max_steps=10), InitTracker())
    policy = acting_policy(wm, make_actor(4, env.action_spec), "observation")
    env.append_transform(get_primers_from_module(policy))  # finds OnlineFilter's primer
    primer = OnlineFilter(wm).make_tensordict_primer()
    assert set(primer.primers.keys()) == set(env.transform[-1].primers.keys())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(10, policy=policy)
        reference = acting_env(make_env("pendulum-state", seed=0, max_steps=10), wm).rollout(
            10, policy=policy)
    torch.testing.assert_close(td["z"], reference["z"])
    offline = wm.filter(td["observation"][None], td["action"][None], sample_latents=False)
    k = wm.config.k_init
    torch.testing.assert_close(td["z"][k - 1:], offline.z_loc[0, k - 1:], atol=1e-5, rtol=1e-5)
    assert td["next", "filter_t"][-1].item() == 10


# -- the fast imagination path ---------------------------------------------------------------------
def thesis_sized_loss(fast, **kwargs):
    torch.manual_seed(0)
    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(3,), d_z=6))
    env = LatentImaginationEnv(wm, make_reward_module(6, 1))
    actor, critic = make_actor(6, env.action_spec), make_critic(6)
    return ImaginedActorCriticLoss(actor, critic, env, horizon=15, entropy_coef=1e-3,
                                   fast_imagination=fast, **kwargs)


def test_imagined_latents_stay_in_the_starts_widened_box_on_both_paths_with_a_support_margin():
    """A transition that diverges (its output layer scaled up) carries unbounded imagination
    to huge latents; with ``support_margin`` both rollout paths clamp every latent into the
    starts' box widened by the margin's share of its span, identically, and the env's box is
    cleared afterwards."""
    start = TensorDict(z=torch.randn(2, 16, 6), batch_size=[2, 16])
    flat = start["z"].reshape(-1, 6)
    span = flat.max(0).values - flat.min(0).values
    low, high = flat.min(0).values - 0.5 * span, flat.max(0).values + 0.5 * span
    trajs = {}
    for name, fast, margin in (("free", True, 0.0), ("slow", False, 0.5), ("fast", True, 0.5)):
        loss = thesis_sized_loss(fast, support_margin=margin)
        with torch.no_grad():
            for p in loss.imagined_env.world_model.parameters():
                p.mul_(3.0)  # a transition far steeper than its data's
        torch.manual_seed(4)
        trajs[name] = loss.imagine(start)
        assert loss.imagined_env.support is None
        out = loss(start)
        assert torch.isfinite(out["loss_value"]) or name == "free"
    assert trajs["free"]["next", "z"].abs().max() > 10 * high.abs().max()
    for name in ("slow", "fast"):
        z = trajs[name]["next", "z"]
        assert (z >= low - 1e-6).all() and (z <= high + 1e-6).all()
        assert ((z - low).abs() < 1e-6).any() or ((z - high).abs() < 1e-6).any()  # it binds
    torch.testing.assert_close(trajs["fast"]["next", "z"], trajs["slow"]["next", "z"],
                               atol=1e-5, rtol=1e-5)


def test_fast_imagination_gives_the_rollout_paths_trajectory_losses_and_gradients():
    slow, fast = thesis_sized_loss(False), thesis_sized_loss(True)
    start = TensorDict(z=torch.randn(2, 16, 6), batch_size=[2, 16])
    results = []
    for loss in (slow, fast):
        torch.manual_seed(4)
        traj = loss.imagine(start)
        torch.manual_seed(4)
        out = loss(start)
        (out["loss_actor"] + out["loss_value"]).backward()
        grads = [p.grad for p in [*loss.actor_network.parameters(),
                                  *loss.value_network_params.values(True, True)]]
        results.append((traj, out, grads))
    (traj_a, out_a, grads_a), (traj_b, out_b, grads_b) = results
    assert set(traj_a.keys(True, True)) == set(traj_b.keys(True, True))
    assert traj_a.batch_size == traj_b.batch_size == (32, 15)
    for key in traj_a.keys(True, True):
        torch.testing.assert_close(traj_b[key], traj_a[key], atol=1e-6, rtol=1e-6)
    for key in out_a.keys():
        torch.testing.assert_close(out_b[key], out_a[key], atol=1e-6, rtol=1e-6, equal_nan=True)
    assert all(g is not None for g in grads_a + grads_b)
    for g_a, g_b in zip(grads_a, grads_b):
        torch.testing.assert_close(g_b, g_a, atol=1e-5, rtol=1e-5)


def test_fast_rollout_falls_back_to_rollout_for_a_policy_it_cannot_read_as_tensors():
    class Custom(TensorDictModule):  # its own forward: not a plain link
        def forward(self, td, *args, **kwargs):
            return super().forward(td, *args, **kwargs)

    env = LatentImaginationEnv(world_model(), make_reward_module(4, 1))
    actor = make_actor(4, env.action_spec)
    noisy = TensorDictSequential(actor, Custom(nn.Identity(), in_keys=["action"],
                                               out_keys=["action"]))
    start = TensorDict(z=torch.randn(3, 4), batch_size=[3])
    torch.manual_seed(5)
    fast = env.fast_rollout(4, noisy, start)
    torch.manual_seed(5)
    slow = env.rollout(4, noisy, auto_reset=False, tensordict=env.reset(start))
    torch.testing.assert_close(fast["next", "reward"], slow["next", "reward"])
