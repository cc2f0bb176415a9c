"""The diagnostics of a trained run: ``python -m mbac_dssm.diagnostics`` lists and runs them, and a
diagnostic reads a real (tiny) run end to end."""
import importlib

import pytest
import torch

from mbac_dssm.diagnostics import NAMES
from mbac_dssm.diagnostics.__main__ import main


def train_tiny(out, env: str = "pendulum-state", **values):
    """A finished tiny MBAC run from scratch in ``out`` (d_y 4, d_z 3 unless ``values`` say)."""
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.recipes import train_mbac as mbac

    tiny = dict(env_steps=100, init_steps=40, warmup_updates=2, traj_len=20, collect_every=2,
                eval_every=10_000, eval_episodes=1, final_episodes=1, batch_size=4, seq_len=8,
                d_y=4, d_z=3, fisher_batches=1, overlap_actor_critic=False, threads=1,
                progress=False)
    mbac.main(with_preset(mbac.Config, mbac_defaults, env=env, preset="cpu", out=str(out),
                          **{**tiny, **values}))
    return out


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished 100-env-step pendulum-state MBAC run from scratch (d_y 4, d_z 3)."""
    return train_tiny(tmp_path_factory.mktemp("diagnostics") / "run")


def test_without_a_name_the_list_gives_every_diagnostic_with_the_first_line_of_its_docstring(
        capsys):
    assert main([]) == 0
    listing = capsys.readouterr().out
    for name in NAMES:
        first = importlib.import_module(f"mbac_dssm.diagnostics.{name}").__doc__.splitlines()[0]
        assert f"{name}" in listing and first in listing


def test_an_unknown_name_is_refused_with_the_list(capsys):
    assert main(["no_such_diagnostic"]) == 2
    assert "error: no diagnostic 'no_such_diagnostic'" in capsys.readouterr().err


@pytest.mark.parametrize("name", NAMES)
def test_every_diagnostics_help_renders_under_its_own_command(name, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    assert exit_.value.code == 0
    assert f"usage: python -m mbac_dssm.diagnostics {name}" in capsys.readouterr().out


def test_a_run_measured_against_itself_as_base_is_aligned_and_one_without_a_base_is_refused(
        tiny_run, capsys):
    """transfer_alignment on a real run: its own checkpoint as the base filters the same states
    (the true cos θ, sin θ are the run's observations), so z is z_base as is."""
    main(["transfer_alignment", str(tiny_run), "--base", str(tiny_run / "checkpoint.pt"),
          "--episodes", "2", "--steps", "20"])
    out = capsys.readouterr().out
    assert "(2 random-action episodes of 20 decisions from random states)" in out
    assert "z = z_base as is (identity R²): 1.000" in out
    assert "best affine map z → z_base, R²: 1.000" in out
    from_z, from_base = out.split("mean |error|: ")[1].split(" from z_base")[0].split(" from z, ")
    assert from_z.rstrip("°") == from_base.rstrip("°")
    with pytest.raises(SystemExit, match="names no base"):  # a scratch run: no --init-from
        main(["transfer_alignment", str(tiny_run)])


def test_the_episodes_played_are_the_evaluations_whose_returns_it_reports():
    """The diagnostics read :func:`play_episodes`, the loop :func:`evaluate_policy` sums: the
    same starts and the same returns from the same seed."""
    from mbac_dssm.envs import make_env
    from mbac_dssm.evaluation.reference import SwingUpController
    from mbac_dssm.evaluation.rollouts import evaluate_policy, play_episodes

    envs = [make_env("pendulum-state", seed=3, max_steps=60) for _ in range(2)]
    played = play_episodes(envs[0], SwingUpController(), episodes=3, max_steps=60)
    report = evaluate_policy(envs[1], SwingUpController(), episodes=3, max_steps=60)
    for env in envs:
        env.close()
    returns = [float(td["next", "reward"].sum()) for td in played]
    assert [td.batch_size[0] for td in played] == [60, 60, 60]
    assert returns == report["returns"] and sum(returns) > 0
    assert len({float(td["physics_state"][0, 0]) for td in played}) == 3  # three starts


def test_a_linear_probe_reads_what_z_holds_linearly_and_nothing_from_noise():
    """linear_probe_r2 against known z: angles enter as (cos, sin), so a z holding them and the
    velocity scores R² 1 on held-out data; a z of noise scores about 0."""
    from mbac_dssm.evaluation.metrics import linear_probe_r2

    g = torch.Generator().manual_seed(0)
    state = torch.stack([torch.rand(40, 30, generator=g) * 6.28 - 3.14,
                         torch.randn(40, 30, generator=g)], dim=-1)  # theta, theta_dot
    names = ["theta", "theta_dot"]
    mix = torch.randn(3, 5, generator=g)  # any full-rank linear image of what a probe reads
    z = torch.stack([state[..., 0].cos(), state[..., 0].sin(), state[..., 1]], dim=-1) @ mix
    exact = linear_probe_r2(z[:20], state[:20], z[20:], state[20:], names)
    assert exact["angle"] == pytest.approx(1.0, abs=1e-9)
    assert exact["velocity"] == pytest.approx(1.0, abs=1e-9)
    # a z holding the velocity as a vector turning with the angle: linear R² 1 only that way
    turning = state[..., 1:] * torch.stack([state[..., 0].cos(), state[..., 0].sin()], dim=-1)
    circle = torch.cat([state[..., :1].cos(), state[..., :1].sin(), turning], -1)
    held = linear_probe_r2(circle[:20], state[:20], circle[20:], state[20:], names,
                           rotating=True)
    assert held["velocity_rotating"] == pytest.approx(1.0, abs=1e-9)
    assert held["velocity"] < 0.2
    noise = torch.randn(40, 30, 5, generator=g)
    blind = linear_probe_r2(noise[:20], state[:20], noise[20:], state[20:], names, skip=2)
    assert abs(blind["angle"]) < 0.05 and abs(blind["velocity"]) < 0.05


def test_a_knn_probe_reads_what_z_holds_in_any_smooth_form_where_a_linear_one_does_not():
    """knn_probe_r2: z = the angle itself (a scalar, not its cos and sin) holds the angle, which
    no linear map turns into (cos, sin) of a full turn; the nearest neighbours read it at R² ~1.
    Noise scores ~0 either way, and a bad k is refused."""
    from mbac_dssm.evaluation.metrics import knn_probe_r2, linear_probe_r2

    g = torch.Generator().manual_seed(0)
    state = torch.stack([torch.rand(40, 50, generator=g) * 6.28 - 3.14,
                         torch.randn(40, 50, generator=g)], dim=-1)
    names = ["theta", "theta_dot"]
    folded = torch.stack([state[..., 0], state[..., 1] ** 3], dim=-1)  # angle raw, ω cubed
    args = (folded[:20], state[:20], folded[20:], state[20:], names)
    linear, knn = linear_probe_r2(*args), knn_probe_r2(*args, k=5)
    assert linear["angle"] < 0.35 and knn["angle"] > 0.95
    assert linear["velocity"] < 0.65 and knn["velocity"] > 0.95
    noise = torch.randn(40, 50, 2, generator=g)
    blind = knn_probe_r2(noise[:20], state[:20], noise[20:], state[20:], names, k=20)
    assert abs(blind["angle"]) < 0.1 and abs(blind["velocity"]) < 0.1  # ~ -1/k: k draws' mean
    with pytest.raises(ValueError, match="k must be at least 1"):
        knn_probe_r2(*args, k=0)


def test_precision_by_band_puts_a_filter_error_and_its_action_gap_in_the_band_it_is_in():
    """A z that reads the angle 2° off only within 8° of upright: that band's angle error is 2°
    and the others' 0; an actor on the angle (a bang-bang one near the top) moves only there, and
    an actor that is the base's own gives no gap where z is z_base."""
    from mbac_dssm.evaluation.metrics import PENDULUM_BANDS, precision_by_band

    theta = torch.linspace(-torch.pi, torch.pi, 2001)[:-1]
    omega = 3 * torch.sin(5 * theta)
    z_base = torch.stack([theta.cos(), theta.sin(), omega], -1)
    up = theta.cos() >= 0.99
    off = torch.where(up, theta + torch.pi / 90, theta)  # 2° too far, at the top only
    z = torch.stack([off.cos(), off.sin(), omega], -1)
    read = lambda zz: torch.atan2(zz[:, 1], zz[:, 0])  # noqa: E731
    bang = lambda zz: torch.sign(read(zz))[:, None]  # noqa: E731
    rows = precision_by_band(theta, omega, z, z_base, read, bang, bang)
    assert [r["cos_band"] for r in rows] == list(PENDULUM_BANDS)
    assert sum(r["steps"] for r in rows) == theta.numel()
    swing, edge, top = rows
    assert top["angle_err_z"] == pytest.approx(2.0, abs=1e-3)
    for r in rows:
        assert r["angle_err_z_base"] == pytest.approx(0.0, abs=1e-3)
        assert r["omega_err_z"] == pytest.approx(r["omega_err_z_base"], abs=1e-6)  # ω is exact
    assert swing["angle_err_z"] == pytest.approx(0.0, abs=1e-3)
    assert edge["angle_err_z"] == pytest.approx(0.0, abs=1e-3)
    # the bang-bang actor flips on the top's steps between 0° and −2° (2 of the band's ±8.1°)
    assert 0.2 < top["action_gap_base"] < 0.3
    assert swing["action_gap_base"] == edge["action_gap_base"] == 0.0


def test_catch_precision_of_a_run_against_itself_finds_no_gap(tiny_run, capsys):
    """catch_precision on a real run with its own checkpoint as the base: both filters read the
    same observations, so every band's errors agree and neither actor moves."""
    main(["catch_precision", str(tiny_run), "--base", str(tiny_run / "checkpoint.pt"),
          "--episodes", "2"])
    out = capsys.readouterr().out
    assert "2 episodes of its policy from DMC's start" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith("[")]
    assert len(rows) == 3
    for row in rows:
        if row[2] == "0":
            continue
        z, zb = row[3], row[5]
        assert z == zb and row[6] == row[8]  # angle and ω errors equal from z and z_base
        assert row[-2:] == ["0.000", "0.000"]
    with pytest.raises(SystemExit, match="names no base"):
        main(["catch_precision", str(tiny_run)])


def test_the_latent_probe_reads_the_runs_replay_as_its_trajectories(tiny_run, capsys):
    """latent_probe on a real run: the replay comes back as the run's whole trajectories in order
    (each one episode, steps 0..T-1), and a probe R² for each of the task's hidden quantities."""
    from mbac_dssm.diagnostics.common import resumed_copy
    from mbac_dssm.diagnostics.latent_probe import latent_probe, replay_trajectories

    with resumed_copy(tiny_run) as agent:
        data = replay_trajectories(agent)
        assert data.shape == (len(agent.replay) // 20, 20)
        assert (data["step"] == torch.arange(20)).all()
        assert data["episode"][:, 0].tolist() == sorted(set(data["episode"][:, 0].tolist()))
        r2 = latent_probe(agent, trajectories=4, skip=2)
        both = latent_probe(agent, trajectories=4, skip=2, levels=("z", "y"),
                            reads=("linear", "knn"))
        with pytest.raises(ValueError, match="unknown level or read"):
            latent_probe(agent, trajectories=4, levels=("x",))
    assert set(r2) == {"angle", "velocity", "velocity_rotating"}
    assert all(v <= 1.0 for v in r2.values())
    assert len(both) == 12 and both["z/linear/angle"] == pytest.approx(r2["angle"], abs=1e-9)
    main(["latent_probe", str(tiny_run), "--trajectories", "4"])
    out = capsys.readouterr().out.splitlines()
    out = out[next(i for i, line in enumerate(out) if line.split()[:1] == ["R²"]):]  # the table
    assert out[0].split() == ["R²", *(w for level in ("y", "meas", "z")
                                      for w in (level, "linear", level, "knn"))]
    assert [line.split()[0] for line in out[1:4]] == ["angle", "velocity", "velocity_rotating"]
    shares = [float(v) for v in out[4].split(":")[1].split()]  # one per dimension of z, in [0, 1]
    assert len(shares) == 3 and all(0.0 <= v <= 1.0 for v in shares)


def test_warmup_alignment_replays_a_transferred_runs_warm_up_from_its_config_alone(
        tiny_run, tmp_path, capsys):
    """A run whose world model starts as its base's (ψ frozen, the task parts loaded: z is z_base)
    is aligned at its first warm-up update; ``--set`` changes the replayed values, the run's
    folder is left as it was, and a run without a base or an unknown field is refused."""
    import json

    saved = json.loads((tiny_run / "config.json").read_text())
    run = tmp_path / "transferred"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(
        {**saved, "method": "pt", "init_from": str(tiny_run / "checkpoint.pt"),
         "freeze": ["z_encoder", "transition", "initial_net"], "init_task_parts": True,
         "out": str(run)}))
    main(["warmup_alignment", str(run), "--updates", "4", "--every", "2", "--threads", "1",
          "--set", "lr_model=1e-6"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["update"] for r in rows] == [1, 2, 4]
    main(["warmup_alignment", str(run), "--updates", "4", "--every", "2", "--threads", "1",
          "--set", "lr_model=1e-6"])  # seeded as the run: the same rows again
    assert [json.loads(line) for line in capsys.readouterr().out.splitlines()] == rows
    assert rows[0]["identity_r2"] > 0.99 and rows[0]["angle_err"] < rows[0]["base_angle_err"] + 1
    assert {"rec", "kl_z", "initial_phase", "lambda_rec", "linear_r2",
            "y_saturation"} <= set(rows[0])
    assert len(rows[0]["meas_share"]) == 3 and all(0 <= v <= 1 for v in rows[0]["meas_share"])
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]
    with pytest.raises(SystemExit, match="not an MBAC field"):
        main(["warmup_alignment", str(run), "--set", "no_such_field=1"])
    with pytest.raises(SystemExit, match="names no base"):
        main(["warmup_alignment", str(tiny_run)])
    with pytest.raises(SystemExit, match="base nowhere/checkpoint.pt is not found from here"):
        main(["warmup_alignment", str(run), "--set", "init_from=nowhere/checkpoint.pt"])


def test_one_step_coefficients_recover_a_linear_law():
    """The regression balance_support compares the model against the truth with: exact on data
    that follow change = a·angle + b·velocity + c·action + d."""
    from mbac_dssm.diagnostics.balance_support import one_step_coefficients

    g = torch.Generator().manual_seed(0)
    angle, velocity, action = (torch.randn(200, generator=g, dtype=torch.float64)
                               for _ in range(3))
    change = 0.05 * angle + 0.08 * velocity - 0.046 * action + 0.01
    a, b, c = one_step_coefficients(angle, velocity, action, change).tolist()
    assert (a, b, c) == pytest.approx((0.05, 0.08, -0.046), abs=1e-9)


def test_balance_support_holds_the_true_cartpole_and_reads_a_real_run(tmp_path, capsys, tiny_run):
    """On a real (tiny) cart-pole run: the true-state LQR holds the pole (the figure does not
    depend on the run), every probe and share is a proper number, the print names each part;
    a task without an upright start (the pendulum) is refused with one error line."""
    from mbac_dssm.diagnostics.balance_support import balance_support
    from mbac_dssm.diagnostics.common import resumed_copy

    out = train_tiny(tmp_path / "cp", "cartpole-state", env_steps=400, d_z=4)
    with resumed_copy(out) as agent:
        r = balance_support(agent, episodes=4, horizon=6)
    assert r["lqr_return"] > 990 and r["lqr_noisy_return"] > 500
    assert set(r["probe"]) == {"cart_pos", "phi", "cart_vel", "phi_dot"}
    assert all(p["r2"] <= 1.0 and p["rmse"] >= 0.0 for p in r["probe"].values())
    assert len(r["lqr_on_probe_returns"]) == 5
    assert r["one_step"]["true"][1] == pytest.approx(0.081, abs=0.02)  # the physics' own b
    assert all(0.0 <= x <= 1.0 for v in r["imagined"].values() for x in v["held"])
    assert len(r["imagined"]) == 4
    main(["balance_support", str(out), "--episodes", "4", "--horizon", "6"])
    printed = capsys.readouterr().out
    assert "LQR on the probe of z (real env)" in printed and "critic: mean V" in printed
    with pytest.raises(SystemExit, match="no upright start"):
        main(["balance_support", str(tiny_run), "--episodes", "2"])


def test_auc_is_the_share_of_rewarded_above_unrewarded_pairs_with_ties_at_half():
    from mbac_dssm.diagnostics.reward_fit import auc

    positive = torch.tensor([True, False, True, False])
    assert auc(torch.tensor([3.0, 2.0, 1.0, 0.0]), positive) == pytest.approx(0.75)  # 3 of 4
    assert auc(torch.tensor([1.0, 1.0, 1.0, 1.0]), positive) == pytest.approx(0.5)
    assert auc(torch.tensor([2.0, 0.0, 2.0, 1.0]), positive) == pytest.approx(1.0)
    assert auc(torch.tensor([2.0, 2.0, 0.0, 1.0]), positive) == pytest.approx(0.375)  # 1.5 of 4
    assert auc(torch.tensor([1.0, 2.0]), torch.tensor([False, False])) != auc(
        torch.tensor([1.0, 2.0]), torch.tensor([False, False]))  # NaN without a rewarded step


def test_a_balanced_fresh_fit_finds_a_rare_reward_that_a_plain_one_underrates():
    """A reward of 4 on 2 % of the latents (z₀ above its 98th percentile): the balanced loss
    finds them (AUC near 1, their mean near 4) where a plain fit predicts them lower; a tenth
    share keeps their order under a lower floor."""
    from tensordict import TensorDict

    from mbac_dssm.diagnostics.reward_fit import fresh_fit, score
    from mbac_dssm.modules.agent import make_reward_module

    torch.manual_seed(0)
    z = torch.randn(6000, 2)
    reward = 4.0 * (z[:, :1] > torch.quantile(z[:, 0], 0.98)).float()
    data = TensorDict(z=z, action=torch.zeros(6000, 1), reward=reward, batch_size=[6000])
    model = make_reward_module(2, 1, (32, 32), reward_range=(0.0, 4.0))
    fit, held = data[:4000], data[4000:]
    fits = {share: score(fresh_fit(model, fit, share=share, steps=400, batch_size=512,
                                   lr=3e-3), held) for share in (0.5, 0.1, None)}
    balanced, low, plain = fits[0.5], fits[0.1], fits[None]
    assert balanced["auc"] > 0.97 and abs(balanced["rewarded"] - 4.0) < 1.2
    assert plain["rewarded"] < balanced["rewarded"]
    # a smaller share: a lower floor, and the order of the predictions kept
    assert low["unrewarded"] < balanced["unrewarded"] and low["auc"] > 0.95


def test_reward_fit_scores_a_real_runs_reward_model_and_fresh_fits_by_share(tiny_run, capsys):
    main(["reward_fit", str(tiny_run), "--batches", "4", "--steps", "20", "--shares", "0.5",
          "0.1"])
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("reward model"))
    assert "replayed steps" in lines[head - 1]
    rows = lines[head + 1:head + 5]
    assert [r.split("  ")[0] for r in rows] == ["the run's", "fresh, share 0.5",
                                                "fresh, share 0.1", "fresh, plain"]
    for row in rows:
        mse = float(row.split()[-1])
        assert 0.0 <= mse < 16.0  # the bound is [0, action repeat] per decision
