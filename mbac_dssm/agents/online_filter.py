"""Filtering while acting: the DVBF posterior carried step to step inside the TensorDict.

A policy in the real env needs ``z_t`` from the observations so far. :class:`OnlineFilter` is a
``TensorDictModule`` in the TorchRL style of recurrent modules: its state lives in the
TensorDict under ``"filter_*"`` keys, it writes the next state to ``("next", "filter_*")``, and
the env carries it with the :class:`~torchrl.envs.TensorDictPrimer` of
:meth:`OnlineFilter.make_tensordict_primer` (zeros at reset) next to an
:class:`~torchrl.envs.InitTracker` (``"is_init"`` restarts the filter), as for TorchRL's
``LSTMModule``. :func:`acting_env` and :func:`acting_policy` assemble both; a TorchRL user can
equally write::

    env = TransformedEnv(base_env, InitTracker())
    policy = acting_policy(world_model, actor, "observation")
    env.append_transform(get_primers_from_module(policy))  # torchrl.modules.utils

Per step t after a reset (k = ``k_init``):

* t < k - 1: z is the initial network's guess with the missing observations filled by the latest;
* t = k - 1: z is exactly what training's filter gives: ``q_init(y_{1:k})`` then fusion steps;
* t >= k: one fusion step ``q_meas(z_t | y_t) · q_trans(z_t | z_{t-1}, u_{t-1})``.

Means are used throughout (no sampling while acting). A row whose fused mean is not finite or
leaves ``±restart_above`` (a barely trained model can trust an unstable transition and follow
it open loop) starts again as at a reset, from this step's observation; ``restarts`` counts them.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TensorDictPrimer, TransformedEnv

from mbac_dssm.modules.world_model import MultiLevelDVBF

STATE_KEYS = ("filter_z", "filter_y", "filter_u", "filter_t", "filter_u_prev")


def filter_state_specs(world_model: MultiLevelDVBF) -> dict:
    """Unbatched specs of the filter state carried between steps."""
    c = world_model.config
    return {"filter_z": Unbounded(shape=(c.d_z,)),
            "filter_y": Unbounded(shape=(c.k_init, c.d_y)),
            "filter_u": Unbounded(shape=(c.k_init, c.action_dim)),
            "filter_t": Unbounded(shape=(1,), dtype=torch.int64),
            "filter_u_prev": Unbounded(shape=(c.action_dim,))}


class OnlineFilter(TensorDictModuleBase):
    """One step of the DVBF filter; reads the observation and the ``filter_*`` state.

    in_keys: ``obs_key``, ``"is_init"``, ``"filter_z"``, ``"filter_y"``, ``"filter_u"``,
    ``"filter_t"``, ``"filter_u_prev"``. out_keys: ``"z"`` (the posterior mean for the actor), ``("next", "filter_z")``,
    ``("next", "filter_y")``, ``("next", "filter_t")``. The action is recorded by
    :class:`RecordAction` after the actor.

    ``restart_above``: a fused mean that is not finite or has a coordinate beyond it restarts
    its row (as ``"is_init"`` would, from this step's observation). The latents are trained
    against N(0, I) at t = 1 and a transition that fits the data, so 1e3 is far outside any
    posterior; the guard only catches divergence. ``restarts`` counts the rows restarted.
    """

    def __init__(self, world_model: MultiLevelDVBF, obs_key: str = "observation",
                 restart_above: float = 1e3):
        super().__init__()
        if not restart_above > 0:
            raise ValueError(f"restart_above must be positive, got {restart_above}")
        self.world_model = world_model
        self.obs_key = obs_key
        self.restart_above = float(restart_above)
        self.restarts = 0
        self.in_keys = [obs_key, "is_init", *STATE_KEYS]
        self.out_keys = ["z", ("next", "filter_z"), ("next", "filter_y"), ("next", "filter_t")]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The :class:`~torchrl.envs.TensorDictPrimer` that puts the zero filter state
        (every ``"filter_*"`` key, also those :class:`RecordAction` writes) into the env's
        specs and its resets, as TorchRL's recurrent modules do. The env also needs an
        :class:`~torchrl.envs.InitTracker`."""
        return TensorDictPrimer(filter_state_specs(self.world_model), default_value=0,
                                expand_specs=True)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        wm, k = self.world_model, self.world_model.config.k_init
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        x = flat.get(self.obs_key)
        init = flat.get("is_init").reshape(-1)
        t = torch.where(init, 0, flat.get("filter_t").reshape(-1))
        z_prev = flat.get("filter_z")
        y = wm.encode(x).loc  # mean of q(y | x_t)
        z_fused = None
        if (t >= k).any():
            z_fused = wm.fuse(y, z_prev, flat.get("filter_u_prev")).loc
            diverged = (t >= k) & ~(z_fused.abs() <= self.restart_above).all(-1)  # NaN too
            if diverged.any():  # start those rows again, as at a reset
                self.restarts += int(diverged.sum())
                t, init = torch.where(diverged, 0, t), init | diverged
        y_hist = torch.where(init[:, None, None], 0.0, flat.get("filter_y"))
        u_hist = flat.get("filter_u")
        rows = torch.arange(y.shape[0], device=y.device)
        slot = t.clamp(max=k - 1)
        y_hist = y_hist.clone()
        y_hist[rows, slot] = torch.where((t < k)[:, None], y, y_hist[rows, slot])
        z = torch.zeros_like(z_prev)
        if (t < k - 1).any():  # fill the missing initial observations with the latest one
            ahead = torch.arange(k, device=y.device)[None, :] > slot[:, None]
            filled = torch.where(ahead[..., None], y[:, None], y_hist)
            z = torch.where((t < k - 1)[:, None], wm.initial_state(filled).loc, z)
        if (t == k - 1).any():  # the training filter's z_k
            z_k = wm.filter_y(y_hist, u_hist, sample_latents=False).z_loc[:, -1]
            z = torch.where((t == k - 1)[:, None], z_k, z)
        if (t >= k).any():
            z = torch.where((t >= k)[:, None], z_fused, z)
        flat.set("z", z)
        flat.set(("next", "filter_z"), z)
        flat.set(("next", "filter_y"), y_hist)
        flat.set(("next", "filter_t"), (t + 1)[:, None])
        out = flat.reshape(batch) if len(batch) else flat.squeeze(0)
        tensordict.update(out.select("z", ("next", "filter_z"), ("next", "filter_y"),
                                     ("next", "filter_t")))
        return tensordict


class RecordAction(TensorDictModuleBase):
    """After the actor: store the action for the next fusion step and the initial window.

    in_keys: ``"action"``, ``"filter_u"``, ``"filter_t"`` (and ``"is_init"``); out_keys:
    ``("next", "filter_u")`` (the first k actions) and ``("next", "filter_u_prev")``.
    """

    def __init__(self, k_init: int):
        super().__init__()
        self.k = k_init
        self.in_keys = ["action", "filter_u", "filter_t", "is_init"]
        self.out_keys = [("next", "filter_u"), ("next", "filter_u_prev")]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = tensordict.get("action")
        t = tensordict.get(("next", "filter_t")) - 1  # this step's index
        hist = torch.where(tensordict.get("is_init")[..., None], 0.0, tensordict.get("filter_u"))
        onehot = (torch.arange(self.k, device=u.device) == t.clamp(max=self.k - 1))[..., None]
        hist = torch.where(onehot & (t < self.k)[..., None], u.unsqueeze(-2), hist)
        tensordict.set(("next", "filter_u"), hist)
        tensordict.set(("next", "filter_u_prev"), u)
        return tensordict


def acting_env(env: EnvBase, world_model: MultiLevelDVBF) -> TransformedEnv:
    """``env`` with an :class:`InitTracker` and the filter state's :class:`TensorDictPrimer`
    (:meth:`OnlineFilter.make_tensordict_primer`)."""
    primer = OnlineFilter(world_model).make_tensordict_primer()
    return TransformedEnv(env, Compose(InitTracker(), primer))


def acting_policy(world_model: MultiLevelDVBF, actor: TensorDictModule, obs_key: str,
                  *exploration: nn.Module, restart_above: float = 1e3) -> TensorDictSequential:
    """Filter, act, explore (the ``exploration`` modules in order, e.g. TorchRL's
    ``AdditiveGaussianModule`` and ``EGreedyModule``), record the action. ``restart_above``:
    :class:`OnlineFilter`'s bound on the fused mean."""
    return TensorDictSequential(OnlineFilter(world_model, obs_key, restart_above), actor,
                                *exploration, RecordAction(world_model.config.k_init))
