"""The five tasks: TorchRL specs, hidden velocities, seeds, variants, pixels, errors."""
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import mbac_dssm
from mbac_dssm.envs import ENV_NAMES, GYM_IDS, get_task, make_env
from mbac_dssm.envs.gym_env import PartialObservationDMCGymEnv
from mbac_dssm.envs.policies import UniformRandomPolicy


@pytest.mark.parametrize("name", ENV_NAMES)
def test_env_passes_torchrl_spec_check_with_float32_obs_action_reward(name):
    env = make_env(name, seed=0)
    check_env_specs(env, seed=0)
    td = env.rollout(5, policy=UniformRandomPolicy(env.action_spec, seed=0))
    key = "pixels" if get_task(name).pixels else "observation"
    assert td[key].dtype == (torch.uint8 if key == "pixels" else torch.float32)
    assert td["action"].dtype == td["next", "reward"].dtype == torch.float32
    assert set(td.keys()) >= {key, "physics_state", "action"}
    assert ("observation" in td.keys()) != ("pixels" in td.keys())
    env.close()


@pytest.mark.parametrize("name", ["pendulum-pixels", "cartpole-pixels"])
def test_pixels_are_uint8_chw_at_both_sizes(name):
    for size in (32, 64):
        env = make_env(name, image_size=size, seed=0)
        td = env.reset()
        assert td["pixels"].shape == (3, size, size) and td["pixels"].dtype == torch.uint8
        assert set(td.keys()) == {"pixels", "physics_state", "done", "terminated", "truncated"}
        env.close()


@pytest.mark.parametrize("name", ENV_NAMES)
def test_observation_holds_no_velocity(name):
    """Two states that differ only in their velocities look exactly the same."""
    env = make_env(name, seed=0)
    env.reset()
    sim = env.sim
    looks = []
    for qvel in (0.0, 3.0):
        sim.physics.data.qpos[:] = 0.7
        sim.physics.data.qvel[:] = qvel
        sim.physics.forward()
        looks.append(env._observe())
    key = "pixels" if sim.spec.pixels else "observation"
    assert torch.equal(looks[0][key], looks[1][key])
    assert not torch.equal(looks[0]["physics_state"], looks[1]["physics_state"])
    env.close()


@pytest.mark.parametrize("name", ENV_NAMES)
def test_physics_state_holds_positions_and_velocities(name):
    env = make_env(name, seed=0, max_steps=3)
    td = env.rollout(3, policy=UniformRandomPolicy(env.action_spec, seed=0))
    n = len(get_task(name).physics_names)
    assert td["physics_state"].shape == (3, n) and td["next", "physics_state"].shape == (3, n)
    qpos, qvel = env.sim.physics.data.qpos, env.sim.physics.data.qvel
    np.testing.assert_allclose(td["next", "physics_state"][-1, n // 2:].numpy(), qvel, rtol=1e-5)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    env.close()


@pytest.mark.parametrize("name", ["pendulum-state", "pendulum-pixels", "cartpole-state",
                                  "cartpole-pixels"])
def test_same_seed_gives_same_rollout_and_other_seed_another(name):
    def rollout(seed):
        env = make_env(name, seed=seed, reset_mode=get_task(name).data_reset_mode)
        td = env.rollout(20, policy=UniformRandomPolicy(env.action_spec, seed=seed))
        env.close()
        return td

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert torch.equal(a["physics_state"], b["physics_state"])
    assert (a == b).all()
    assert not torch.equal(a["physics_state"], c["physics_state"])


def _angle_change_due_to_torque(name, steps=8):
    env = make_env(name, seed=0)
    changes = []
    for torque in (0.0, 1.0):
        env.reset()
        env.sim.physics.data.qpos[:] = 0.5
        env.sim.physics.data.qvel[:] = 0.0
        for _ in range(steps):
            env.sim.step(np.array([torque]))
        changes.append(env.sim.physics.data.qpos[0] - 0.5)
    env.close()
    return changes[1] - changes[0]


def test_heavy_pendulum_responds_differently_to_the_same_torque():
    light = _angle_change_due_to_torque("pendulum-pixels")
    heavy = _angle_change_due_to_torque("pendulum-pixels-heavy")
    assert light > 0.02
    # twice the mass and inertia: the same torque moves it about half as much
    assert 0.35 < heavy / light < 0.65


def test_reference_controller_swings_both_poles_up_and_a_pump_alone_never_holds():
    """The true-state reference (evaluation.reference) earns most of an episode from DMC's start
    on the light and the heavy pole, the heavy one later; a pump that never stops nor catches
    (a = sign ω throughout) spins the pole through the top: little reward."""
    from mbac_dssm.evaluation.reference import (SwingUpController, pendulum_energy, play,
                                                swing_up_time, top_entries)

    assert pendulum_energy(torch.tensor([[0.0, 0.0], [np.pi, 0.0]])).tolist() == [1.0, -1.0]
    at_rest = SwingUpController()(TensorDict(physics_state=torch.tensor([[np.pi, 0.0]]),
                                             batch_size=[1]))["action"]
    assert at_rest.tolist() == [[1.0]]  # pushes from the bottom at rest
    near_top = SwingUpController(kp=10.0, kd=2.0)(
        TensorDict(physics_state=torch.tensor([[0.05, -0.1]]), batch_size=[1]))["action"]
    assert float(near_top) == pytest.approx(-10.0 * 0.05 + 2.0 * 0.1, abs=1e-6)  # the PD law
    times = {}
    for mass in (1.0, 2.0):
        returns, times[mass] = play(make_env("pendulum-state", mass_scale=mass, seed=0),
                                    SwingUpController(), episodes=2)
        assert min(returns) > 550, (mass, returns)
        pump, _ = play(make_env("pendulum-state", mass_scale=mass, seed=0),
                       SwingUpController(catch_deg=1.0, energy_target=float("inf")), episodes=1)
        assert pump[0] < 100, (mass, pump)
    assert sum(times[2.0]) > sum(times[1.0])  # the weaker motor (per inertia) pumps longer
    with pytest.raises(ValueError, match="catch_deg"):
        SwingUpController(catch_deg=0.0)
    # a pass that falls (decision 1), a catch from decision 4 on: up for good from 4, two entries
    theta = torch.tensor([3.0, 0.05, 1.0, 2.0, -0.1, 0.02, 0.0])
    episode = torch.stack([theta, torch.zeros_like(theta)], dim=-1)
    assert (swing_up_time(episode), top_entries(episode)) == (4, 2)
    assert (swing_up_time(episode[:3]), top_entries(episode[4:])) == (3, 1)


def test_upright_lqr_holds_the_cartpole_that_falls_without_it():
    """LQR on DMC's cart-pole linearised at rest upright over one decision (action repeat 8): the
    open loop has an unstable mode, the closed loop none; the gain holds the pole from DMC's
    balance start for a whole episode; no action lets it fall; the law is a = clip(−K s)."""
    from mbac_dssm.evaluation.reference import UprightLQR, linearize_upright, upright_lqr_gain

    A, B = linearize_upright("cartpole-state", action_repeat=8)
    K = upright_lqr_gain("cartpole-state", action_repeat=8)
    assert A.shape == (4, 4) and B.shape == (4, 1) and K.shape == (1, 4)
    assert np.abs(np.linalg.eigvals(A)).max() > 1.2  # falls by ~1.4x a decision
    assert np.abs(np.linalg.eigvals(A - B @ K.numpy())).max() < 0.95
    assert B[2, 0] > 0 > B[3, 0]  # pushing the cart right tips the pole back
    returns = {}
    for name, gain in (("lqr", K), ("none", torch.zeros_like(K))):
        env = make_env("cartpole-state", action_repeat=8, seed=0, reset_mode="upright")
        played = env.rollout(env.max_steps, policy=UprightLQR(gain, [1]),
                             break_when_any_done=False)
        returns[name] = float(played["next", "reward"].sum())
        env.close()
    assert returns["lqr"] > 990 and returns["none"] < 800, returns
    state = torch.tensor([[0.1, 2 * np.pi + 0.05, 0.0, -0.2]])  # the angle wraps to 0.05
    expected = (-(torch.tensor([[0.1, 0.05, 0.0, -0.2]]) @ K.T)).clamp(-1, 1)
    assert torch.allclose(UprightLQR(K, [1]).act(state), expected, atol=1e-5)


def test_heavy_pendulum_has_a_different_background():
    frames = {n: make_env(n, seed=0).reset()["pixels"].float() for n in
              ("pendulum-pixels", "pendulum-pixels-heavy")}
    floor = {n: f[:, -6:, :].mean(dim=(1, 2)) for n, f in frames.items()}  # bottom rows: floor
    assert (floor["pendulum-pixels"] - floor["pendulum-pixels-heavy"]).abs().max() > 20
    assert floor["pendulum-pixels"][2] > floor["pendulum-pixels"][1]  # blue checker
    assert floor["pendulum-pixels-heavy"][1] > floor["pendulum-pixels-heavy"][2]  # green


def test_pixels_change_with_the_angle_and_only_with_it():
    env = make_env("pendulum-pixels", seed=0)
    env.reset()

    def frame(theta):
        env.sim.physics.data.qpos[0] = theta
        env.sim.physics.forward()
        return env.sim.pixels().astype(np.int32)

    a, b, c = frame(0.0), frame(1.0), frame(0.0)
    assert np.array_equal(a, c)
    assert (np.abs(a - b).sum(axis=0) > 60).sum() >= 15  # the pole moved across many pixels
    env.close()


def test_a_pixel_env_dropped_without_close_leaves_the_others_frames_intact():
    import gc

    def pole_moves(env):
        env.reset()
        frames = []
        for theta in (0.0, 1.0):
            env.sim.physics.data.qpos[0] = theta
            env.sim.physics.forward()
            frames.append(env.sim.pixels().astype(np.int32))
        return (np.abs(frames[0] - frames[1]).sum(axis=0) > 60).sum() >= 15

    first, second = make_env("pendulum-pixels", seed=0), make_env("pendulum-pixels", seed=1)
    assert pole_moves(first) and pole_moves(second)
    del first  # no close(): the garbage collector frees its renderer
    gc.collect()
    assert pole_moves(second)  # was a constant frame: the first's GL objects freed on its context
    second.close()


def test_cartpole_reset_modes_start_upright_or_hanging():
    up = make_env("cartpole-state", seed=0, reset_mode="upright").reset()["observation"]
    down = make_env("cartpole-state", seed=0).reset()["observation"]
    assert up[2] > 0.99 and down[2] < -0.99  # cos(phi)


def _pose_cartpole(env, cart_pos, phi):
    env.sim.physics.data.qpos[:] = (cart_pos, phi)
    env.sim.physics.forward()
    return env.sim.pixels().astype(np.int32)


def _pixels_of(env, geom, cart_pos, phi):
    """How many pixels of the frame at (cart_pos, phi) show ``geom``: those that change when it
    is hidden (alpha 0)."""
    model = env.sim.physics.model
    frame = _pose_cartpole(env, cart_pos, phi)
    alpha = model.geom_rgba[model.geom(geom).id, 3]
    model.geom_rgba[model.geom(geom).id, 3] = 0.0
    hidden = env.sim.pixels().astype(np.int32)
    model.geom_rgba[model.geom(geom).id, 3] = alpha
    return int((np.abs(frame - hidden).sum(axis=0) > 60).sum())


def test_cartpole_pixels_change_with_the_cart_position_and_with_the_pole_angle():
    env = make_env("cartpole-pixels", seed=0)
    env.reset()
    a, c = _pose_cartpole(env, 0.0, 0.5), _pose_cartpole(env, 0.0, 0.5)
    moved_cart, turned_pole = _pose_cartpole(env, 1.0, 0.5), _pose_cartpole(env, 0.0, 1.5)
    assert np.array_equal(a, c)
    assert (np.abs(a - moved_cart).sum(axis=0) > 60).sum() >= 10
    assert (np.abs(a - turned_pole).sum(axis=0) > 60).sum() >= 5
    env.close()


@pytest.mark.parametrize("size, min_pole_pixels", [(32, 4), (64, 16)])
def test_cartpole_pole_and_cart_are_visible_along_the_whole_rail_at_every_angle(
        size, min_pole_pixels):
    """At the rail's ends (DMC's slider range, +-1.8 m) and its middle, at 24 angles, the pole
    covers a few pixels and the cart is in the frame; a horizontal pole pointing off the rail's
    end is not cut off by the frame's edge."""
    env = make_env("cartpole-pixels", image_size=size, seed=0)
    env.reset()
    for cart_pos in (-1.8, 0.0, 1.8):
        assert _pixels_of(env, "cart", cart_pos, 0.0) >= 3
        for phi in np.linspace(-np.pi, np.pi, 24, endpoint=False):
            assert _pixels_of(env, "pole_1", cart_pos, phi) >= min_pole_pixels, (cart_pos, phi)
    middle = _pixels_of(env, "pole_1", 0.0, np.pi / 2)
    assert _pixels_of(env, "pole_1", 1.8, np.pi / 2) >= 0.8 * middle  # points to +x
    assert _pixels_of(env, "pole_1", -1.8, -np.pi / 2) >= 0.8 * middle
    env.close()


@pytest.mark.parametrize("reset_mode", ["swingup", "random"])
def test_cartpole_pixels_has_the_physics_of_cartpole_state(reset_mode):
    """The same seed and actions give the same states and rewards: the thicker pole and cart
    of the frames are visual only."""
    rollouts = []
    for name in ("cartpole-state", "cartpole-pixels"):
        env = make_env(name, seed=5, reset_mode=reset_mode)
        rollouts.append(env.rollout(30, policy=UniformRandomPolicy(env.action_spec, seed=5)))
        env.close()
    state, pixels = rollouts
    assert torch.equal(state["next", "physics_state"], pixels["next", "physics_state"])
    assert torch.equal(state["next", "reward"], pixels["next", "reward"])
    assert state["next", "physics_state"][:, 0].abs().max() > 0.01  # the cart moved


@pytest.mark.parametrize("name", ["cartpole-state", "cartpole-pixels"])
def test_cartpole_random_reset_spreads_angle_position_and_velocities_within_bounds(name):
    from mbac_dssm.envs.tasks import CARTPOLE_RAIL, CARTPOLE_RANDOM_START

    spec = get_task(name)
    assert spec.reset_modes[0] == "swingup" and spec.data_reset_mode == "upright"
    env = make_env(name, seed=0, reset_mode="random")
    states = torch.stack([env.reset()["physics_state"] for _ in range(200)]).double()
    env.close()
    cart_pos, phi, cart_vel, phi_dot = states.T
    bounds = {"cart_pos": CARTPOLE_RANDOM_START["cart_pos"],
              "cart_vel": CARTPOLE_RANDOM_START["cart_vel"],
              "phi_dot": CARTPOLE_RANDOM_START["phi_dot"], "phi": np.pi}
    assert bounds["cart_pos"] == pytest.approx(0.8 * CARTPOLE_RAIL)
    for key, values in {"cart_pos": cart_pos, "phi": phi, "cart_vel": cart_vel,
                        "phi_dot": phi_dot}.items():
        bound = bounds[key]
        assert values.abs().max() <= bound + 1e-5, key
        # uniform on [-b, b]: std b / sqrt(3) = 0.58 b, both ends reached
        assert values.std() > 0.45 * bound and values.min() < -0.8 * bound < 0.8 * bound \
            < values.max(), key


def test_pendulum_random_reset_draws_angle_and_velocity():
    env = make_env("pendulum-state", seed=0, reset_mode="random", init_velocity=5.0)
    states = torch.stack([env.reset()["physics_state"] for _ in range(200)])
    assert states[:, 0].min() < -2.5 and states[:, 0].max() > 2.5
    assert states[:, 1].abs().max() <= 5.0 and states[:, 1].std() > 2.0
    standard = make_env("pendulum-state", seed=0).reset()["physics_state"]
    assert standard[1] == 0.0  # DMC's swing-up starts at rest


def test_bad_names_sizes_and_variants_raise_value_errors_listing_choices():
    with pytest.raises(ValueError, match="pendulum-pixels-heavy"):
        make_env("pendulum")
    with pytest.raises(ValueError, match=r"\[32, 64\]"):
        make_env("pendulum-pixels", image_size=48)
    with pytest.raises(ValueError, match="allowed:.*mass_scale"):
        make_env("pendulum-state", colour="red")
    with pytest.raises(ValueError, match="upright"):
        make_env("cartpole-pixels", reset_mode="balance")
    with pytest.raises(ValueError, match="green"):
        make_env("pendulum-pixels", background="purple")


def test_broken_gl_backend_names_the_backend_and_the_fix():
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = "osmesa"  # no OSMesa library on these machines
    # PyOpenGL < 4 fails when MuJoCo is imported (mbac_dssm's import check), PyOpenGL 4 only when
    # the first GL context is made (the renderer's check): either way one clear message
    script = ("from mbac_dssm.envs import make_env; "
              "make_env('pendulum-pixels', seed=0, max_steps=2).reset()")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True)
    assert proc.returncode != 0
    assert "MUJOCO_GL='osmesa'" in proc.stderr and "MUJOCO_GL=egl" in proc.stderr


def test_envs_work_in_serial_and_parallel_envs_and_a_collector():
    serial = SerialEnv(2, lambda: make_env("pendulum-pixels", seed=0))
    td = serial.rollout(4)
    assert td["pixels"].shape == (2, 4, 3, 32, 32)
    serial.close()
    parallel = ParallelEnv(2, lambda: make_env("pendulum-state"), mp_start_method="fork")
    parallel.set_seed(0)
    td = parallel.rollout(4)
    assert td["observation"].shape == (2, 4, 2)
    parallel.close()
    env = make_env("pendulum-pixels", seed=0, max_steps=10)
    collector = Collector(env, UniformRandomPolicy(env.action_spec, seed=0),
                                  frames_per_batch=15, total_frames=30)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["pixels"].shape == (15, 3, 32, 32)
    assert batches[0]["next", "done"].sum() == 1  # episode of 10 inside a batch of 15


@pytest.mark.parametrize("name", ENV_NAMES)
def test_gymnasium_registration_passes_the_env_checker_with_rgb_array_frames(name):
    env = gym.make(GYM_IDS[name], render_mode="rgb_array", disable_env_checker=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also remakes the env with every declared render mode
    assert not [str(w.message) for w in caught if "render" in str(w.message).lower()]
    assert env.unwrapped.metadata["render_fps"] > 0
    obs, info = env.reset(seed=0)
    obs2, reward, terminated, truncated, info2 = env.step(env.action_space.sample())
    assert "physics_state" in info2 and not terminated
    frame = env.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0
    if get_task(name).pixels:  # a pixel task renders exactly what it observes
        np.testing.assert_array_equal(frame, obs2["pixels"].transpose(1, 2, 0))
    env.close()


def test_gymnasium_render_fps_is_one_frame_per_decision():
    pendulum = gym.make(GYM_IDS["pendulum-state"], disable_env_checker=True)
    cartpole = gym.make(GYM_IDS["cartpole-state"], action_repeat=2, disable_env_checker=True)
    assert pendulum.unwrapped.metadata["render_fps"] == pytest.approx(1 / (0.02 * 4))
    assert cartpole.unwrapped.metadata["render_fps"] == pytest.approx(1 / (0.01 * 2))


def test_unknown_gymnasium_keyword_is_a_type_error_naming_it():
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gym.make(GYM_IDS["pendulum-state"], frameskip=4)
    with pytest.raises(ValueError, match="render_mode"):
        PartialObservationDMCGymEnv("pendulum-state", render_mode="human")


@pytest.mark.parametrize("name", ENV_NAMES)
def test_torchrl_gym_env_builds_and_steps_every_registered_task(name):
    env = GymEnv(GYM_IDS[name])
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    key = "pixels" if get_task(name).pixels else "observation"
    assert td["next", key].shape[0] == 3 and td["next", "reward"].shape == (3, 1)
    env.close()


def test_pixels_are_rendered_once_per_decision_under_action_repeat():
    env = make_env("pendulum-pixels", action_repeat=4, seed=0)
    renders, physics_steps = [], []
    render, step = env.sim.renderer.render, env.sim.physics.step
    env.sim.renderer.render = lambda data: renders.append(1) or render(data)
    env.sim.physics.step = lambda *a: physics_steps.append(1) or step(*a)
    env.rollout(5, policy=UniformRandomPolicy(env.action_spec, seed=0))
    assert len(physics_steps) == 20 and len(renders) == 1 + 5  # the reset's frame, then one each
    env.close()


def test_fast_renderer_leaves_the_models_offscreen_size_to_other_renderers():
    env = make_env("pendulum-pixels", seed=0)
    env.reset()
    offscreen = env.sim.physics.model.vis.global_
    assert (offscreen.offwidth, offscreen.offheight) == (640, 480)  # DMC's, for physics.render
    env.close()


@pytest.mark.parametrize("platform, environ, backend", [
    ("linux", {}, "egl"),
    ("linux", {"DISPLAY": ":0"}, None),
    ("linux", {"WAYLAND_DISPLAY": "wayland-0"}, None),
    ("linux", {"MUJOCO_GL": "osmesa"}, None),
    ("darwin", {}, None),
    ("win32", {}, None),
])
def test_gl_backend_is_egl_only_on_headless_linux_without_a_user_choice(platform, environ,
                                                                        backend):
    assert mbac_dssm._headless_gl_backend(platform, environ) == backend


def _mujoco_gl_after_import(**environ):
    env = {k: v for k, v in os.environ.items()
           if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run(
        [sys.executable, "-c", "import os, mbac_dssm; print(os.environ.get('MUJOCO_GL'))"],
        env={**env, **environ}, capture_output=True, text=True, check=True)
    return proc.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the headless case is Linux's")
def test_import_sets_egl_on_headless_linux_and_leaves_a_display_or_user_choice_alone():
    assert _mujoco_gl_after_import() == "egl"
    assert _mujoco_gl_after_import(DISPLAY=":99") == "None"  # MuJoCo's default (GLFW) then
    assert _mujoco_gl_after_import(MUJOCO_GL="egl", DISPLAY=":99") == "egl"
