"""REWO and the Lagrange multipliers: Klushyn's update, its fixed point, the phase switch."""
import math

import pytest
import torch

from mbac_dssm.objectives import REWO, ConstraintMultiplier, klushyn_f


def test_klushyn_f_has_the_published_form():
    lam = torch.tensor([0.5, 2.0, 2.0])
    delta = torch.tensor([-1.0, -1.0, 1.0])
    f = klushyn_f(lam, delta, tau1=0.7, tau2=1.5)
    torch.testing.assert_close(f, torch.tensor([torch.tanh(torch.tensor(0.7)).item(),
                                                torch.tanh(torch.tensor(-0.35)).item(), -1.5]))


def test_lambda_rises_while_the_constraint_is_violated():
    m = ConstraintMultiplier(threshold=1.0, nu=1.0, init=2.0, tau2=1.0, ma_rate=0.0,
                             max_log_step=10.0)
    m.observe(1.5)  # delta = 0.5
    m.step()
    assert m.value.item() == pytest.approx(2.0 * torch.exp(torch.tensor(0.5)).item())
    values = []
    for _ in range(5):
        m.observe(1.5)
        values.append(m.step().item())
    assert all(b > a for a, b in zip(values, values[1:]))


@pytest.mark.parametrize("start", [50.0, 0.05])
def test_lambda_relaxes_to_one_once_the_constraint_holds_and_stays(start):
    m = ConstraintMultiplier(threshold=1.0, nu=1.0, init=start, tau1=1.0, ma_rate=0.0)
    trace = []
    for _ in range(2000):
        m.observe(0.2)  # satisfied: delta = -0.8
        trace.append(m.step().item())
    assert trace[-1] == pytest.approx(1.0, abs=1e-4)
    # Klushyn's step (clipped to ±0.1 in log λ), not a jump to 1: f = tanh(1/λ − 1), δ = −0.8
    f = torch.tanh(torch.tensor(1 / start - 1))
    first = start * torch.exp((f * 0.8).clamp(-0.1, 0.1))
    assert trace[0] == pytest.approx(first.item())
    assert sum(v != 1.0 for v in trace) >= 25  # |ln λ| / 0.1 steps: 39 from 50, 29 from 0.05
    # monotone approach from either side, never crossing 1
    if start > 1:
        assert all(v >= 1 for v in trace) and all(b <= a for a, b in zip(trace, trace[1:]))
    else:
        assert all(v <= 1 for v in trace) and all(b >= a for a, b in zip(trace, trace[1:]))


def test_lambda_fixed_point_is_one_and_the_step_is_clipped():
    m = ConstraintMultiplier(threshold=0.0, nu=1.0, init=1.0, ma_rate=0.0)
    m.observe(-3.0)
    assert m.step().item() == 1.0  # f(1, δ) = 0: 1 is a fixed point
    big = ConstraintMultiplier(threshold=0.0, nu=1.0, init=1.0, ma_rate=0.0, max_log_step=0.1)
    big.observe(100.0)
    assert big.step().item() == pytest.approx(torch.exp(torch.tensor(0.1)).item())


def test_the_lambda_rec_step_flag_caps_each_change_of_log_lambda_rec():
    from mbac_dssm.agents.world_model_training import (WorldModelTrainingConfig,
                                                       build_world_model_training)

    cfg = WorldModelTrainingConfig(env="pendulum-state", d_y=4, d_z=3, lambda_rec_step=0.01,
                                   lambda_rec_init=100.0, zeta_rec=0.0, device="cpu")
    rewo = build_world_model_training(cfg, (2,), 1, "observation").loss.rewo
    rewo.update(-1.0)  # meets ζ_rec: the main phase, λ_rec at its initial 100
    rewo.update(1e4)   # a violation of 10⁴ nats (the average moves by 1 % of it) still moves
    assert rewo.lambda_rec == pytest.approx(100 * math.exp(0.01))  # log λ_rec by 0.01 at most


def test_moving_average_starts_at_the_first_value_then_is_exponential():
    m = ConstraintMultiplier(threshold=0.0, nu=1.0, init=1.0, ma_rate=0.9)
    m.observe(10.0)
    assert m.ma.item() == 10.0
    m.observe(0.0)
    assert m.ma.item() == pytest.approx(9.0)


def test_rewo_initial_phase_until_the_average_drops_below_zeta_then_main_phase():
    rewo = REWO(zeta_rec=1.0, nu_rec=1.0, lambda_init=10.0, ma_rate=0.5)
    assert rewo.weights() == (1.0, 0.0)
    for rec in (8.0, 4.0, 2.0):
        assert rewo.update(rec) is False and rewo.initial_phase
    switched = [rewo.update(0.0) for _ in range(3)]  # ma: 8, 6, 4, then 2, 1, 0.5
    assert switched == [False, True, False]
    assert not rewo.initial_phase and int(rewo.switched_at) == 5
    w_rec, w_kl = rewo.weights()
    assert w_kl == 1.0 and 1.0 <= w_rec < 10.0  # relaxing from lambda_init toward 1
    for _ in range(3):  # the switch happens once: a violated constraint does not go back
        rewo.update(50.0)
    assert not rewo.initial_phase and rewo.lambda_rec > w_rec


def test_rewo_state_survives_a_state_dict_round_trip():
    a = REWO(zeta_rec=1.0, lambda_init=10.0)
    for rec in (5.0, 0.1, 0.1, 3.0):
        a.update(rec)
    b = REWO(zeta_rec=1.0, lambda_init=10.0)
    b.load_state_dict(a.state_dict())
    assert b.initial_phase == a.initial_phase and b.lambda_rec == a.lambda_rec
    assert int(b.updates) == 4 and b.rec.ma.item() == a.rec.ma.item()


def test_initial_phase_means_reconstructs_through_the_means_until_the_main_phase():
    from tensordict import TensorDict

    from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
    from mbac_dssm.objectives import DVBFLoss

    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_y=4, d_z=3))
    batch = TensorDict(observation=torch.randn(4, 10, 2), action=torch.rand(4, 10, 1) * 2 - 1,
                       batch_size=[4, 10])
    means = DVBFLoss(wm, REWO(zeta_rec=-1e9, lambda_init=10.0), initial_phase_means=True)
    draws = DVBFLoss(wm, REWO(zeta_rec=-1e9, lambda_init=10.0))
    a, b = means(batch.clone())["rec"], means(batch.clone())["rec"]
    exact = wm.elbo_terms(batch["observation"], batch["action"], sample_latents=False).rec
    assert a == b and torch.allclose(a, exact)
    assert draws(batch.clone())["rec"] != draws(batch.clone())["rec"]
    # the posterior written for downstream losses is the mean path too
    td = batch.clone()
    means(td)
    z_mean = wm.filter(batch["observation"], batch["action"], sample_latents=False).z
    torch.testing.assert_close(td["posterior", "z"], z_mean)
    means.rewo._initial_phase.fill_(False)  # main phase: draws again
    assert means(batch.clone())["rec"] != means(batch.clone())["rec"]


def test_initial_phase_kl_z_weights_kl_z_by_one_in_the_initial_phase_and_leaves_kl_y_off():
    from tensordict import TensorDict

    from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
    from mbac_dssm.objectives import DVBFLoss

    torch.manual_seed(0)
    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_y=4, d_z=3))
    batch = TensorDict(observation=torch.randn(4, 10, 2), action=torch.rand(4, 10, 1) * 2 - 1,
                       batch_size=[4, 10])
    loss = DVBFLoss(wm, REWO(zeta_rec=-1e9, lambda_init=10.0), initial_phase_means=True,
                    initial_phase_kl_z=True)
    plain = DVBFLoss(wm, REWO(zeta_rec=-1e9, lambda_init=10.0), initial_phase_means=True)
    out, ref = loss(batch.clone()), plain(batch.clone())
    exact = wm.elbo(batch["observation"], batch["action"], sample_latents=False).terms
    assert exact.kl_z > 0
    torch.testing.assert_close(out["loss_kl_z"], exact.kl_z)  # weight 1 in the initial phase
    assert out["loss_kl_y"] == 0 and ref["loss_kl_z"] == 0  # KL_y off; off without the flag
    torch.testing.assert_close(out["loss_rec"], ref["loss_rec"])
    # its gradient reaches the measurement (the z-encoder), which reconstruction shares
    wm.zero_grad()
    out["loss_kl_z"].backward()
    assert wm.z_encoder.net[0].weight.grad.abs().sum() > 0
    loss.rewo._initial_phase.fill_(False)  # main phase: the REWO weights, as without the flag
    main = loss(batch.clone())
    torch.testing.assert_close(main["loss_kl_z"], main["kl_z"])
    assert loss.rewo.weights() == (10.0, 1.0)


def test_initial_phase_measurement_adds_the_measurement_path_to_the_initial_phase_only():
    from tensordict import TensorDict

    from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
    from mbac_dssm.objectives import DVBFLoss

    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_y=4, d_z=3))
    batch = TensorDict(observation=torch.randn(4, 10, 2), action=torch.rand(4, 10, 1) * 2 - 1,
                       batch_size=[4, 10])
    loss = DVBFLoss(wm, REWO(zeta_rec=-1e9, lambda_init=10.0), initial_phase_means=True,
                    initial_phase_measurement=True)
    out = loss(batch.clone())
    exact = wm.elbo(batch["observation"], batch["action"], sample_latents=False,
                    measurement_rec=True).terms
    torch.testing.assert_close(out["rec"], exact.rec)  # REWO reads the fused reconstruction
    torch.testing.assert_close(out["rec_meas"], exact.rec_meas)
    torch.testing.assert_close(out["loss_rec"], exact.rec + exact.rec_meas)
    assert loss.update_constraints(out) is False and float(loss.rewo.rec.ma) != 0
    loss.rewo._initial_phase.fill_(False)  # main phase: the bound alone
    out = loss(batch.clone())
    assert "rec_meas" not in out.keys()
    torch.testing.assert_close(out["loss_rec"], out["rec"] * loss.rewo.lambda_rec)
    with pytest.raises(ValueError, match="needs initial_phase_measurement"):
        DVBFLoss(wm, REWO(zeta_rec=0.0), measurement_draws=True)
    from mbac_dssm.agents.mbac import MBACConfig
    from mbac_dssm.cli import ConfigError
    with pytest.raises(ConfigError, match="give --initial-phase-measurement too"):
        MBACConfig(measurement_draws=True).validate()
    MBACConfig(measurement_draws=True, initial_phase_measurement=True).validate()


def test_noise_ramp_eases_the_switch_from_means_to_draws_linearly():
    from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
    from mbac_dssm.objectives import DVBFLoss

    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,), d_y=3, d_z=2))
    loss = DVBFLoss(wm, REWO(zeta_rec=0.0, lambda_init=10.0), initial_phase_means=True,
                    noise_ramp_updates=4)
    assert loss.draw_noise() == 0.0  # the initial phase: means
    loss.rewo.update(-1.0)  # meets ζ_rec at update 1: the main phase
    shares = []
    for _ in range(5):
        shares.append(loss.draw_noise())
        loss.rewo.update(-1.0)
    assert shares == [0.0, 0.25, 0.5, 0.75, 1.0]
    # a share s draws loc + s·σ·ε: with the same ε, s times the full draw's distance
    x, u = torch.randn(3, 5, 2), torch.rand(3, 5, 1)
    torch.manual_seed(0)
    half = wm.filter(x, u, sample_latents=0.5)
    torch.manual_seed(0)
    full = wm.filter(x, u, sample_latents=True)
    torch.testing.assert_close(half.y - half.y_loc, 0.5 * (full.y - full.y_loc))
    with pytest.raises(ValueError, match="noise_ramp_updates"):
        DVBFLoss(wm, REWO(zeta_rec=0.0), noise_ramp_updates=-1)
