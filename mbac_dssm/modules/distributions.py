"""Diagonal Gaussians as ``(loc, scale)`` tensor pairs: the closed forms the DVBF needs.

Kept as plain functions over tensors (not ``torch.distributions`` objects) because they sit in
the filter's time loop; ``tests/test_distributions.py`` checks each against
``torch.distributions``.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_2PI = math.log(2 * math.pi)


def scale_from_raw(raw: torch.Tensor, min_scale: float) -> torch.Tensor:
    """A positive standard deviation from an unconstrained network output."""
    return F.softplus(raw) + min_scale


def sample(loc: torch.Tensor, scale: torch.Tensor, share: float = 1.0) -> torch.Tensor:
    """A reparameterised draw ``loc + share * scale * eps`` (thesis §2.2.3; ``share`` below 1
    narrows it, REWO's eased switch from the means)."""
    return loc + (scale if share == 1.0 else share * scale) * torch.randn_like(loc)


def kl_diag_gaussians(loc_q: torch.Tensor, scale_q: torch.Tensor, loc_p: torch.Tensor,
                      scale_p: torch.Tensor) -> torch.Tensor:
    """``KL(N(loc_q, scale_q²) || N(loc_p, scale_p²))`` summed over the last dimension."""
    var_ratio = (scale_q / scale_p).pow(2)
    mahalanobis = ((loc_q - loc_p) / scale_p).pow(2)
    return 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log()).sum(-1)


def kl_to_standard_normal(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``KL(N(loc, scale²) || N(0, I))`` summed over the last dimension."""
    var = scale.pow(2)
    return 0.5 * (var + loc.pow(2) - 1.0 - var.log()).sum(-1)


def product_of_gaussians(loc_a: torch.Tensor, scale_a: torch.Tensor, loc_b: torch.Tensor,
                         scale_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised product ``N(a) · N(b)`` of two diagonal Gaussians (precision-weighted).

    This is the fusion posterior of Eq. 2.11: ``q(z_t) ∝ q_meas(z_t | y_t) · q_trans(z_t | ...)``.
    """
    prec_a, prec_b = scale_a.pow(-2), scale_b.pow(-2)
    prec = prec_a + prec_b
    loc = (loc_a * prec_a + loc_b * prec_b) / prec
    return loc, prec.rsqrt()


def gaussian_nll(x: torch.Tensor, loc: torch.Tensor, scale: float | torch.Tensor,
                 event_dims: int = 1) -> torch.Tensor:
    """``-log N(x; loc, scale²)`` summed over the last ``event_dims`` dimensions (nats)."""
    scale = torch.as_tensor(scale, dtype=loc.dtype, device=loc.device)
    nll = 0.5 * ((x - loc) / scale).pow(2) + scale.log() + 0.5 * LOG_2PI
    return nll.flatten(-event_dims).sum(-1)
