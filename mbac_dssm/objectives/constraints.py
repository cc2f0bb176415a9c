"""Lagrange multipliers for ``C ≤ ζ`` constraints, and REWO's two-phase schedule (§2.2.4, Alg. 2).

Klushyn et al. (2021)'s update, quoted in §2.2.4::

    λ ← λ · exp(-ν · f(λ, δ) · δ),   δ = C_ma - ζ,
    f(λ, δ) = (1 - H(δ)) · tanh(τ1 · (1/λ - 1)) - τ2 · H(δ)

While the constraint is violated (δ > 0), ``f = -τ2`` and λ grows by ``exp(ν τ2 δ)``. Once it
holds, ``f`` has the sign of ``1 - λ`` and λ relaxes toward 1, where the weighted objective is
the true ELBO again.

Two safeguards of ours, documented in ``docs/method.md``: the change of ``log λ`` per update is
clipped to ``±max_log_step`` (δ is in nats and can be tens early in training, which would make
λ jump by ``e^30`` in one step), and a relaxing λ stops at 1 instead of crossing it.
"""
from __future__ import annotations

import torch
from torch import nn


def klushyn_f(lam: torch.Tensor, delta: torch.Tensor, tau1: float, tau2: float) -> torch.Tensor:
    """``f(λ, δ; τ1, τ2)`` of Klushyn et al. (2021)."""
    violated = (delta > 0).to(lam.dtype)
    return (1 - violated) * torch.tanh(tau1 * (1 / lam - 1)) - tau2 * violated


class ConstraintMultiplier(nn.Module):
    """A multiplier λ for ``C ≤ ζ``, updated from a moving average of ``C``.

    Args:
        threshold: ζ.
        nu: ν, the update rate.
        init: λ's initial value.
        tau1, tau2: slopes of ``f`` (satisfied / violated side).
        ma_rate: α of the moving average ``C_ma ← α C_ma + (1 - α) C`` (first value taken as is).
        max_log_step: largest change of ``log λ`` per update.
        bounds: λ is kept in ``[low, high]``.

    State (buffers, so in ``state_dict``): ``value`` (λ), ``ma`` (C_ma), ``count`` (updates seen).
    """

    def __init__(self, threshold: float, nu: float, init: float, *, tau1: float = 1.0,
                 tau2: float = 1.0, ma_rate: float = 0.99, max_log_step: float = 0.1,
                 bounds: tuple[float, float] = (1e-3, 1e5)):
        super().__init__()
        if not 0 <= ma_rate < 1:
            raise ValueError(f"ma_rate must lie in [0, 1), got {ma_rate}")
        if init <= 0:
            raise ValueError(f"a multiplier must start positive, got {init}")
        self.threshold, self.nu, self.init = float(threshold), float(nu), float(init)
        self.tau1, self.tau2, self.ma_rate = float(tau1), float(tau2), float(ma_rate)
        self.max_log_step, self.bounds = float(max_log_step), (float(bounds[0]), float(bounds[1]))
        self.register_buffer("value", torch.tensor(float(init)))
        self.register_buffer("ma", torch.tensor(float("nan")))
        self.register_buffer("count", torch.tensor(0, dtype=torch.long))

    def observe(self, c: torch.Tensor | float) -> torch.Tensor:
        """Fold one measurement of ``C`` into the moving average; return ``C_ma``."""
        c = torch.as_tensor(c, dtype=self.ma.dtype, device=self.ma.device).detach()
        if self.count.item() == 0:
            self.ma.copy_(c)
        else:
            self.ma.mul_(self.ma_rate).add_((1 - self.ma_rate) * c)
        self.count.add_(1)
        return self.ma

    @property
    def delta(self) -> torch.Tensor:
        """``δ = C_ma - ζ`` (positive: violated)."""
        return self.ma - self.threshold

    def satisfied(self) -> bool:
        return bool(self.delta.item() <= 0)

    @torch.no_grad()
    def step(self) -> torch.Tensor:
        """Klushyn's update of λ from the current ``C_ma``; returns the new λ."""
        lam, delta = self.value, self.delta
        log_step = -self.nu * klushyn_f(lam, delta, self.tau1, self.tau2) * delta
        log_step = log_step.clamp(-self.max_log_step, self.max_log_step)
        new = lam * torch.exp(log_step)
        if delta.item() <= 0:  # relaxing toward 1 stops at 1 rather than crossing it
            one = torch.ones_like(new)
            new = torch.maximum(new, one) if lam.item() > 1 else torch.minimum(new, one)
        self.value.copy_(new.clamp(*self.bounds))
        return self.value

    def reset_value(self, value: float | None = None) -> None:
        self.value.fill_(self.init if value is None else float(value))

    def extra_repr(self) -> str:
        return (f"threshold={self.threshold}, nu={self.nu}, init={self.init}, tau1={self.tau1}, "
                f"tau2={self.tau2}, ma_rate={self.ma_rate}")


class REWO(nn.Module):
    """Reconstruction-error-based weighting of the objective (Klushyn et al. 2019, 2021).

    *Initial phase*: minimise the reconstruction error only, until its moving average first
    drops below ``ζ_rec``. *Main phase* (entered once, never left): minimise
    ``λ_rec · rec + KL_z + KL_y`` and update ``λ_rec`` after each step (:class:`ConstraintMultiplier`,
    starting from ``λ_rec^init``).

    Args:
        zeta_rec: ζ_rec, in the units of the reconstruction term (nats per time step here).
        nu_rec: ν_rec.
        lambda_init: λ_rec^init (Table B.1: 10 for cart-pole; Table B.2: 100 for pixels).
        tau1, tau2, ma_rate, max_log_step: see :class:`ConstraintMultiplier`.

    State: ``initial_phase`` (bool), ``updates``, ``switched_at`` (update index of the switch, -1
    before), and the multiplier's ``value``/``ma``/``count``.

    Example:
        >>> rewo = REWO(zeta_rec=1.0, lambda_init=10.0)
        >>> rewo.weights()                       # initial phase: reconstruction only
        (1.0, 0.0)
        >>> _ = rewo.update(0.5)                 # below ζ_rec: switch to the main phase
        >>> rewo.initial_phase, rewo.weights()[1]
        (False, 1.0)
    """

    def __init__(self, zeta_rec: float, nu_rec: float = 1.0, lambda_init: float = 10.0, *,
                 tau1: float = 1.0, tau2: float = 1.0, ma_rate: float = 0.99,
                 max_log_step: float = 0.1):
        super().__init__()
        self.rec = ConstraintMultiplier(zeta_rec, nu_rec, lambda_init, tau1=tau1, tau2=tau2,
                                        ma_rate=ma_rate, max_log_step=max_log_step)
        self.register_buffer("_initial_phase", torch.tensor(True))
        self.register_buffer("updates", torch.tensor(0, dtype=torch.long))
        self.register_buffer("switched_at", torch.tensor(-1, dtype=torch.long))

    @property
    def initial_phase(self) -> bool:
        return bool(self._initial_phase.item())

    @property
    def lambda_rec(self) -> float:
        return float(self.rec.value.item())

    def weights(self) -> tuple[float, float]:
        """``(w_rec, w_kl)``: ``(1, 0)`` in the initial phase, ``(λ_rec, 1)`` in the main phase."""
        if self.initial_phase:
            return 1.0, 0.0
        return self.lambda_rec, 1.0

    @torch.no_grad()
    def update(self, rec: torch.Tensor | float) -> bool:
        """One step of Algorithm 2's bookkeeping after an optimiser step.

        Returns ``True`` on the update that ends the initial phase.
        """
        self.updates.add_(1)
        self.rec.observe(rec)
        if self.initial_phase:
            if self.rec.satisfied():
                self._initial_phase.fill_(False)
                self.switched_at.copy_(self.updates)
                self.rec.reset_value()
                return True
            return False
        self.rec.step()
        return False

    def log_values(self) -> dict[str, float]:
        return {"lambda_rec": self.lambda_rec, "rec_ma": float(self.rec.ma.item()),
                "initial_phase": float(self.initial_phase)}

    def extra_repr(self) -> str:
        return f"initial_phase={self.initial_phase}, lambda_rec={self.lambda_rec:.4g}"

