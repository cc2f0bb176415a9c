"""The networks of the multi-level DVBF (SPEC table; thesis Tables B.1, B.2) and of the agent.

Plain ``nn.Module``s over tensors; :mod:`mbac_dssm.modules.world_model` composes them and gives
them TensorDict keys.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from mbac_dssm.modules.distributions import scale_from_raw


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` in channels-last layout (faster CPU convolutions), except under functorch's
    transforms (``vmap``: the per-sample gradients of the Fisher), which do not support it."""
    if torch._C._functorch.is_functorch_wrapped_tensor(x):
        return x
    return x.contiguous(memory_format=torch.channels_last)


PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")


def native_bfloat16(device: str | torch.device = "cpu") -> bool:
    """Whether bfloat16 matmuls and convolutions run natively: a CUDA device, or a CPU with
    AVX-512 BF16 (and AMX, where present). Elsewhere bfloat16 is emulated and slower."""
    if torch.device(device).type == "cuda":
        return True
    return bool(getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``"auto"`` → ``"bfloat16"`` where :func:`native_bfloat16`, else ``"float32"``; other
    values are checked and returned."""
    if precision == "auto":
        return "bfloat16" if native_bfloat16(device) else "float32"
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of "
                         f"{['auto', *PRECISIONS]}")
    return precision


class MLP(nn.Sequential):
    """``Linear → act`` layers, optionally under bfloat16 autocast (weights, gradients and the
    float32 output stay float32; only the matmuls run in bfloat16). ``precision`` is an
    attribute, set for a whole model with :func:`set_mlp_precision`."""

    precision: str = "float32"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.precision == "float32":
            return super().forward(x)
        with torch.autocast(x.device.type, dtype=torch.bfloat16):
            return super().forward(x).float()


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int], activation=nn.ReLU) -> MLP:
    """``Linear → act`` for each hidden width, then a last ``Linear``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), activation()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return MLP(*layers)


def set_mlp_precision(module: nn.Module, precision: str) -> nn.Module:
    """Run every :class:`MLP` inside ``module`` in ``precision`` (``"float32"`` or
    ``"bfloat16"``); returns ``module``."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {list(PRECISIONS)}")
    for m in module.modules():
        if isinstance(m, MLP):
            m.precision = precision
    return module


class GaussianMLP(nn.Module):
    """An MLP whose output is a diagonal Gaussian ``(loc, scale)``.

    Args:
        in_dim, out_dim: input width and Gaussian dimension.
        hidden: hidden widths.
        tanh_loc: squash the mean with Tanh (the y-encoder of Tables B.1/B.2).
        min_scale: floor of the standard deviation.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int], *,
                 tanh_loc: bool = False, min_scale: float = 1e-3):
        super().__init__()
        self.net = mlp(in_dim, 2 * out_dim, hidden)
        self.tanh_loc = tanh_loc
        self.min_scale = min_scale

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw = self.net(x).chunk(2, dim=-1)
        if self.tanh_loc:
            loc = torch.tanh(loc)
        return loc, scale_from_raw(raw, self.min_scale)


class Transition(nn.Module):
    """``q_trans(z' | z, u)``: a Gaussian with a residual mean ``z + f(z, u)`` (Eq. 2.11)."""

    def __init__(self, d_z: int, d_u: int, hidden: Sequence[int], min_scale: float = 1e-3):
        super().__init__()
        self.net = mlp(d_z + d_u, 2 * d_z, hidden)
        self.min_scale = min_scale

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        delta, raw = self.net(torch.cat([z, u], dim=-1)).chunk(2, dim=-1)
        return z + delta, scale_from_raw(raw, self.min_scale)


CONV_PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")


def resolve_conv_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``"auto"`` → ``"bfloat16"`` on a CPU with native AVX-512 BF16 (where it is ~1.25x faster
    per pixel update), ``"float32"`` elsewhere (emulated bfloat16 is slower); other values are
    checked and returned."""
    if precision == "auto":
        native = native_bfloat16(device) and torch.device(device).type == "cpu"
        return "bfloat16" if native else "float32"
    if precision not in CONV_PRECISIONS:
        raise ValueError(f"unknown conv precision {precision!r}; choose one of "
                         f"{['auto', *CONV_PRECISIONS]}")
    return precision


class _ConvPrecision:
    """Channels-last activations and, optionally, bfloat16 autocast for a conv net.

    Channels-last lets oneDNN pick its fast convolution kernels (≈1.3× on this CPU for the same
    float32 result); ``"bfloat16"`` runs the convolutions under ``torch.autocast`` (≈2.5–3×
    more on CPUs with AVX-512 BF16 or AMX, and on GPUs) with float32 weights and outputs.
    """

    def _init_precision(self, precision: str) -> None:
        if precision not in CONV_PRECISIONS:
            raise ValueError(f"unknown conv precision {precision!r}; choose one of "
                             f"{list(CONV_PRECISIONS)}")
        self.precision = precision

    def _autocast(self, x: torch.Tensor):
        return torch.autocast(x.device.type, dtype=torch.bfloat16,
                              enabled=self.precision == "bfloat16")


def _conv_out(size: int, n_layers: int) -> int:
    for _ in range(n_layers):
        size = (size + 2 * 2 - 5) // 2 + 1
    return size


class ConvEncoder(nn.Module, _ConvPrecision):
    """``q(y | x)`` for frames: conv 5×5 stride 2 layers (32/64/128 in Table B.2), ReLU, then a
    linear Gaussian head with a Tanh mean (with ``layer_norm``, a LayerNorm over the mean's
    pre-activations before the Tanh, as SAC-AE's and DrQ's encoder heads). Input float
    ``[..., 3, H, W]`` in [0, 1]; outputs are float32 whatever ``precision`` (``"float32"`` or
    ``"bfloat16"``) the convolutions run in."""

    def __init__(self, image_size: int, d_y: int, channels: Sequence[int] = (32, 64, 128),
                 min_scale: float = 1e-3, precision: str = "float32", layer_norm: bool = False):
        super().__init__()
        self._init_precision(precision)
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 5, stride=2, padding=2), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        side = _conv_out(image_size, len(channels))
        self.head = nn.Linear(c_in * side * side, 2 * d_y)
        self.norm = nn.LayerNorm(d_y) if layer_norm else nn.Identity()
        self.min_scale = min_scale

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = x.shape[:-3]
        x = _channels_last(x.reshape(-1, *x.shape[-3:]))
        with self._autocast(x):
            h = self.conv(x)
        loc, raw = self.head(h.float()).reshape(*batch, -1).chunk(2, dim=-1)
        return torch.tanh(self.norm(loc)), scale_from_raw(raw, self.min_scale)


class ConvDecoder(nn.Module, _ConvPrecision):
    """``p(x | y)`` mean for frames: the encoder's mirror (linear, then transposed convs); a
    float32 output whatever ``precision`` the transposed convolutions run in."""

    def __init__(self, image_size: int, d_y: int, channels: Sequence[int] = (32, 64, 128),
                 precision: str = "float32"):
        super().__init__()
        self._init_precision(precision)
        self.side = _conv_out(image_size, len(channels))
        self.c0 = channels[-1]
        self.head = nn.Linear(d_y, self.c0 * self.side * self.side)
        layers: list[nn.Module] = []
        rev = list(channels[::-1]) + [3]
        for i, (c_in, c_out) in enumerate(zip(rev[:-1], rev[1:])):
            layers.append(nn.ConvTranspose2d(c_in, c_out, 5, stride=2, padding=2,
                                             output_padding=1))
            if i < len(rev) - 2:
                layers.append(nn.ReLU())
        self.deconv = nn.Sequential(*layers)
        self.image_size = image_size

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        batch = y.shape[:-1]
        h = torch.relu(self.head(y)).reshape(-1, self.c0, self.side, self.side)
        h = _channels_last(h)
        with self._autocast(h):
            x = self.deconv(h)
        return x.float().contiguous().reshape(*batch, 3, self.image_size, self.image_size)
