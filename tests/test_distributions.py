"""Closed forms of the diagonal Gaussians against torch.distributions and brute force."""
import math

import torch
from torch.distributions import Normal, kl_divergence

from mbac_dssm.modules.distributions import (gaussian_nll, kl_diag_gaussians,
                                             kl_to_standard_normal, product_of_gaussians)


def _rand(*shape):
    g = torch.Generator().manual_seed(0)
    loc = torch.randn(*shape, generator=g, dtype=torch.float64)
    scale = torch.rand(*shape, generator=g, dtype=torch.float64) + 0.2
    return loc, scale


def test_kl_of_two_diagonal_gaussians_matches_torch():
    (lq, sq), (lp, sp) = _rand(7, 5), _rand(7, 5)
    lp = lp + 0.3
    expected = kl_divergence(Normal(lq, sq), Normal(lp, sp)).sum(-1)
    torch.testing.assert_close(kl_diag_gaussians(lq, sq, lp, sp), expected)


def test_kl_to_standard_normal_matches_general_kl_and_is_zero_at_the_prior():
    loc, scale = _rand(4, 3)
    torch.testing.assert_close(kl_to_standard_normal(loc, scale),
                               kl_diag_gaussians(loc, scale, torch.zeros_like(loc),
                                                 torch.ones_like(scale)))
    assert kl_to_standard_normal(torch.zeros(3), torch.ones(3)).abs() < 1e-7


def test_product_of_gaussians_is_the_normalised_pointwise_product():
    (la, sa), (lb, sb) = _rand(1, 1), _rand(1, 1)
    la, sa, lb, sb = la.item(), sa.item(), lb.item() + 1.0, sb.item()
    loc, scale = product_of_gaussians(*(torch.tensor([v], dtype=torch.float64)
                                        for v in (la, sa, lb, sb)))
    # brute force on a grid: N(a) * N(b), normalised
    x = torch.linspace(-12, 12, 200001, dtype=torch.float64)
    dens = Normal(la, sa).log_prob(x).exp() * Normal(lb, sb).log_prob(x).exp()
    dens = dens / torch.trapezoid(dens, x)
    mean = torch.trapezoid(x * dens, x)
    std = torch.trapezoid((x - mean) ** 2 * dens, x).sqrt()
    assert abs(loc.item() - mean.item()) < 1e-6 and abs(scale.item() - std.item()) < 1e-6
    # precision weighting: the sharper factor dominates
    loc2, _ = product_of_gaussians(torch.tensor([0.0]), torch.tensor([0.01]),
                                   torch.tensor([5.0]), torch.tensor([1.0]))
    assert abs(loc2.item()) < 1e-3


def test_gaussian_nll_matches_log_prob_summed_over_event_dims():
    x = torch.randn(2, 3, 4, 4, dtype=torch.float64)
    loc = torch.randn_like(x)
    nll = gaussian_nll(x, loc, 0.3, event_dims=3)
    expected = -Normal(loc, 0.3).log_prob(x).sum((-3, -2, -1))
    torch.testing.assert_close(nll, expected)
    # with sigma = 1/sqrt(2 pi) the normaliser vanishes: nll = pi * SSE
    s = 1 / math.sqrt(2 * math.pi)
    torch.testing.assert_close(gaussian_nll(x, loc, s, 3),
                               math.pi * (x - loc).pow(2).sum((-3, -2, -1)))
