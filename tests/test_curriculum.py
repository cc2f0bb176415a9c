"""The Bayesian-update constraint: the Fisher, the loss over named parameters, the phases."""
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from mbac_dssm.objectives import negative_elbo
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.objectives import (BayesianUpdateLoss, diagonal_fisher, initial_lr_scales,
                                  set_phase_lr, world_model_param_groups)


def tiny_world_model(**kw):
    cfg = dict(obs_shape=(2,), d_y=3, d_z=2, vector_hidden=(8,), z_hidden=(8,),
               y_dec_hidden=(8,), transition_hidden=(8,), init_hidden=(8,))
    cfg.update(kw)
    return MultiLevelDVBF(WorldModelConfig(**cfg)).double()


def deterministic_nelbo(model, x, u):
    t = model.elbo_terms(x, u, sample_latents=False)
    return t.rec + t.kl_z + t.kl_y


def brute_force_fisher(model, x, u, names):
    """Mean squared per-sequence gradient, one backward pass per sequence."""
    params = dict(model.named_parameters())
    brute = {n: torch.zeros_like(params[n]) for n in names}
    for i in range(x.shape[0]):
        model.zero_grad()
        deterministic_nelbo(model, x[i:i + 1], u[i:i + 1]).backward()
        for n in names:
            brute[n] += params[n].grad.pow(2) / x.shape[0]
    return brute


def test_diagonal_fisher_matches_a_brute_force_per_sequence_loop():
    torch.manual_seed(0)
    wm = tiny_world_model()
    x, u = torch.randn(5, 6, 2, dtype=torch.float64), torch.rand(5, 6, 1, dtype=torch.float64)
    names = [n for n, _ in wm.psi_named_parameters()]
    fisher = diagonal_fisher(wm, deterministic_nelbo, [(x[:3], u[:3]), (x[3:], u[3:])], names)
    brute = brute_force_fisher(wm, x, u, names)
    assert set(fisher) == set(names)
    for n in names:
        torch.testing.assert_close(fisher[n], brute[n])
    assert all(f.abs().sum() > 0 for f in fisher.values())


def test_fisher_with_sampled_latents_is_positive_and_finite():
    wm = tiny_world_model().float()
    x, u = torch.randn(8, 6, 2), torch.rand(8, 6, 1)
    fisher = diagonal_fisher(wm, negative_elbo, [(x, u)], [n for n, _ in wm.psi_named_parameters()])
    assert all(torch.isfinite(f).all() and (f >= 0).all() for f in fisher.values())


def test_fisher_of_a_pixel_model_matches_per_sequence_gradients():
    """The conv encoder/decoder run channels-last, which functorch's vmap cannot clone."""
    torch.manual_seed(0)
    wm = tiny_world_model(obs_shape=(3, 16, 16), conv_channels=(4, 4)).float()
    x, u = torch.rand(3, 5, 3, 16, 16), torch.rand(3, 5, 1)
    names = [n for n, _ in wm.psi_named_parameters()]
    fisher = diagonal_fisher(wm, deterministic_nelbo, [(x, u)], names)
    brute = brute_force_fisher(wm, x, u, names)
    for n in names:
        torch.testing.assert_close(fisher[n], brute[n], rtol=1e-3, atol=1e-6)


def test_curriculum_term_is_the_fisher_weighted_squared_distance():
    net = nn.Linear(3, 2)
    star = {n: p.detach().clone() for n, p in net.named_parameters()}
    fisher = {n: torch.rand_like(p) for n, p in star.items()}
    bu = BayesianUpdateLoss(net, star, fisher, gamma=2.0, zeta_bu=0.1, lambda_init=4.0)
    assert bu(TensorDict())["cur"].item() == 0.0
    with torch.no_grad():
        net.weight.add_(0.5)
    expected = 2.0 * (fisher["weight"] * 0.25).sum()
    out = bu(TensorDict())
    torch.testing.assert_close(out["cur"], expected)
    torch.testing.assert_close(out["loss_bu"], 4.0 * expected)  # initial phase: lambda_init
    out["loss_bu"].backward()
    torch.testing.assert_close(net.weight.grad, 4.0 * 2.0 * 2 * fisher["weight"] * 0.5)
    assert net.bias.grad.abs().sum() == 0


def test_curriculum_multiplier_is_fixed_in_the_initial_phase_and_adapts_after():
    net = nn.Linear(1, 1)
    star = {n: p.detach().clone() - 1.0 for n, p in net.named_parameters()}  # far from ψ*
    bu = BayesianUpdateLoss(net, star, {n: torch.ones_like(p) for n, p in star.items()},
                            zeta_bu=0.1, nu_bu=100.0, lambda_init=4.0, ma_rate=0.0)
    for _ in range(3):
        bu.update_constraints(bu(TensorDict()), main_phase=False)
        assert bu.lambda_bu == 4.0
    bu.update_constraints(bu(TensorDict()), main_phase=True)  # violated: cur = 2 > 0.1
    assert bu.lambda_bu > 4.0
    state = bu.state_dict()
    assert {"multiplier.value", "multiplier.ma", "main_phase"} <= set(state)


def test_curriculum_plugs_into_any_module_with_the_same_named_parameters_only():
    wm_a, wm_b = tiny_world_model(), tiny_world_model()
    star = {n: p.detach().clone() for n, p in wm_a.psi_named_parameters()}
    fisher = {n: torch.ones_like(p) for n, p in star.items()}
    bu = BayesianUpdateLoss(wm_b, star, fisher, zeta_bu=0.3)
    assert bu(TensorDict())["cur"] > 0  # other weights: non-zero distance
    with pytest.raises(ValueError, match="z_encoder.net.0.weight: shape"):
        BayesianUpdateLoss(tiny_world_model(d_y=4), star, fisher)
    with pytest.raises(ValueError, match="missing"):
        BayesianUpdateLoss(nn.Linear(2, 2), star, fisher)


def test_initial_phase_learning_rates_follow_the_method_then_reset():
    wm = tiny_world_model()
    assert initial_lr_scales("scratch", psi_lr_scale=0.1, lambda_bu_init=4.0) == (1.0, 1.0)
    assert initial_lr_scales("pt", psi_lr_scale=0.1, lambda_bu_init=4.0) == (0.1, 1.0)
    assert initial_lr_scales("bu", psi_lr_scale=0.1, lambda_bu_init=4.0) == (0.1, 4.0)
    assert initial_lr_scales("bu", psi_lr_scale=0.1, lambda_bu_init=4.0, new_lr_scale=1.0
                             ) == (0.1, 1.0)  # --new-lr-scale replaces the thesis' λ_bu^init
    assert initial_lr_scales("scratch", psi_lr_scale=0.1, lambda_bu_init=4.0,
                             new_lr_scale=0.5) == (1.0, 1.0)  # scratch has no initial scaling
    with pytest.raises(ValueError, match="scratch"):
        initial_lr_scales("finetune", psi_lr_scale=0.1, lambda_bu_init=1.0)
    opt = torch.optim.Adam(world_model_param_groups(wm, 1e-3, method="bu", psi_lr_scale=0.1,
                                                    lambda_bu_init=4.0))
    lrs = {g["name"]: g["lr"] for g in opt.param_groups}
    assert lrs == pytest.approx({"psi": 1e-4, "task": 4e-3})
    n_psi = sum(p.numel() for g in opt.param_groups if g["name"] == "psi" for p in g["params"])
    assert n_psi == sum(p.numel() for _, p in wm.psi_named_parameters())
    set_phase_lr(opt, initial_phase=False)
    assert all(g["lr"] == 1e-3 for g in opt.param_groups)
